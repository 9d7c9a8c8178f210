"""The ``duskill-mjx`` command line: help, the flags' conventions (every default shown,
what help shows accepted), the quickstart run twice, --overwrite and resume semantics of
the run commands (their training replaced by stand-ins), progress bars, and the
``tables`` command. Bad inputs are tests/test_bad_inputs.py's."""

import argparse
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from dataset_helpers import build_root
from table_helpers import write_cell

from duskill_base import progress
from duskill_base.files import write_json
from train import cli, cli_args, cli_scene

COMMANDS = ("quickstart", "render", "datasets", "pretrain", "fewshot", "evaluate", "table1",
            "tables", "embeddings", "online", "table2", "reproduce")


def _subparsers():
    parser = cli.build_parser()
    [sub] = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return sub.choices


def test_help_for_each_command(capsys):
    for argv in [["--help"]] + [[c, "--help"] for c in COMMANDS]:
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 0
        assert f"usage: duskill-mjx {argv[0] if len(argv) > 1 else ''}" in capsys.readouterr().out


def test_every_option_shows_its_default():
    """Each optional flag's help says its default (a value, or what the default means),
    but --help itself and required flags."""
    missing = []
    for name, p in _subparsers().items():
        for a in p._actions:
            if not a.option_strings or a.required or isinstance(a, argparse._HelpAction):
                continue
            if "default" not in (a.help or ""):
                missing.append(f"{name} {a.option_strings[0]}")
    assert not missing, missing


def test_what_help_shows_is_accepted():
    """Counts take scientific notation (help writes 1e5), and each shown default parses."""
    parse = cli.build_parser().parse_args
    args = parse(["pretrain", "--data", "d", "--steps", "1e5", "--chunk", "1e3"])
    assert (args.steps, args.chunk) == (100_000, 1000)
    assert parse(["table1", "--data", "d", "--pretrain-steps", "1e5"]).pretrain_steps == 100_000
    assert parse(["online", "--data", "d", "--env-steps", "3e5"]).env_steps == 300_000
    assert parse(["pretrain", "--data", "d", "--lr", "1e-3"]).lr == 1e-3
    for name, p in _subparsers().items():
        for a in p._actions:
            if a.type is not None and a.default is not None and not a.required:
                for value in a.default if isinstance(a.default, list) else [a.default]:
                    assert a.type(str(value)) == value, (name, a.option_strings)
    count = cli_args.count()
    assert [count(t) for t in ("100000", "1e5", "100_000", "2.0")] == [100_000] * 3 + [2]


def test_flags_follow_one_convention():
    """Plural flags take several values, singular ones one; --out is the output folder of
    every command that writes; --overwrite where a command could replace its outputs."""
    subs = _subparsers()
    for name, p in subs.items():
        opts = {s: a for a in p._actions for s in a.option_strings}
        for flag in ("--domains", "--levels", "--methods"):
            if flag in opts:
                assert opts[flag].nargs == "+", (name, flag)
        for flag in ("--domain", "--level", "--method"):
            if flag in opts and flag + "s" not in opts:
                assert opts[flag].nargs is None, (name, flag)
        assert "--out" in opts, name
    for name in ("quickstart", "render", "datasets", "pretrain", "fewshot", "evaluate",
                 "tables", "embeddings", "online"):
        assert any("--overwrite" in a.option_strings for a in subs[name]._actions), name
    for name in ("pretrain", "fewshot"):
        assert any("--method" in a.option_strings for a in subs[name]._actions), name
    for name in ("table1", "online", "table2"):
        flags = {s for a in subs[name]._actions for s in a.option_strings}
        assert {"--pretrain-steps", "--pretrain-chunk"} <= flags and "--chunk" not in flags


def test_quickstart_runs_again_without_flags(tmp_path):
    """The main job twice in a fresh folder, as a user runs it (a process of its own, which
    chooses MuJoCo's GL backend before importing it): the second run replaces its own
    picture; a folder given with --out keeps its picture without --overwrite. The
    picture's tiles are each domain's reset (top row) and episode end (bottom row), and
    the end tiles differ."""
    from PIL import Image

    argv = [sys.executable, "-m", "train.cli", "quickstart", "--domains", "speed", "wind",
            "--height", "60", "--width", "80"]
    env = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(
        __file__))))
    run = lambda extra=(): subprocess.run(argv + list(extra), cwd=tmp_path, env=env,  # noqa
                                          capture_output=True, text=True)
    r = run()
    assert r.returncode == 0, r.stderr
    png = tmp_path / cli_scene.QUICKSTART_OUT / "scene.png"
    stamp = png.stat().st_mtime_ns
    r = run()
    assert r.returncode == 0 and "stages completed" in r.stdout, r.stderr
    assert png.stat().st_mtime_ns != stamp  # replaced
    img = np.asarray(Image.open(png))
    assert img.shape == (2 * 60 + 4, 2 * 80 + 4, 3)
    end_speed, end_wind = img[64:, :80].astype(int), img[64:, 84:].astype(int)
    assert np.abs(end_speed - end_wind).mean() > 1.0
    stamp = png.stat().st_mtime_ns
    r = run(["--out", cli_scene.QUICKSTART_OUT])
    assert r.returncode == 1 and "scene.png exists; pass --overwrite" in r.stderr
    assert png.stat().st_mtime_ns == stamp


def test_pretrain_resumes_or_starts_afresh(tmp_path, monkeypatch):
    """Without --overwrite an existing run folder is resumed (its checkpoints are handed
    to pretraining); with it, the folder is deleted first."""
    root = str(tmp_path / "data")
    build_root(root)
    out = tmp_path / "run"
    seen = []

    def fake_pretrain(method, data, cfg, log, **kw):
        seen.append((method.name, os.path.isdir(cfg.checkpoint_dir), cfg.steps, cfg.chunk))
        os.makedirs(os.path.join(cfg.checkpoint_dir, str(cfg.steps)), exist_ok=True)
        return None, [{"step": cfg.steps}]

    monkeypatch.setattr(cli, "pretrain", fake_pretrain)
    argv = ["pretrain", "--data", root, "--level", "level2", "--steps", "4", "--chunk", "2",
            "--out", str(out), "--method", "bc"]
    assert cli.main(argv) == 0
    (out / "mine.txt").write_text("x")
    assert cli.main(argv) == 0
    assert (out / "mine.txt").exists()  # resumed: the folder kept
    assert cli.main(argv + ["--overwrite"]) == 0
    assert not (out / "mine.txt").exists()
    assert seen == [("BC", False, 4, 2), ("BC", True, 4, 2), ("BC", False, 4, 2)]


def test_fewshot_resumes_or_replaces_a_run_once_the_new_one_is_done(tmp_path, monkeypatch):
    root = str(tmp_path / "data")
    build_root(root)
    out = tmp_path / "fs"
    calls = []

    class Method:
        name = "DuSkill"

    def fake_fewshot(checkpoint, data, domain, level, target, dest, cfg, seed, log):
        calls.append((dest == str(out), (out / "fewshot.json").exists(), cfg.steps))
        os.makedirs(dest, exist_ok=True)
        write_json(os.path.join(dest, "fewshot.json"), {"steps": cfg.steps})

    monkeypatch.setattr(cli, "load_pretrained", lambda c: (Method, None, {}))
    monkeypatch.setattr(cli, "fewshot_run", fake_fewshot)
    target = "puck-button-drawer-door_0-8-0-2"
    argv = ["fewshot", "--checkpoint", "ck", "--data", root, "--level", "level2", "--target",
            target, "--out", str(out), "--steps", "10"]
    assert cli.main(argv) == 0
    assert cli.main(argv) == 0  # resumed in place
    with pytest.raises(SystemExit, match="--method bc: the checkpoint ck was pretrained with "
                                         "DuSkill"):
        cli.main(argv + ["--overwrite", "--method", "bc"])
    assert cli.main(argv[:-1] + ["20", "--overwrite", "--method", "duskill"]) == 0
    # afresh in a folder of its own; the old run kept until the new one was done
    assert calls == [(True, False, 10), (True, True, 10), (False, True, 20)]
    assert json.load(open(out / "fewshot.json")) == {"steps": 20}
    assert sorted(os.listdir(tmp_path)) == ["data", "fs"]


def test_evaluate_writes_into_its_out_folder(tmp_path, monkeypatch):
    fs = tmp_path / "fs"
    fs.mkdir()
    (fs / "fewshot.json").write_text("{}")
    monkeypatch.setattr(cli, "evaluate_run", lambda *a, **k: {"mean": 3.0})
    out = tmp_path / "eval"
    assert cli.main(["evaluate", "--fewshot", str(fs), "--out", str(out)]) == 0
    assert json.load(open(out / "evaluation.json")) == {"mean": 3.0}
    assert cli.main(["evaluate", "--fewshot", str(fs), "--out", str(out), "--overwrite"]) == 0


def test_progress_bars_are_quiet_off_a_terminal(capsys):
    with progress.bar(total=3, desc="x") as b:
        assert b.disable  # pytest's captured stderr is no terminal
        b.update(3)
    with progress.working("y"):
        pass
    assert capsys.readouterr().err == ""
    progress.log("a line")
    assert capsys.readouterr().out == "a line\n"


def test_console_script_entry():
    r = subprocess.run([sys.executable, "-m", "train.cli", "--help"], capture_output=True,
                       text=True)
    assert r.returncode == 0 and "quickstart" in r.stdout
    assert "Failed to import" not in r.stdout  # mujoco.mjx's notes on optional backends
    r = subprocess.run([sys.executable, "-m", "train.cli", "pretrain", "--data", "d",
                        "--steps", "0"], capture_output=True, text=True)
    assert r.returncode == 2 and r.stdout == ""
    assert re.fullmatch(r"error: --steps: '0' is out of range: it must be >= 1 \(see "
                        r"`duskill-mjx pretrain --help`\)\n", r.stderr)


def test_tables_command_refuses_to_overwrite_a_table(tmp_path):
    src, out = str(tmp_path / "src"), str(tmp_path / "out")
    write_cell(src, "BC", "wind", "source", 3.9)
    src2 = str(tmp_path / "src2")  # a run that wrote its own table, with its time
    write_cell(src2, "BC", "wind", "level1", 3.7)
    write_json(os.path.join(src2, "table1.json"), {"wall_s": 412.5})
    assert cli.main(["tables", src, src2, "--out", out, "--domains", "wind"]) == 0
    md = open(os.path.join(out, "table1.md")).read()
    assert "| wind | source | 3.90 ± 0.10 | 3.32 ± 0.41 |" in md
    assert f"gathered from (each run's wall time): {src} (—); {src2} (412.5 s)" in md
    record = json.load(open(os.path.join(out, "table1.json")))
    assert record["wall_s"] is None and record["gathered_from"] == {src: None, src2: 412.5}
    with pytest.raises(SystemExit, match="table1.md exists; pass --overwrite"):
        cli.main(["tables", src, "--out", out])
    assert cli.main(["tables", src, "--out", out, "--overwrite", "--domains", "wind"]) == 0
    (tmp_path / "src2" / "table1.json").write_text("{")
    with pytest.raises(SystemExit, match="table1.json is not valid JSON"):
        cli.main(["tables", src2, "--out", out, "--overwrite", "--domains", "wind"])
