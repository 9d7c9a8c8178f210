"""Table 2 (train/table2*.py) and its commands' values (train/cli_online.py): sweeps,
SAC settings, a method's record and the table's outputs, records made elsewhere."""

import argparse
import dataclasses
import json

import pytest

from duskill_base.files import jsonable
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.methods import make_method
from duskill_mjx.online_config import OnlineConfig
from duskill_mjx.sac import SWEEPABLE, SACConfig
from train import table2
from train.cli_online import common_args, online_config, parse_assignments
from train.table2 import _log_groups, run_table2
from train.table2_config import Table2Config, level_targets, sweep_variants
from train.table2_report import load_records, settings_note, summarize, sweep_table, write_table2

TINY_SKILL = DuSkillConfig(hidden=16, depth=1, horizon=2, latent_rho=2, latent_sigma=2,
                           diffusion_steps=3, obs_size=4, action_size=2, batch_size=8)
# run_online's per-row training metrics (the sweep table's learner columns read them)
TRAIN_KEYS = ("train_episodes", "train_score", "train_reward", "alpha", "cost", "q",
              "critic_loss", "policy_spread", "replay_gap")


def _row(n, env_steps, eval_score, **given):
    """A log row of ``n`` runs as run_online makes one: ``env_steps`` and ``eval_score``
    (per run), and every other key it writes, zeros unless ``given`` (per-run lists)."""
    row = {"env_steps": [env_steps] * n, "eval_score": list(eval_score),
           "start_score": [0.0] * n, "eval_reached": [0.0] * n,
           **{k: [0.0] * n for k in TRAIN_KEYS}}
    row.update(given)
    return row


def _write(path, record) -> str:
    path.write_text(json.dumps(record))
    return str(path)


def test_sweep_settings_parse_validate_and_combine():
    sweep = parse_assignments(["lr=1e-4,3e-4", "max-divergence=10,100"], many=True)
    assert sweep == (("lr", (1e-4, 3e-4)), ("max_divergence", (10.0, 100.0)))
    assert parse_assignments(["target_kl_per_dim=2"], many=False) == (("target_kl_per_dim", 2.0),)
    assert parse_assignments(["alpha_lr=0,1e-4"], many=True) == (("alpha_lr", (0.0, 1e-4)),)
    # every per-run setting is a float (parsed as one) but n_step, an int
    assert parse_assignments(["n_step=1,10"], many=True) == (("n_step", (1, 10)),)
    assert {f.type for f in dataclasses.fields(SACConfig) if f.name in SWEEPABLE
            and f.name != "n_step"} <= {"float", "Optional[float]"}
    for bad, match in ((["discount=0.9"], "unknown SAC setting 'discount'"),
                       (["lr=fast"], "must be a number"), (["lr"], "NAME=VALUE"),
                       (["n_step=2.5"], "n_step='2.5': the value must be an integer"),
                       (["lr=1", "lr=2"], "twice")):
        with pytest.raises(ValueError, match=match):
            parse_assignments(bad, many=True)
    cfg = Table2Config(data="unused", out="unused", methods=("duskill",), levels=("level3",),
                       seeds=2, sweep=sweep)
    labels = [label for label, _ in sweep_variants(cfg)]
    assert labels == ["lr=0.0001 max_divergence=10.0", "lr=0.0001 max_divergence=100.0",
                      "lr=0.0003 max_divergence=10.0", "lr=0.0003 max_divergence=100.0"]
    with pytest.raises(ValueError, match="SACConfig.max_divergence"):
        Table2Config(data="u", out="u", sweep=(("max_divergence", (10.0, 0.0)),))
    with pytest.raises(ValueError, match="not a per-run"):
        Table2Config(data="u", out="u", sweep=(("hidden", (64,)),))
    with pytest.raises(ValueError, match="unknown online method 'fist\\*'"):
        Table2Config(data="u", out="u", methods=("fist*",))
    # summarize groups the runs by variant (variant-major, 2 seeds each)
    runs = [dict(level="level3", seed=s, target="t", variant=label)
            for label in labels for s in (0, 1)]
    logs = [_row(8, 0, [0.0] * 6 + [1.0, 1.0]), _row(8, 5, [1, 1, 2, 2, 3, 3, 4, 2])]
    # the log's groups: each (variant, level), in run order
    assert _log_groups(runs)[3] == ("lr=0.0003 max_divergence=100.0, level3", [6, 7])
    assert _log_groups([dict(level="source"), dict(level="level3"), dict(level="source")]) == [
        ("source", [0, 2]), ("level3", [1])]
    rec = summarize(cfg, "duskill", make_method("duskill", TINY_SKILL), runs, logs)
    finals = [v["levels"]["level3"]["mean"] for v in rec["variants"]]
    assert finals == [1.0, 2.0, 3.0, 3.0] and rec["levels"]["level3"]["mean"] == 1.0
    assert rec["variants"][3]["levels"]["level3"]["std"] == 1.0
    rec["online"] = jsonable(dataclasses.asdict(cfg.online))
    table = sweep_table({**rec, "device": "cpu"}, "level3")
    # final - 0: per run, so (4 - 1, 2 - 1) for the last variant's two seeds; no training
    # episode ended, so the training score is "—"
    assert ("| lr=0.0003 max_divergence=100.0 | 1.00 | 3.00 | 3.00 ± 1.00 | 2.00 ± 1.00 "
            "| 0.00 | 0.00 | — | 0 |") in table
    # with the learner's metrics, their medians over the variant's runs
    # (train: over the runs where a training episode ended; none did in variant 0), and
    # the stages reached, in or out of the constraint: the variant's mean, start and final
    logs[1].update(train_episodes=[0, 0] + [3] * 6, train_score=[0.0] * 6 + [1.0, 2.0],
                   train_reward=[0.25] * 8, alpha=[0.1] * 6 + [0.2, 0.4], cost=[5.0] * 8,
                   q=[1.0] * 8, critic_loss=[0.5] * 8, eval_reached=[1, 1, 2, 2, 3, 3, 4, 3],
                   policy_spread=[0.1] * 6 + [0.2, 0.4], replay_gap=[0.3] * 8)
    logs[0]["eval_reached"] = [0.0] * 6 + [2.0, 1.0]
    rec = summarize(cfg, "duskill", make_method("duskill", TINY_SKILL), runs, logs)
    rec["online"] = jsonable(dataclasses.asdict(cfg.online))
    assert rec["variants"][3]["levels"]["level3"]["learner"] == dict(
        train_score=1.5, train_reward=0.25, alpha=pytest.approx(0.3), cost=5.0, q=1.0,
        critic_loss=0.5, policy_spread=pytest.approx(0.3), replay_gap=0.3)
    assert ("| 3.00 ± 1.00 | 2.00 ± 1.00 | 1.50 | 3.50 | 1.5 | 0.25 | 0.3 | 5 | 1 | 0.5 | 0.3 "
            "| 0.3 |" in sweep_table({**rec, "device": "cpu"}, "level3"))
    assert rec["variants"][0]["levels"]["level3"]["learner"]["train_score"] is None
    assert "| 1.00 ± 0.00 | 1.00 ± 0.00 | 0.00 | 1.00 | — | 0.25 |" in sweep_table(
        {**rec, "device": "cpu"}, "level3")
    assert "card: cpu" in table


def test_the_sac_items_override_the_base_settings():
    """online_config: without --sac, the base's SAC settings (the paper's by default); each
    --sac item sets its field, the other fields keep the base's."""
    p = argparse.ArgumentParser()
    common_args(p)
    paper = online_config(p.parse_args(["--data", "d"]), OnlineConfig())
    assert paper.sac == SACConfig()
    over = online_config(p.parse_args(["--data", "d", "--sac", "actor_lr=0.001", "--sac",
                                       "dense_reward=0"]),
                         OnlineConfig(sac=SACConfig(hidden=32)))
    assert over.sac == SACConfig(hidden=32, actor_lr=0.001, dense_reward=0.0)


def test_table2_outputs_with_a_sweep_and_the_start_policy(tmp_path):
    """write_table2 with a sweep: table2.md shows the first variant and says so, every
    variant's curve per level goes to sweep_<method>.md, and the policy before the
    warm-up (start_score) gets its own line in both."""
    cfg = Table2Config(data="unused", out=str(tmp_path), methods=("duskill",), seeds=2,
                       targets_per_level=1, sweep=(("max_divergence", (10.0, 100.0)),))
    labels = ["max_divergence=10.0", "max_divergence=100.0"]
    runs = [dict(level=lv, seed=s, target=f"t_{lv}", variant=label)
            for label in labels for lv in ("source", "level3") for s in (0, 1)]
    n = len(runs)  # 8: variant-major, then level, then seed
    start = [1.0, 2.0, 0.0, 1.0] * 2  # the same start policy in both variants
    logs = [_row(n, 0, [4.0] * n, start_score=start),
            _row(n, 5, [3, 3, 0, 0, 4, 4, 2, 3], start_score=start)]
    rec = summarize(cfg, "duskill", make_method("duskill", TINY_SKILL), runs, logs)
    rec.update(device="cpu", online=jsonable(dataclasses.asdict(cfg.online)))
    assert rec["levels"]["source"]["start"]["mean"] == 1.5
    write_table2(cfg, [rec], wall_s=1.0)
    table = (tmp_path / "table2.md").read_text()
    assert "| Source | not run | 4.00 ± 0.00 | 3.00 ± 0.00 |" in table  # the first variant
    assert "sweep's first variant (max_divergence=10.0)" in table
    assert "SAC: the paper's settings (max_divergence: the variant's).\n" in table
    assert "DuSkill Source 1.50 ± 0.50; DuSkill Target 0.50 ± 0.50" in table
    sweep = (tmp_path / "sweep_duskill.md").read_text()
    assert "| max_divergence=100.0 | 4.00 | 4.00 | 4.00 ± 0.00 |" in sweep  # Source
    assert "| max_divergence=100.0 | 4.00 | 2.50 | 2.50 ± 0.50 |" in sweep  # Level 3
    assert "DuSkill, level3, 2 seed(s)" in sweep and "DuSkill Target 0.50 ± 0.50" in sweep
    for name in ("table2.csv", "curves.csv", "curves.png", "table2.json"):
        assert (tmp_path / name).stat().st_size > 0


def test_settings_note_names_what_differs_from_the_paper():
    def note(online, swept=()):
        return settings_note(jsonable(dataclasses.asdict(online)), swept)

    assert note(OnlineConfig()) == "SAC: the paper's settings.\n"
    sparse = OnlineConfig(sac=SACConfig(actor_lr=3e-5, alpha_lr=0.0, init_alpha=1e-8,
                                        dense_reward=0.0))
    assert note(sparse) == ("SAC settings other than the paper's: actor_lr=3e-05, alpha_lr=0, "
                            "init_alpha=1e-08, dense_reward=0.\n")
    # a swept name is the variants'; the schedule's settings have their own part
    off = dataclasses.replace(sparse, updates_per_iteration=100)
    assert note(off, ("actor_lr",)) == (
        "SAC settings other than the paper's: alpha_lr=0, init_alpha=1e-08, dense_reward=0 "
        "(actor_lr: the variant's); schedule other than the default: "
        "updates_per_iteration=100.\n")


def test_table2_records_made_elsewhere_join_the_table(tmp_path, monkeypatch):
    """--records: a finished method's record of another call or machine fills its column
    without recomputing it; a record that does not fit this table is refused, naming why."""
    cfg = Table2Config(data="unused", out=str(tmp_path / "out"), methods=("duskill", "bc"),
                       seeds=2, targets_per_level=1)

    def record(name, device, cfg=cfg):
        method = make_method(name)
        runs = [dict(level=lv, target=t.name, seed=cfg.seed + s, demo_trajectory=s)
                for lv, ts in level_targets(cfg).items() for t in ts for s in range(cfg.seeds)]
        logs = [_row(len(runs), k * 50_000, [4.0 - k / 2] * len(runs)) for k in range(7)]
        rec = summarize(cfg, name, method, runs, logs)
        return dict(rec, device=device, online=jsonable(dataclasses.asdict(cfg.online)),
                    config={"method": method.name,
                            **jsonable(dataclasses.asdict(method.config))},
                    pretrain_steps=method.config.num_steps)

    path = tmp_path / "duskill_result.json"
    path.write_text(json.dumps(record("duskill", "GPU-A")))
    computed = []
    monkeypatch.setattr(table2, "run_method", lambda cfg, name, log=print: (
        computed.append(name), record(name, "GPU-B"))[1])
    run_table2(cfg, log=lambda m: None, records=[str(path)])
    assert computed == ["bc"]  # DuSkill's column came from its record
    md = (tmp_path / "out" / "table2.md").read_text()
    assert "| Source | 1.00 ± 0.00 | 0.00 ± 0.00 | not run | 4.00 ± 0.00 | 1.00 ± 0.00 |" in md
    assert "Cards: GPU-A, GPU-B" in md and f"duskill from {path} on GPU-A" in md
    out = json.loads((tmp_path / "out" / "table2.json").read_text())
    assert out["methods"]["duskill"]["record_from"] == str(path)
    assert "record_from" not in out["methods"]["bc"]

    def refused(rec, match, cfg=cfg):
        p = tmp_path / "bad.json"
        p.write_text(json.dumps(rec))
        with pytest.raises(ValueError, match=match):
            load_records(cfg, [str(p)])

    refused(record("duskill", "GPU-A", dataclasses.replace(cfg, seeds=3)),
            r"other settings \(seeds, runs\)")
    refused(dict(record("duskill", "GPU-A"), online={}), r"other settings \(online\)")
    # a table of other SAC settings refuses the record; one of the same settings takes it
    assert list(load_records(cfg, [str(path)])) == ["duskill"]
    sparse = dataclasses.replace(cfg, online=dataclasses.replace(
        cfg.online, sac=dataclasses.replace(cfg.online.sac, dense_reward=0.0)))
    refused(record("duskill", "GPU-A"), r"other settings \(online\)", sparse)
    assert list(load_records(sparse, [_write(tmp_path / "sparse.json",
                                             record("duskill", "GPU-A", sparse))])) == ["duskill"]
    refused(dict(record("duskill", "GPU-A"), finished=False), "unfinished")
    refused(dict(record("duskill", "GPU-A"), pretrain_steps=20_000),
            r"other settings \(pretrain_steps\)")
    refused(dict(record("duskill", "GPU-A"), runs=[{"level": "source"}]), "runs are not")
    refused(record("spirl-c", "GPU-A"), "which --methods lacks")
    refused({"format": "something else"}, "is not a duskill-mjx-online-v1 record")
    with pytest.raises(ValueError, match="two records of 'duskill'"):
        load_records(cfg, [str(path), str(path)])
    with pytest.raises(ValueError, match="cannot be combined with a sweep"):
        load_records(dataclasses.replace(cfg, sweep=(("max_divergence", (10.0, 100.0)),)),
                     [str(path)])
