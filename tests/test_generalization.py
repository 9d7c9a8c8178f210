"""The generalization run (train.generalization): the held-out configurations, the
command's one-line refusals before any work, and one tiny run end to end on a CPU on the
kept models of a Table-1 folder, which it loads and never pretrains again.

The end-to-end run's expert demonstrations are 6 held-out targets x 1 episode: one round
of conftest.py's shared 150-step, 6-lane collector, every episode counted a success (150
steps are too few for four stages, as in tests/test_experts.py)."""

import json
import os
import re

import jax
import numpy as np
import pytest
from dataset_helpers import make_traj, write_set
from shared_programs import COLLECTOR, LANES
from table_helpers import make_cell

import envs
from duskill_base.files import sha256_file, write_json
from duskill_mjx.fewshot import FewShotConfig
from duskill_mjx.methods import make_method
from duskill_mjx.methods.bc import BCConfig
from experts import datasets, heldout, suite
from experts import manifest as mf
from experts.datasets import SuiteRequest, plan
from train import cli, table1
from train import generalization as gen
from train.cells import cell_config, cell_path, cell_protocol, models_path
from train.generalization_config import GeneralizationConfig
from train.generalization_report import robustness
from train.table_config import TableConfig

SUITE_CONFIGS = {c.name for lv in suite.LEVELS for sp in suite.SPLITS
                 for c in suite.configs(lv, sp)}


def test_heldout_targets_are_built_as_asked():
    """Odd omegas: each level's targets, every omega moved 0->1, 2->3, 4->5, 6->7, 8->7;
    unseen orders: the 15 orders of no dataset, the i-th at the (i mod n)-th target's
    omegas; none is a configuration of the suite; a shifted target moves one stage."""
    orders = {c.sequence for lv in suite.LEVELS for sp in suite.SPLITS
              for c in suite.configs(lv, sp)}
    assert set(heldout.SUITE_ORDERS) == orders and len(orders) == 9
    assert len(heldout.UNSEEN_ORDERS) == 15 and not set(heldout.UNSEEN_ORDERS) & orders
    assert set(heldout.UNSEEN_ORDERS) | orders == set(envs.ALL_SEQUENCES)
    rule = {0: 1, 2: 3, 4: 5, 6: 7, 8: 7}
    for lv in suite.LEVELS:
        targets = suite.configs(lv, "fewshot")
        odd = heldout.odd_omega_targets(lv)
        assert [t.sequence for t in odd] == [t.sequence for t in targets]
        for t, o in zip(targets, odd):
            assert o.omega == tuple(float(rule[int(w)]) for w in t.omega)
        unseen = heldout.unseen_order_targets(lv)
        assert [u.sequence for u in unseen] == list(heldout.UNSEEN_ORDERS)
        assert [u.omega for u in unseen] == [targets[i % len(targets)].omega
                                             for i in range(15)]
        assert not {t.name for t in odd + unseen} & SUITE_CONFIGS
        assert heldout.heldout_targets(lv) == {"odd_omega": odd, "unseen_order": unseen}
    assert heldout.odd_omega_targets("level2")[0].name == "puck-button-drawer-door_1-7-1-3"
    full = {t.sequence: t for t in heldout.unseen_order_targets("level2")}
    some = heldout.unseen_order_targets("level2", ["door-button-drawer-puck",
                                                   "puck-drawer-button-door"])
    assert some == (full["door-button-drawer-puck"], full["puck-drawer-button-door"])
    t = suite.configs("level3", "fewshot")[0]
    assert heldout.shifted(t, 2, 7.5).omega == (t.omega[0], 7.5, t.omega[2], t.omega[3])
    for call, match in [(lambda: heldout.shifted(t, 1, 8.5), "omega 8.5 is outside"),
                        (lambda: heldout.shifted(t, 5, 1.0), "stage 5 is not one of 1..4"),
                        (lambda: heldout.parse_orders(["puck-lid-door-button"]),
                         "unknown sub-task 'lid'"),
                        (lambda: heldout.parse_orders(["puck-door-button-drawer"]),
                         "one of the suite's 9 orders"),
                        (lambda: heldout.odd_omega(3), "not one of the suite's omegas")]:
        with pytest.raises(ValueError, match=match):
            call()


def test_bad_settings_and_heldout_requests_are_refused():
    base = {"table1": "t", "data": "d", "out": "o"}
    cfg = GeneralizationConfig(**base)
    assert cfg.shift_omegas == tuple(np.arange(0, 8.5, 0.5)) and cfg.shift_stages == (1, 2, 3, 4)
    for change, match in [({"shift_omegas": (0.0, 4.0, 9.0)}, "omega 9 is outside"),
                          ({"shift_omegas": (4.0, 2.0)}, "increasing"),
                          ({"shift_omegas": (0.0, 8.0)}, "own omega 4 of stage 1"),
                          ({"shift_stages": (0,)}, "shift_stages"),
                          ({"shift_targets": 4}, r"in \[1, 3\]"),
                          ({"orders": ("puck-puck-door-button",)}, "repeats sub-task"),
                          ({"methods": ("nope",)}, "unknown method"),
                          ({"shift_level": "level9"}, "unknown level")]:
        with pytest.raises(ValueError, match=match):
            GeneralizationConfig(**base, **change)
    # The suite's generator takes held-out targets per level and plans exactly their sets.
    odd, unseen = heldout.odd_omega_targets("level1"), heldout.unseen_order_targets("level3")
    request = SuiteRequest(domains=("wind",), levels=("source", "level1", "level3"),
                           splits=("fewshot",), fewshot_targets=(("level1", odd),
                                                                 ("level3", unseen[:2])))
    assert [j.file for j in plan(request)] == [
        mf.dataset_path("wind", lv, "fewshot", t)
        for lv, ts in (("level1", odd), ("level3", unseen[:2])) for t in ts]
    bad = suite.TaskConfig("puck-drawer-button-door", (4.0, 9.0, 4.0, 4.0))
    for targets, match in [((("level1", odd),), "not \\(level of levels"),
                           ((("source", (bad,)),), "omega 9 in"),
                           ((("source", (suite.TaskConfig("puck-puck-door-button", (4.0,) * 4),)),),
                            "repeats"),
                           ((("source", odd + odd),), "lists a target twice")]:
        with pytest.raises(ValueError, match=match):
            SuiteRequest(levels=("source",), fewshot_targets=targets)


def _json(path):
    with open(path) as f:
        return json.load(f)


def _run_cli(args, capsys):
    """``duskill-mjx generalization ARGS``; returns (status, stderr) of a refusal."""
    with pytest.raises(SystemExit) as e:
        cli.main(["generalization", *args])
    err = capsys.readouterr().err
    return e.value.code, (err or str(e.value.code)).strip()


def test_command_refuses_bad_input_in_one_line_before_any_work(tmp_path, monkeypatch, capsys):
    def boom(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(gen, "make_demos", boom)
    monkeypatch.setattr(gen, "run_method", boom)
    t1, data = tmp_path / "t1", tmp_path / "data"
    t1.mkdir()
    mf.write_manifest(str(data), mf.new_manifest({"tool": "test"}, []))
    common = ["--table1", str(t1), "--data", str(data), "--out", str(tmp_path / "g")]
    for args, flag, match in [
            (["--shift-omegas", "0", "4", "9"], "--shift-omegas", "omega '9' is outside"),
            (["--shift-omegas", "0", "nan"], "--shift-omegas", "outside the range"),
            (["--orders", "puck-lid-door-button"], "--orders", "unknown sub-task 'lid'"),
            (["--orders", "drawer-puck-button-door"], "--orders", "one of the suite's orders"),
            (["--shift-stages", "5"], "--shift-stages", "invalid choice"),
            (["--shift-targets", "4"], "--shift-targets", r"in \[1, 3\]"),
            (["--shift-omegas", "0", "2"], "--shift-omegas", "own omega 4 of stage 1")]:
        code, err = _run_cli(common + args, capsys)
        assert code != 0 and len(err.splitlines()) == 1 and err.startswith("error:"), err
        assert flag in err and re.search(match, err), err
    # Table 1 without the cell asked for: named, with the command that makes it
    code, err = _run_cli(common + ["--methods", "bc", "--domains", "speed", "--levels",
                                   "source"], capsys)
    assert "has no bc speed/source cell" in err and "duskill-mjx table1" in err
    assert len(err.splitlines()) == 1
    # a report already there is not replaced without --overwrite
    (tmp_path / "g").mkdir()
    (tmp_path / "g" / "generalization.md").write_text("mine")
    code, err = _run_cli(common, capsys)
    assert "generalization.md exists; pass --overwrite" in err
    assert (tmp_path / "g" / "generalization.md").read_text() == "mine"


# ---- one tiny run end to end -------------------------------------------------------------

TINY = BCConfig(hidden=8, depth=1, batch_size=8, num_steps=4)
ORDERS = heldout.UNSEEN_ORDERS[:3]


@pytest.fixture(scope="module")
def table1_run(tmp_path_factory):
    """A Table-1 folder of BC's speed/Source cell (2 seeds; its models pretrained here,
    once) on a synthetic dataset root; returns (data root, Table-1 folder, its cell)."""
    tmp = tmp_path_factory.mktemp("generalization")
    data, out = str(tmp / "data"), str(tmp / "t1")
    train_configs = list(suite.configs("source", "train"))
    train = make_traj([14, 12, 13], train_configs[0])
    entries = [write_set(data, "speed", "source", "train", train_configs, train)]
    for k, t in enumerate(suite.configs("source", "fewshot")):
        entries.append(write_set(data, "speed", "source", "fewshot", [t],
                                 make_traj([12, 13, 11], t, seed0=50 + 10 * k)))
    mf.write_manifest(data, mf.new_manifest({"tool": "test"}, entries))
    cfg = TableConfig(data=data, out=out, methods=("bc",), domains=("speed",),
                      levels=("source",), seeds=2, episodes=1, pretrain_steps=4, chunk=2,
                      fewshot=FewShotConfig(steps=4, batch_size=8), max_steps=12,
                      method_overrides=(("bc", {"config": TINY}),), embeddings=False)
    method = make_method("bc", config=TINY)
    table1.pretrain_cells(cfg, "bc", method, [("speed", "source")], [train], lambda m: None)
    cell = make_cell("BC", "speed", "source", 2.0)
    cell.update(cell_protocol(cfg, "bc", method, "speed", "source", mf.read_manifest(data)),
                config=cell_config(method), per_seed=[1.5, 2.5], std=0.5,
                per_target={t.name: 2.0 for t in suite.configs("source", "fewshot")})
    write_json(cell_path(out, "bc", "speed", "source"), cell)
    return data, out, cell


def test_tiny_run_on_a_table1_folder(table1_run, tmp_path, monkeypatch, expert_collect,
                                     mjx_env, capsys):
    data, t1, _ = table1_run
    out = str(tmp_path / "g")

    def never(*a, **k):
        raise AssertionError("pretrained again")

    monkeypatch.setattr(table1, "pretrain", never)
    monkeypatch.setattr(table1, "pretrain_cells", never)
    loads = []
    real_load = gen.load_models
    monkeypatch.setattr(gen, "load_models", lambda *a: loads.append(a[:4]) or real_load(*a))
    rounds = []

    def all_succeed(keys, params, expert_omega, slots=None):  # the shared 6-lane program
        rounds.append(keys.shape[0])
        got = expert_collect(keys, params, expert_omega, slots=slots)
        return got.replace(stages_completed=jax.numpy.full_like(got.stages_completed, 4))

    monkeypatch.setattr(datasets, "cached_collector", lambda env, config: all_succeed)
    tasks = []
    real_evaluate = gen.evaluate_runs
    monkeypatch.setattr(gen, "evaluate_runs", lambda env, method, params, policy, task, *a, **k:
                        tasks.append(jax.device_get(task)) or real_evaluate(
                            env, method, params, policy, task, *a, **k))
    models = models_path(t1, "bc", "speed", "source")
    files = [os.path.join(r, f) for r, _, fs in os.walk(models) for f in fs]
    digest = {f: sha256_file(f) for f in files}
    cfg = GeneralizationConfig(
        table1=t1, data=data, out=out, methods=("bc",), domains=("speed",), levels=("source",),
        orders=ORDERS, demos_per_target=1, demo_spares=0, demo_max_steps=COLLECTOR.max_steps,
        shift_targets=1, shift_stages=(2,), shift_omegas=(0.5, 4.0))
    record = gen.run_generalization(cfg, log=lambda m: None, env=mjx_env,
                                    collector_config=COLLECTOR)

    # the held-out sets: 3 odd-omega and 3 unseen-order targets, 1 demonstration each
    assert rounds == [LANES]
    names = sorted(e["configs"][0]["sequence"] + "_" + "-".join(
        f"{w:g}" for w in e["configs"][0]["omega"])
        for e in mf.read_manifest(gen.heldout_root(cfg))["datasets"])
    assert names == sorted([f"{t.sequence}_5-5-5-5" for t in suite.configs("source", "fewshot")]
                           + [f"{o}_4-4-4-4" for o in ORDERS])
    # every evaluation's task: each held-out target of each seed, then the shifted target
    (task,) = tasks
    played = sorted((envs.sequence_name(q), tuple(map(float, w)))
                    for q, w in zip(task.sequence, task.omega))
    first = suite.configs("source", "fewshot")[0]
    held = [t for ts in heldout.heldout_targets("source", ORDERS).values() for t in ts]
    assert played == sorted([(t.sequence, t.omega) for t in held] * 2 + [
        (first.sequence, (4.0, w, 4.0, 4.0)) for w in (0.5, 4.0)] * 2)
    assert not np.any(task.domain)  # speed
    # Table 1's models, loaded and not pretrained again (nor touched)
    assert loads == [(t1, "bc", "speed", "source")]
    assert files and digest == {f: sha256_file(f) for f in files}

    rec = record["records"][0]
    assert (rec["method"], rec["domain"], rec["seeds"]) == ("BC", "speed", 2)
    for kind, targets in heldout.heldout_targets("source", ORDERS).items():
        h = rec["heldout"]["source"][kind]
        assert len(h["per_seed"]) == 2 and h["mean"] == pytest.approx(np.mean(h["per_seed"]))
        assert list(h["per_target"]) == [t.name for t in targets]
        assert all(0 <= v <= 4 for v in h["per_seed"])
        assert h["table1"] == {"mean": 2.0, "std": 0.5, "per_seed": [1.5, 2.5]}
        counts = h["stages"]["by_position"]  # per-stage outcomes: every stage has one fate
        assert sum(g["stages"] for g in counts.values()) == 4 * len(targets) * 2
    sh = rec["shift"]
    assert (sh["level"], sh["stages"], sh["omegas"]) == ("source", [2], [0.5, 4.0])
    assert sh["targets"] == [suite.configs("source", "fewshot")[0].name]
    assert sh["target_omegas"] == [4.0]
    assert np.asarray(sh["per_stage"]["2"]["per_seed"]).shape == (2, 2)
    assert sh["at_target_omega"][sh["targets"][0]] == pytest.approx(
        sh["per_stage"]["2"]["mean"][1])
    assert set(sh["per_stage"]["2"]["stages"][0]) == {"1", "2", "3", "4"}
    assert sh["summary"]["own"] == pytest.approx(sh["curve"]["mean"][1])
    assert sh["summary"]["farthest"] == pytest.approx(sh["curve"]["mean"][0])
    assert sh["table1_per_target"] == {sh["targets"][0]: 2.0}
    assert record["card"] == jax.devices()[0].device_kind and record["date"]
    assert record["commit"] == rec["commit"] and record["source_digest"]
    with open(os.path.join(out, "generalization.md")) as f:
        md = f.read()
    assert "### Odd omegas" in md and "### Unseen orders" in md and "| **4** (target) |" in md
    assert "| BC | speed | " in md and "## Robustness" in md
    with open(os.path.join(out, "generalization_speed.png"), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    assert _json(os.path.join(out, "generalization.json"))["summary"] == record["summary"]

    # The command over the same folder: refused without --overwrite; with it, the cached
    # record is reused (no few-shot, no evaluation) and the report written again.
    def nothing_to_compute(*a, **k):
        raise AssertionError("computed again")

    monkeypatch.setattr(gen, "run_method", nothing_to_compute)
    monkeypatch.setattr(gen, "make_demos", lambda *a, **k: None)
    args = ["--table1", t1, "--data", data, "--out", out, "--methods", "bc", "--domains",
            "speed", "--levels", "source", "--orders", *ORDERS, "--demos-per-target", "1",
            "--shift-targets", "1", "--shift-stages", "2", "--shift-omegas", "0.5", "4"]
    _, err = _run_cli(args, capsys)
    assert "generalization.md exists; pass --overwrite" in err
    os.remove(os.path.join(out, "generalization.json"))
    assert cli.main(["generalization", *args, "--overwrite"]) == 0
    again = _json(os.path.join(out, "generalization.json"))
    assert again["records"] == json.loads(json.dumps(record["records"]))
    # other settings than the cached record's, or than its demonstrations': refused first
    _, err = _run_cli(args[:-2] + ["0.5", "2", "4", "--overwrite"], capsys)
    assert "was computed under other settings (shift differ)" in err
    _, err = _run_cli(args + ["--demos-seed", "1", "--overwrite"], capsys)
    assert "--demos-seed 0" in err and len(err.splitlines()) == 1


def test_robustness_summary():
    """The area over the omega span, the score at the target's omega and at the farthest
    sweep point (both ends where two are as far) and their ratio."""
    omegas = [0.0, 2.0, 4.0, 6.0, 8.0]
    curve = np.array([1.0, 2.0, 4.0, 3.0, 2.0])
    scores = np.broadcast_to(curve, (1, 1, 2, 5))
    r = robustness(scores, omegas, [[4.0]])
    assert r["auc"] == pytest.approx((1.5 + 3 + 3.5 + 2.5) * 2 / 8)
    assert (r["own"], r["farthest"], r["farthest_over_own"]) == (4.0, 1.5, 0.375)
    assert r["farthest_distance"] == 4.0
    r = robustness(scores, omegas, [[6.0]])
    assert (r["own"], r["farthest"]) == (3.0, 1.0)
    assert robustness(np.zeros((1, 1, 1, 5)), omegas, [[0.0]])["farthest_over_own"] is None
