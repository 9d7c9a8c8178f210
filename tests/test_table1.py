"""The table runner (train.table1): finished cells are skipped, deleted ones recomputed,
cached ones of other settings refused before any work, and a twin method's pretrained
models reused (no MJX: run_method is replaced where a cell would be evaluated)."""

import json
import os

import pytest
from table_helpers import empty_root, make_cell, manifest_with_speed_source, write_cell

from duskill_base.files import write_json
from duskill_mjx.methods import make_method
from experts import manifest as mf
from train import cli, table1
from train.cells import cell_path, cell_protocol, load_models
from train.table1 import run_table
from train.table_config import TableConfig, parse_config_overrides


@pytest.fixture
def root(tmp_path):
    return empty_root(tmp_path / "data"), str(tmp_path / "out")


def _record_calls(monkeypatch):
    """run_method replaced by a stub that records the method names it is called with."""
    calls = []
    monkeypatch.setattr(table1, "run_method", lambda cfg, name, cells, log=print:
                        calls.append(name))
    return calls


def test_cache_skips_finished_and_recomputes_deleted(root, monkeypatch):
    data, out = root
    calls = []

    def fake_run_method(cfg, name, cells, log=print):
        calls.append((name, tuple(cells)))
        recs = []
        for d, lv in cells:
            rec = make_cell("DuSkill", d, lv, 3.5)
            if d == "wind":  # the wind cells' own outcomes and per-stage counts
                rec["outcomes"] = dict(reached=3.75, over_constraint=0.0, timed_out=0.25,
                                       cut_off=0.0)
                g = dict(stages=4, completed=3, over_constraint=0, timed_out=1, cut_off=0,
                         not_begun=0)
                rec["stages"] = dict(by_omega={"8": g, "0": dict(g, completed=4, timed_out=0)},
                                     by_subtask={"door": g}, by_position={"1": g})
            write_json(cell_path(cfg.out, name, d, lv), rec)
            recs.append(rec)
        return recs

    monkeypatch.setattr(table1, "run_method", fake_run_method)
    cfg = TableConfig(data=data, out=out, methods=("duskill",), domains=("speed", "wind"),
                      levels=("source", "level3"))
    run_table(cfg, log=lambda m: None)
    assert calls == [("duskill", (("speed", "source"), ("speed", "level3"), ("wind", "source"),
                                  ("wind", "level3")))]
    run_table(cfg, log=lambda m: None)  # all cached: nothing computed
    assert len(calls) == 1
    os.remove(cell_path(out, "duskill", "wind", "level3"))
    run_table(cfg, log=lambda m: None)
    assert calls[-1] == ("duskill", (("wind", "level3"),))
    md = open(os.path.join(out, "table1.md")).read()
    assert "3.50 ± 0.10" in md and "3.81 ± 0.06" in md  # ours and the paper's speed/level3
    assert "duskill/speed: 0.0%" in md  # Source -> Level 3 drop
    assert "| DuSkill | wind | level3 | 3.75 | 0.00 | 0.25 |  |" in md  # why stages failed
    assert "| DuSkill | speed | level3 | 3.50 | 0.00 | 0.50 |  |" in md
    # which stages failed: omega columns in numeric order, sub-tasks that occur, positions;
    # only the cells that record per-stage counts
    assert "| method | domain | level | omega 0 | omega 8 | door | stage 1 |" in md
    assert ("| DuSkill | wind | level3 | 1.00 (0.00) | 0.75 (0.25) | 0.75 (0.25) | "
            "0.75 (0.25) |") in md
    assert "| DuSkill | speed | level3 | 1.00" not in md
    record = json.load(open(os.path.join(out, "table1.json")))
    assert len(record["cells"]) == 4


def test_missing_dataset_root_fails_before_work(tmp_path):
    cfg = TableConfig(data=str(tmp_path / "none"), out=str(tmp_path / "out"))
    with pytest.raises(FileNotFoundError):
        run_table(cfg, log=lambda m: None)


def test_twin_methods_share_a_cells_pretraining(tmp_path):
    """SPiRL-c* pretrains exactly as SPiRL-c: a table run loads the twin's kept models for a
    cell of equal pretraining identity instead of training them again (and its own, on a
    rerun), and trains anew where the identity differs (another first seed here)."""
    import jax
    import numpy as np

    from duskill_mjx.methods.spirl import SPiRLConfig
    from test_data_sampler import make_traj, write_train_root

    root = str(tmp_path / "data")
    traj = make_traj((12, 9, 14, 3, 11))
    write_train_root(root, {("speed", "source"): traj})
    tiny = SPiRLConfig(hidden=8, depth=1, horizon=3, latent=2, batch_size=4, num_steps=4)
    out = str(tmp_path / "out")

    def cells(name, seed=0):
        cfg = TableConfig(data=root, out=out, methods=(name,), domains=("speed",),
                          levels=("source",), seeds=2, seed=seed, chunk=2,
                          method_overrides=((name, {"config": tiny}),))
        method = make_method(name, config=tiny)
        logs = []
        params, info = table1.pretrain_cells(cfg, name, method, [("speed", "source")],
                                             [traj], logs.append)
        return params, info[0], logs

    plain, info, logs = cells("spirl-c")
    assert info["pretrained_by"] == "spirl-c" and any("pretraining 1 cell" in m for m in logs)
    star, info, logs = cells("spirl-c*")
    assert info["pretrained_by"] == "spirl-c" and not any("pretraining 1" in m for m in logs)
    assert any("the pretrained models kept by spirl-c " in m for m in logs)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(star)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    kept = load_models(out, "spirl-c*", "speed", "source", make_method("spirl-c*", config=tiny))
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(kept)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other, info, logs = cells("spirl-c*", seed=1)  # another identity: trained anew
    assert info["pretrained_by"] == "spirl-c*" and any("pretraining 1 cell" in m for m in logs)
    assert not np.array_equal(np.asarray(jax.tree.leaves(other)[0]),
                              np.asarray(jax.tree.leaves(plain)[0]))
    _, info, _ = cells("spirl*")  # SPiRL's twin is plain SPiRL (open loop), not SPiRL-c
    assert info["pretrained_by"] == "spirl*"
    again, info, logs = cells("spirl-c*", seed=1)  # a rerun: its own kept models
    assert info["pretrained_by"] == "spirl-c*" and not any("pretraining 1" in m for m in logs)
    assert any("the pretrained models kept by spirl-c* " in m for m in logs)
    for a, b in zip(jax.tree.leaves(other), jax.tree.leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_cached_cell_of_another_config_is_refused_before_work(root, monkeypatch):
    data, out = root
    calls = _record_calls(monkeypatch)
    write_cell(out, "FIST*", "speed", "source", 2.0)
    same = TableConfig(data=data, out=out, methods=("bc", "fist*"), domains=("speed",),
                       levels=("source",))
    run_table(same, log=lambda m: None)  # the cached cell matches: only bc is computed
    assert calls == ["bc"]
    other = TableConfig(data=data, out=out, methods=("bc", "fist*"), domains=("speed",),
                        levels=("source",), method_overrides=parse_config_overrides(
                            ["fist*.negatives=batch"], ("fist*",)))
    with pytest.raises(ValueError, match="negatives: cached 'episode', now 'batch'"):
        run_table(other, log=lambda m: None)
    assert calls == ["bc"]  # refused before bc's cell was computed again


def test_cached_cell_computed_under_other_settings_is_refused_before_work(tmp_path,
                                                                           monkeypatch):
    """A cached cell is reused only under the settings it was computed with: another seed
    count, first seed, episode count or cap, pretraining length, few-shot schedule or
    few-shot dataset is refused, naming the field, before any cell is computed; a cell that
    records fewer of these fields (the published Table 3 cells have no ``max_steps`` and
    ``fewshot_data``) is compared on those it has."""
    from duskill_mjx.fewshot import FewShotConfig
    from test_data_sampler import make_traj

    root, out = str(tmp_path / "data"), str(tmp_path / "out")
    traj = make_traj((12, 9, 14))
    manifest_with_speed_source(root, traj)
    calls = _record_calls(monkeypatch)
    base = dict(data=root, out=out, domains=("speed",), levels=("source",))
    cfg = TableConfig(methods=("bc",), **base)
    rec = write_cell(out, "BC", "speed", "source", 3.0, **cell_protocol(
        cfg, "bc", make_method("bc"), "speed", "source", mf.read_manifest(root)))
    run_table(cfg, log=lambda m: None)
    assert calls == []  # the same settings: cached
    for change, field in [(dict(seeds=2), "pretrain_identity"),
                          (dict(seed=1), "pretrain_identity"),
                          (dict(pretrain_steps=1000), "pretrain_identity"),
                          (dict(episodes=3), "episodes_per_target_and_seed"),
                          (dict(max_steps=100), "max_steps"),
                          (dict(fewshot=FewShotConfig(steps=20)), "fewshot")]:
        other = TableConfig(methods=("duskill", "bc"), **base, **change)
        with pytest.raises(ValueError, match=f"other settings \\({field}: cached"):
            run_table(other, log=lambda m: None)
    # the command refuses it as a plain error, before any work
    with pytest.raises(SystemExit, match="^error: .*max_steps: cached None, now 100"):
        cli.main(["table1", "--data", root, "--out", out, "--methods", "duskill", "bc",
                  "--domains", "speed", "--levels", "source", "--max-steps", "100"])
    manifest_with_speed_source(root, traj, fewshot_sha="c" * 64)  # the shots regenerated
    with pytest.raises(ValueError, match="fewshot_data: cached"):
        run_table(TableConfig(methods=("duskill", "bc"), **base), log=lambda m: None)
    assert calls == []  # each refused before DuSkill's cells were computed
    fewer = {k: v for k, v in rec.items() if k not in ("max_steps", "fewshot_data")}
    write_json(cell_path(out, "bc", "speed", "source"), fewer)
    run_table(cfg, log=lambda m: None)
    assert calls == []


def test_cached_cell_without_a_config_is_refused(root, monkeypatch):
    """A cell records its method's config; one without is refused, naming the fields."""
    data, out = root
    calls = _record_calls(monkeypatch)
    rec = make_cell("BC", "speed", "source", 3.0)
    del rec["config"]
    write_json(cell_path(out, "bc", "speed", "source"), rec)
    with pytest.raises(ValueError, match="another config of BC .*lr: cached '<absent>'"):
        run_table(TableConfig(data=data, out=out, methods=("bc",), domains=("speed",),
                              levels=("source",)), log=lambda m: None)
    assert calls == []


def test_sampler_is_a_recorded_config_field_that_pretraining_ignores(tmp_path, monkeypatch):
    """--sample-steps sets the diffusion methods' config field, so a cell records its
    sampler and a cached cell of another sampler is refused; the pretraining identity holds
    the sampler fields at their defaults, so a DDIM cell loads the full sampler's models;
    bad values fail before any work."""
    import jax
    import jax.numpy as jnp

    from duskill_mjx.config import DuSkillConfig, pretraining_view
    from duskill_mjx.methods.spirl import SPiRLConfig
    from test_data_sampler import make_traj
    from train.cells import pretrain_identity
    from train.table_config import sampler_items

    root, out = str(tmp_path / "data"), str(tmp_path / "out")
    manifest_with_speed_source(root, make_traj((12, 9, 14)))
    manifest = mf.read_manifest(root)
    cfg = TableConfig(data=root, out=out, methods=("duskill",), domains=("speed",),
                      levels=("source",))
    ident = lambda config: pretrain_identity(
        cfg, "duskill", make_method("duskill", config=config), "speed", "source", manifest)
    full = ident(DuSkillConfig())
    assert full["config"]["sample_steps"] is None
    for sampler in (dict(sample_steps=10), dict(zeta=0.5), dict(clip_x0=False)):
        assert ident(DuSkillConfig(**sampler)) == full
    assert ident(DuSkillConfig(delta=0.25)) != full  # guidance is trained: not a sampler field
    assert pretraining_view(SPiRLConfig(latent=3)) == SPiRLConfig(latent=3)

    items = sampler_items(("bc", "duskill", "du", "hdu", "spirl-c"), 10)
    assert items == ["duskill.sample_steps=10",
                     "du.sample_steps=10", "hdu.sample_steps=10"]
    assert sampler_items(("duskill",), None) == []
    for methods, steps, match in [(("duskill",), 0, "must be an int >= 1, got 0"),
                                  (("bc", "spirl-c"), 5, "none of the methods")]:
        with pytest.raises(ValueError, match=match):
            sampler_items(methods, steps)

    # the method decodes with its config's sampler: a scan of 5 steps, not the full 50
    tiny = dict(hidden=8, depth=1, time_embed_dim=4, horizon=2, latent_rho=2, latent_sigma=2,
                obs_size=3)
    for steps, length in ((5, "length=5"), (None, "length=50")):
        m = make_method("duskill", config=DuSkillConfig(sample_steps=steps, **tiny))
        params = m.init(jax.random.PRNGKey(0))
        policy = m.init_policy(params)
        text = str(jax.make_jaxpr(lambda o: m.act(params, policy, o, 0, m.init_carry(),
                                                  jax.random.PRNGKey(1))[0])(jnp.zeros(3)))
        assert length in text, steps

    calls = _record_calls(monkeypatch)
    write_cell(out, "DuSkill", "speed", "source", 3.0, **cell_protocol(
        cfg, "duskill", make_method("duskill"), "speed", "source", manifest))
    args = ["table1", "--data", root, "--out", out, "--methods", "duskill", "--domains",
            "speed", "--levels", "source"]
    assert cli.main(args) == 0 and calls == []  # the full sampler's cell: cached
    with pytest.raises(SystemExit, match="another config of DuSkill \\(sample_steps: "
                                         "cached None, now 10\\)"):
        cli.main(args + ["--sample-steps", "10"])
    for extra, match in [(["--sample-steps", "0"], "must be an int >= 1"),
                         (["--sample-steps", "60"], "sample_steps must be None or an int in"),
                         (["--sample-steps", "5", "--config", "duskill.sample_steps=5"],
                          "given twice")]:
        with pytest.raises(SystemExit, match=match):
            cli.main(args + extra)
    assert calls == []
