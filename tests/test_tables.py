"""The table runner's cell cache: finished cells are skipped, deleted ones recomputed, and
corrupt ones refused; the table files put the paper's numbers beside ours (no MJX)."""

import json
import os

import pytest

from experts import manifest as df
from train import tables
from train.tables import CELL_FORMAT, TableConfig, cell_path, load_cell, run_table


def _cell(method, domain, level, mean):
    return dict(format=CELL_FORMAT, method=method, key=method.lower(), domain=domain,
                level=level, mean=mean, std=0.1, per_seed=[mean] * 3, per_target={"t": mean},
                seeds=3, episodes_per_target_and_seed=10, device="test", commit="x")


@pytest.fixture
def root(tmp_path):
    data = tmp_path / "data"
    df.write_manifest(str(data), df.new_manifest({"tool": "test"}, []))
    return str(data), str(tmp_path / "out")


def test_cache_skips_finished_and_recomputes_deleted(root, monkeypatch):
    data, out = root
    calls = []

    def fake_run_method(cfg, name, cells, log=print):
        calls.append((name, tuple(cells)))
        recs = []
        for d, lv in cells:
            rec = _cell("DuSkill", d, lv, 3.5)
            if d == "wind":  # cells of older commits have no outcomes
                rec["outcomes"] = dict(reached=3.75, over_constraint=0.0, timed_out=0.25,
                                       cut_off=0.0)
                g = dict(stages=4, completed=3, over_constraint=0, timed_out=1, cut_off=0,
                         not_begun=0)
                rec["stages"] = dict(by_omega={"8": g, "0": dict(g, completed=4, timed_out=0)},
                                     by_subtask={"door": g}, by_position={"1": g})
            tables.write_json(cell_path(cfg.out, name, d, lv), rec)
            recs.append(rec)
        return recs

    monkeypatch.setattr(tables, "run_method", fake_run_method)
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
    assert "| DuSkill | speed |" not in md
    # which stages failed: omega columns in numeric order, sub-tasks that occur, positions
    assert "| method | domain | level | omega 0 | omega 8 | door | stage 1 |" in md
    assert ("| DuSkill | wind | level3 | 1.00 (0.00) | 0.75 (0.25) | 0.75 (0.25) | "
            "0.75 (0.25) |") in md
    record = json.load(open(os.path.join(out, "table1.json")))
    assert len(record["cells"]) == 4


def test_time_lines_count_each_pass_and_its_pretraining_once():
    """A pass's cells share its pretraining program and its few-shot and evaluation times:
    the time table counts each once per pass, and a twin's loaded models by their loading."""
    def cell(method, pretrained_by, pretrain, fewshot, evaluate, first=None):
        w = dict(pretrain=pretrain, fewshot=fewshot, evaluate=evaluate, evaluate_compile=5.0)
        if first is not None:
            w["pretrain_first_chunk_s"] = first
        return dict(method=method, pretrained_by=pretrained_by, wall_s=w)

    cells = {("spirl-c", "speed", "source"): cell("SPiRL-c", "spirl-c", 100.0, 10.0, 50.0, 20.0),
             ("spirl-c", "speed", "level3"): cell("SPiRL-c", "spirl-c", 100.0, 10.0, 50.0, 20.0),
             ("spirl-c", "wind", "source"): cell("SPiRL-c", "spirl-c", 80.0, 9.0, 40.0, 15.0),
             ("spirl-c*", "speed", "source"): cell("SPiRL-c*", "spirl-c", 1.0, 12.0, 60.0),
             ("spirl-c*", "speed", "level3"): cell("SPiRL-c*", "spirl-c", 2.0, 12.0, 60.0),
             ("bc", "speed", "source"): None}
    lines = tables.time_lines(cells, {"spirl-c": "SPiRL-c", "spirl-c*": "SPiRL-c*"})
    assert "| SPiRL-c | 2 | 3 | 180 (35) | 19 | 90 (10) | 289 |" in lines
    assert "| SPiRL-c* | 1 | 2 | 3 (0) | 12 | 60 (5) | 75 |" in lines
    assert "| all | 3 | 5 | 183 (35) | 31 | 150 (15) | 364 |" in lines
    assert tables.time_lines({("bc", "speed", "source"): None}, {}) == []


def test_corrupt_cell_is_refused(root):
    data, out = root
    path = cell_path(out, "duskill", "speed", "source")
    os.makedirs(os.path.dirname(path))
    with open(path, "w") as f:
        f.write("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_cell(out, "duskill", "speed", "source")


def test_bad_table_config_raises(root):
    data, out = root
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        TableConfig(data=data, out=out, methods=("nope",))
    with pytest.raises(ValueError, match="unknown level"):
        TableConfig(data=data, out=out, levels=("level9",))
    with pytest.raises(ValueError, match="seeds"):
        TableConfig(data=data, out=out, seeds=0)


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

    from duskill_mjx.methods import make_method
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
        params, info = tables.pretrain_cells(cfg, name, method, [("speed", "source")],
                                             [traj], logs.append)
        return params, info[0], logs

    plain, info, logs = cells("spirl-c")
    assert info["pretrained_by"] == "spirl-c" and any("pretraining 1 cell" in m for m in logs)
    star, info, logs = cells("spirl-c*")
    assert info["pretrained_by"] == "spirl-c" and not any("pretraining 1" in m for m in logs)
    assert any("the pretrained models kept by spirl-c " in m for m in logs)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(star)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    kept = tables.load_models(out, "spirl-c*", "speed", "source", make_method("spirl-c*",
                                                                              config=tiny))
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


def test_corrupt_models_record_is_refused(root):
    data, out = root
    path = os.path.join(out, "models", "spirl-c", "speed_source")
    os.makedirs(path)
    with open(path + ".json", "w") as f:
        f.write("{not json")
    with pytest.raises(ValueError, match="speed_source.json is not valid JSON"):
        tables.load_models(out, "spirl-c", "speed", "source")


def test_config_overrides_parse_and_refuse_bad_items():
    from duskill_mjx.methods.fist import FISTConfig

    got = dict(tables.parse_config_overrides(
        ["fist*.negatives=batch", "FIST*.bank_stride=5", "fist*.temperature=0.5",
         "duskill.delta=0.25"], ("fist*", "duskill")))
    assert got["fist*"]["config"] == FISTConfig(negatives="batch", bank_stride=5,
                                                temperature=0.5)
    assert got["duskill"]["config"].delta == 0.25
    assert dict(tables.parse_config_overrides(["fist*.bank_stride=none"], ("fist*",)))[
        "fist*"]["config"].bank_stride is None
    for item, match in [("fist*.negatives", "METHOD.FIELD=VALUE"),
                        ("negatives=batch", "METHOD.FIELD=VALUE"),
                        ("bc.lr=0.1", "not among --methods"),
                        ("fist*.nope=1", "no field 'nope'"),
                        ("fist*.bank_size=big", "bank_size takes int"),
                        ("fist*.negatives=others", "negatives"),
                        ("fist*.bank_size=0", "bank_size")]:
        with pytest.raises(ValueError, match=match):
            tables.parse_config_overrides([item], ("fist*",))
    with pytest.raises(ValueError, match="given twice"):
        tables.parse_config_overrides(["fist*.lr=0.1", "fist*.lr=0.2"], ("fist*",))


def test_cached_cell_of_another_config_is_refused_before_work(root, monkeypatch):
    from duskill_mjx.methods import make_method

    data, out = root
    calls = []
    monkeypatch.setattr(tables, "run_method", lambda cfg, name, cells, log=print:
                        calls.append(name))
    rec = _cell("FIST*", "speed", "source", 2.0)
    rec["config"] = tables.cell_config(make_method("fist*"))
    tables.write_json(cell_path(out, "fist*", "speed", "source"), rec)
    same = TableConfig(data=data, out=out, methods=("bc", "fist*"), domains=("speed",),
                       levels=("source",))
    run_table(same, log=lambda m: None)  # the cached cell matches: only bc is computed
    assert calls == ["bc"]
    other = TableConfig(data=data, out=out, methods=("bc", "fist*"), domains=("speed",),
                        levels=("source",), method_overrides=tables.parse_config_overrides(
                            ["fist*.negatives=batch"], ("fist*",)))
    with pytest.raises(ValueError, match="negatives: cached 'episode', now 'batch'"):
        run_table(other, log=lambda m: None)
    assert calls == ["bc"]  # refused before bc's cell was computed again


def _manifest_with_speed_source(root, traj, fewshot_sha="b" * 64):
    """A manifest (no files) of speed/source's train set and its 3 few-shot targets, every
    few-shot entry with the sha256 ``fewshot_sha``: what cell_protocol reads."""
    from experts import suite

    rel = df.dataset_path("speed", "source", "train")
    entry = lambda rel, split, configs, sha: df.dataset_entry(
        rel, "speed", "source", split, configs, traj, sha, requested=5, attempts=5, failed=0,
        success_rate=1.0)
    entries = [entry(rel, "train", list(suite.configs("source", "train")), "a" * 64)]
    for t in suite.configs("source", "fewshot"):
        entries.append(entry(df.dataset_path("speed", "source", "fewshot", t), "fewshot", [t],
                             fewshot_sha))
    df.write_manifest(root, df.new_manifest({"tool": "test"}, entries), overwrite=True)


def test_cached_cell_computed_under_other_settings_is_refused_before_work(tmp_path,
                                                                           monkeypatch):
    """A cached cell is reused only under the settings it was computed with: another seed
    count, first seed, episode count or cap, pretraining length, few-shot schedule or
    few-shot dataset is refused, naming the field, before any cell is computed; a cell of
    an older commit, which records fewer of these fields, is compared on those it has."""
    from duskill_mjx.fewshot import FewShotConfig
    from duskill_mjx.methods import make_method
    from test_data_sampler import make_traj

    root, out = str(tmp_path / "data"), str(tmp_path / "out")
    traj = make_traj((12, 9, 14))
    _manifest_with_speed_source(root, traj)
    calls = []
    monkeypatch.setattr(tables, "run_method", lambda cfg, name, cells, log=print:
                        calls.append(name))
    base = dict(data=root, out=out, domains=("speed",), levels=("source",))
    cfg = TableConfig(methods=("bc",), **base)
    rec = dict(_cell("BC", "speed", "source", 3.0), config=tables.cell_config(make_method("bc")),
               **tables.cell_protocol(cfg, "bc", make_method("bc"), "speed", "source",
                                      df.read_manifest(root)))
    tables.write_json(cell_path(out, "bc", "speed", "source"), rec)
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
    from train import cli  # the command refuses it as a plain error, before any work
    with pytest.raises(SystemExit, match="^error: .*max_steps: cached None, now 100"):
        cli.main(["table1", "--data", root, "--out", out, "--methods", "duskill", "bc",
                  "--domains", "speed", "--levels", "source", "--max-steps", "100"])
    _manifest_with_speed_source(root, traj, fewshot_sha="c" * 64)  # the shots regenerated
    with pytest.raises(ValueError, match="fewshot_data: cached"):
        run_table(TableConfig(methods=("duskill", "bc"), **base), log=lambda m: None)
    assert calls == []  # each refused before DuSkill's cells were computed
    old = {k: v for k, v in rec.items() if k not in ("max_steps", "fewshot_data")}
    tables.write_json(cell_path(out, "bc", "speed", "source"), old)  # an older commit's cell
    run_table(cfg, log=lambda m: None)
    assert calls == []


def test_sampler_is_a_recorded_config_field_that_pretraining_ignores(tmp_path, monkeypatch):
    """--sample-steps sets the diffusion methods' config field, so a cell records its
    sampler and a cached cell of another sampler is refused; the pretraining identity holds
    the sampler fields at their defaults, so a DDIM cell loads the full sampler's models;
    bad values fail before any work."""
    import jax
    import jax.numpy as jnp

    from duskill_mjx.config import DuSkillConfig, pretraining_view
    from duskill_mjx.methods import make_method
    from duskill_mjx.methods.spirl import SPiRLConfig
    from test_data_sampler import make_traj

    root, out = str(tmp_path / "data"), str(tmp_path / "out")
    _manifest_with_speed_source(root, make_traj((12, 9, 14)))
    manifest = df.read_manifest(root)
    cfg = TableConfig(data=root, out=out, methods=("duskill",), domains=("speed",),
                      levels=("source",))
    ident = lambda config: tables.pretrain_identity(
        cfg, "duskill", make_method("duskill", config=config), "speed", "source", manifest)
    full = ident(DuSkillConfig())
    assert full["config"]["sample_steps"] is None
    for sampler in (dict(sample_steps=10), dict(zeta=0.5), dict(clip_x0=False)):
        assert ident(DuSkillConfig(**sampler)) == full
    assert ident(DuSkillConfig(delta=0.25)) != full  # guidance is trained: not a sampler field
    assert pretraining_view(SPiRLConfig(latent=3)) == SPiRLConfig(latent=3)

    items = tables.sampler_items(("bc", "duskill", "DuSkill*", "du", "hdu", "spirl-c"), 10)
    assert items == ["duskill.sample_steps=10", "duskill*.sample_steps=10",
                     "du.sample_steps=10", "hdu.sample_steps=10"]
    assert tables.sampler_items(("duskill",), None) == []
    for methods, steps, match in [(("duskill",), 0, "must be an int >= 1, got 0"),
                                  (("bc", "spirl-c"), 5, "none of the methods")]:
        with pytest.raises(ValueError, match=match):
            tables.sampler_items(methods, steps)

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

    from train import cli
    calls = []
    monkeypatch.setattr(tables, "run_method", lambda cfg, name, cells, log=print:
                        calls.append(name))
    method = make_method("duskill")
    rec = dict(_cell("DuSkill", "speed", "source", 3.0), config=tables.cell_config(method),
               **tables.cell_protocol(cfg, "duskill", method, "speed", "source", manifest))
    tables.write_json(cell_path(out, "duskill", "speed", "source"), rec)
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


def test_gather_cells_makes_one_table_of_several_runs(tmp_path):
    """Cells of runs made elsewhere join one table; a conflict is refused before any write."""
    a, b, out = (str(tmp_path / n) for n in ("a", "b", "out"))
    tables.write_json(cell_path(a, "duskill", "speed", "source"),
                      _cell("DuSkill", "speed", "source", 3.9))
    tables.write_json(cell_path(a, "spirl-c*", "speed", "level3"),
                      _cell("SPiRL-c*", "speed", "level3", 3.2))
    tables.write_json(cell_path(b, "duskill", "speed", "level3"),
                      _cell("DuSkill", "speed", "level3", 3.4))
    # the same cell in two sources with the same bytes is fine
    tables.write_json(cell_path(b, "spirl-c*", "speed", "level3"),
                      _cell("SPiRL-c*", "speed", "level3", 3.2))
    keys = tables.gather_cells([a, b], out)
    assert keys == [("duskill", "speed", "level3"), ("duskill", "speed", "source"),
                    ("spirl-c*", "speed", "level3")]
    tables.write_tables(TableConfig(data="-", out=out, methods=("spirl-c*", "duskill"),
                                    domains=("speed",)))
    md = open(os.path.join(out, "table1.md")).read()
    assert "| speed | level3 | 3.20 ± 0.10 | 3.12 ± 0.22 | 3.40 ± 0.10 | 3.81 ± 0.06 |" in md
    assert "duskill/speed: 12.8%" in md  # 1 - 3.4 / 3.9, across the two sources

    c = tmp_path / "c"  # another run's different copy of a cell already gathered
    tables.write_json(cell_path(str(c), "duskill", "speed", "level3"),
                      _cell("DuSkill", "speed", "level3", 2.0))
    tables.write_json(cell_path(str(c), "duskill", "wind", "level3"),
                      _cell("DuSkill", "wind", "level3", 2.0))
    with pytest.raises(ValueError, match="different content"):
        tables.gather_cells([b, str(c)], str(tmp_path / "out2"))
    assert not (tmp_path / "out2").exists()
    # a selection gathers only its cells: the conflict outside it neither blocks nor travels
    assert tables.gather_cells([b, str(c)], str(tmp_path / "out3"), domains=("wind",)) == [
        ("duskill", "wind", "level3")]
    assert tables.gather_cells([a, b], str(tmp_path / "out3"), methods=("spirl-c*",),
                               levels=("level3",)) == [("spirl-c*", "speed", "level3")]
    assert sorted(os.listdir(tmp_path / "out3" / "cells")) == ["duskill", "spirl-c*"]
    assert load_cell(str(tmp_path / "out3"), "duskill", "speed", "level3") is None
    with pytest.raises(ValueError, match="exists and differs"):
        tables.gather_cells([str(c)], out)
    assert load_cell(out, "duskill", "wind", "level3") is None  # nothing written
    tables.gather_cells([str(c)], out, overwrite=True)
    assert load_cell(out, "duskill", "speed", "level3")["mean"] == 2.0

    bad = tmp_path / "bad" / "cells" / "duskill"
    bad.mkdir(parents=True)
    (bad / "speed-source.json").write_text("{}")
    with pytest.raises(ValueError, match="speed-source.json is not a cell"):
        tables.gather_cells([str(tmp_path / "bad")], out)
    with pytest.raises(ValueError, match="has no cells/ folder"):
        tables.gather_cells([str(tmp_path / "nothing")], out)


def test_tables_command_refuses_to_overwrite_a_table(tmp_path, capsys):
    from train.cli import main

    src, out = str(tmp_path / "src"), str(tmp_path / "out")
    tables.write_json(cell_path(src, "bc", "wind", "source"), _cell("BC", "wind", "source", 3.9))
    src2 = str(tmp_path / "src2")  # a run that wrote its own table, with its time
    tables.write_json(cell_path(src2, "bc", "wind", "level1"), _cell("BC", "wind", "level1", 3.7))
    tables.write_json(os.path.join(src2, "table1.json"), {"wall_s": 412.5})
    assert main(["tables", src, src2, "--out", out, "--domains", "wind"]) == 0
    md = open(os.path.join(out, "table1.md")).read()
    assert "| wind | source | 3.90 ± 0.10 | 3.32 ± 0.41 |" in md
    assert f"gathered from (each run's wall time): {src} (—); {src2} (412.5 s)" in md
    record = json.load(open(os.path.join(out, "table1.json")))
    assert record["wall_s"] is None and record["gathered_from"] == {src: None, src2: 412.5}
    with pytest.raises(SystemExit, match="table1.md exists; pass --overwrite"):
        main(["tables", src, "--out", out])
    with pytest.raises(SystemExit, match="unknown level 'level9'"):
        main(["tables", src, "--out", str(tmp_path / "o2"), "--levels", "level9"])
    assert not (tmp_path / "o2").exists()
    assert main(["tables", src, "--out", out, "--overwrite", "--domains", "wind"]) == 0
    (tmp_path / "src2" / "table1.json").write_text("{")
    with pytest.raises(SystemExit, match="table1.json is not valid JSON"):
        main(["tables", src2, "--out", out, "--overwrite", "--domains", "wind"])


def test_write_curve_writes_every_point_of_every_method(tmp_path):
    from train.reproduce import write_curve

    curves = [dict(method=m, domain="speed", level="level3", seeds=3, device="cpu",
                   curve={1: (1.5 + i, 0.25), 3: (2.0 + i, 0.5), 20: (3.5, 0.0)})
              for i, m in enumerate(("DuSkill", "SPiRL-c"))]
    write_curve(str(tmp_path), curves, (1, 3, 20))
    rows = (tmp_path / "fewshot_curve.csv").read_text().splitlines()
    assert rows[0] == "method,domain,level,trajectories,mean,std,seeds,device"
    assert rows[1:] == [f"{m},speed,level3,{k},{mean:.4f},{std:.4f},3,cpu"
                        for c in curves for m in [c["method"]]
                        for k, (mean, std) in c["curve"].items()]
    back = json.loads((tmp_path / "fewshot_curve.json").read_text())
    assert [c["method"] for c in back] == ["DuSkill", "SPiRL-c"]
    assert (tmp_path / "fewshot_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_curve_cache_computes_each_method_once_and_refuses_other_settings(root, monkeypatch):
    from train import reproduce

    data, out = root
    shots = os.path.join(os.path.dirname(data), "shots")
    df.write_manifest(shots, df.new_manifest({"tool": "test"}, []))
    computed = []

    def fake_run_method(cfg, name, cells, log=print):  # the Level-3 cell the curve needs
        rec = _cell(name, "speed", "level3", 3.0)
        rec["pretrain_identity"] = {"pretrain": name, "steps": cfg.pretrain_steps}
        tables.write_json(cell_path(cfg.out, name, "speed", "level3"), rec)

    def fake_curve(cfg, name, domain, level, shots_data, ks, log=print):
        computed.append(name)
        return dict(method=name, domain=domain, level=level, seeds=3, device="test",
                    curve={k: (1.0 + k / 10, 0.1) for k in ks})

    monkeypatch.setattr(reproduce, "run_method", fake_run_method)
    monkeypatch.setattr(reproduce, "fewshot_curve", fake_curve)
    cfg = TableConfig(data=data, out=out, methods=("duskill", "spirl-c"), levels=("level3",))
    first = reproduce.cached_curve(cfg, "duskill", shots, (1, 5), log=lambda m: None)
    again = reproduce.cached_curve(cfg, "duskill", shots, (1, 5), log=lambda m: None)
    assert computed == ["duskill"] and again["curve"] == first["curve"] == {1: (1.1, 0.1),
                                                                            5: (1.5, 0.1)}
    reproduce.cached_curve(cfg, "spirl-c", shots, (1, 5), log=lambda m: None)
    assert computed == ["duskill", "spirl-c"]  # a method added later computes alone
    with pytest.raises(ValueError, match=r"other settings \(shots\)"):
        reproduce.cached_curve(cfg, "duskill", shots, (1, 3, 5), log=lambda m: None)
    other = TableConfig(data=data, out=out, methods=("duskill",), levels=("level3",),
                        episodes=5)
    with pytest.raises(ValueError, match=r"other settings \(episodes\)"):
        reproduce.cached_curve(other, "duskill", shots, (1, 5), log=lambda m: None)
    assert computed == ["duskill", "spirl-c"]


def _shots_manifest(root, trajectories, skip_last=False):
    """A manifest listing a few-shot set of ``trajectories`` per speed Level-3 target."""
    from experts import suite

    targets = suite.configs("level3", "fewshot")
    entries = [dict(file=df.dataset_path("speed", "level3", "fewshot", t), domain="speed",
                    level="level3", split="fewshot", configs=[df.config_to_json(t)],
                    trajectories=trajectories, requested=trajectories, attempts=trajectories,
                    failed=0, success_rate=1.0, seeds=list(range(trajectories)),
                    sha256="0" * 64, shape={"T": 10})
               for t in targets[:len(targets) - skip_last]]
    df.write_manifest(root, df.new_manifest({"tool": "test"}, entries))
    return root


def test_reproduce_refuses_short_shots_data_before_any_table_runs(root, tmp_path, monkeypatch):
    """The curve's few-shot folder is checked against max(shots) up front, so a folder made
    with the default 3 few-shot trajectories fails at once, not after Tables 1 to 3."""
    from train import reproduce

    data, out = root
    ran = []
    monkeypatch.setattr(reproduce, "run_table", lambda *a, **k: ran.append("table"))
    short = _shots_manifest(str(tmp_path / "short"), 3)
    with pytest.raises(ValueError, match=r"short/manifest.json: speed/level3/fewshot/.*\.npz "
                                         r"has 3 trajectories, the curve needs 20"):
        reproduce.reproduce(data, out, shots_data=short, parts=("table1", "curve"))
    gap = _shots_manifest(str(tmp_path / "gap"), 20, skip_last=True)
    with pytest.raises(ValueError, match=r"gap/manifest.json: speed/level3/fewshot has no config"):
        reproduce.reproduce(data, out, shots_data=gap, parts=("table1", "curve"))
    with pytest.raises(ValueError, match="unknown preset 'gpu'"):
        reproduce.reproduce(data, out, preset="gpu", parts=("table2",))
    assert ran == [] and not os.path.exists(out)
    reproduce.check_shots_data(short, reproduce.curve_shots("cpu", (1, 3, 5, 10, 20)))  # <= 2
    reproduce.check_shots_data(_shots_manifest(str(tmp_path / "full"), 20), (1, 20))
    with pytest.raises(ValueError, match="at least 1"):
        reproduce.check_shots_data(short, (0, 2))


def test_curves_draw_every_band_under_every_line():
    """A later method's std band must not hide an earlier method's line (session 37's
    device-drawn few-shot figure lost DuSkill's line under SPiRL-c*'s band): DuSkill's
    line at 2.0 lies inside SPiRL-c's band (2.5 +- 1) and keeps its own colour."""
    import io

    from PIL import Image

    from train.table2 import _COLORS, draw_curves

    pts = lambda m, s: [(x, m, s) for x in (0, 10, 20)]  # noqa: E731
    series = [("DuSkill", "level3", pts(2.0, 0.0)), ("SPiRL-c", "level3", pts(2.5, 1.0))]
    png = draw_curves(series, ["t"], ["level3"], 20, x_ticks=[0, 10, 20])
    img = Image.open(io.BytesIO(png)).convert("RGB")
    w, h = img.size
    # the panel's plot box: x from 55 to w - 15, y from 46 (stage 4) to h - 50 (stage 0)
    x, y = (55 + w - 15) // 2 + 7, round(h - 50 - (h - 50 - 46) * 2.0 / 4.0)
    assert img.getpixel((x, y)) == _COLORS["DuSkill"]


def test_table_names_the_settings_its_cells_were_computed_under(tmp_path):
    """A table of cells from several runs says where their settings differ; cells of older
    commits (no protocol fields) add nothing."""
    out = str(tmp_path / "out")
    fewshot = dict(steps=2000, batch_size=128, lr=None)
    for level, steps, episodes in (("source", 100000, 10), ("level3", 100, 1)):
        cell = _cell("DuSkill", "speed", level, 3.5)
        cell.update(episodes_per_target_and_seed=episodes, max_steps=None, fewshot=fewshot,
                    pretrain_identity=dict(pretrain="duskill", config={}, steps=steps, seeds=3,
                                           seed=0, data="sha"))
        tables.write_json(cell_path(out, "duskill", "speed", level), cell)
    tables.write_json(cell_path(out, "bc", "speed", "source"), _cell("BC", "speed", "source", 3.9))
    cfg = TableConfig(data="-", out=out, methods=("bc", "duskill"), domains=("speed",),
                      levels=("source", "level3"))
    tables.write_tables(cfg)
    md = open(os.path.join(out, "table1.md")).read()
    assert "episodes per target and seed: 1 / 10" in md
    assert "evaluation cap (steps): env's" in md
    assert "DuSkill pretraining steps: 100 / 100000; DuSkill first seed: 0" in md
    assert ("different settings** (episodes per target and seed, DuSkill pretraining steps)"
            in md)
    assert "BC pretraining" not in md  # its cell records no protocol

    tables.write_json(cell_path(out, "duskill", "speed", "level3"),
                      json.load(open(cell_path(out, "duskill", "speed", "source"))) | dict(
                          level="level3"))
    tables.write_tables(cfg)
    md = open(os.path.join(out, "table1.md")).read()
    assert "settings: episodes per target and seed: 10;" in md
    assert "different settings" not in md
