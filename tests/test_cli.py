"""CLI behaviour that needs no compile: help, bad input, refusing to overwrite."""

import json
import os
import subprocess
import sys

import pytest
from table_helpers import write_cell

from duskill_base.files import write_json
from train import cli


COMMANDS = ("quickstart", "render", "datasets", "pretrain", "fewshot", "evaluate", "table1",
            "tables", "embeddings", "online", "table2", "reproduce")


def test_help_for_each_command(capsys):
    for argv in [["--help"]] + [[c, "--help"] for c in COMMANDS]:
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 0
        assert f"usage: duskill-mjx {argv[0] if len(argv) > 1 else ''}" in capsys.readouterr().out


@pytest.mark.parametrize("argv, match", [
    (["quickstart", "--domains", "gravity"], "unknown domain 'gravity'"),
    (["quickstart", "--omega", "9"], "outside"),
    (["render", "--sequence", "puck-puck-door-drawer"], "repeats"),
    (["table1", "--data", "/nonexistent", "--methods", "foo"], "unknown method 'foo'"),
    (["table1", "--data", "/nonexistent"], "manifest.json does not exist"),
    (["table1", "--data", "/nonexistent", "--methods", "fist*", "--config",
      "fist*.negatives=others"], "FISTConfig.negatives must be one of"),
    (["table1", "--data", "/nonexistent", "--config", "fist*.negatives=batch"],
     "method 'fist*' is not among --methods"),
    (["evaluate", "--fewshot", "/nonexistent"], "not a `duskill-mjx fewshot` folder"),
    (["fewshot", "--checkpoint", "/nonexistent", "--data", "/nonexistent",
      "--target", "nope"], "unknown target 'nope'"),
    (["reproduce", "--data", "/nonexistent"], "manifest.json does not exist"),
    (["reproduce", "--data", "/nonexistent", "--curve-methods", "dusk"], "unknown method 'dusk'"),
    # online/table2 leave --max-steps at None: their defaults must get past the CLI checks
    (["table2", "--data", "/nonexistent", "--methods", "duskill"], "manifest.json does not exist"),
    (["table2", "--data", "/nonexistent", "--targets-per-level", "0"], "targets_per_level"),
    (["online", "--data", "/nonexistent"], "manifest.json does not exist"),
    (["online", "--data", "/nonexistent", "--sweep", "discount=0.9,0.99"],
     "unknown SAC setting 'discount'"),
    (["online", "--data", "/nonexistent", "--sweep", "actor_start=0,-5"], "actor_start"),
    (["table2", "--data", "/nonexistent", "--sac", "alpha_lr=-1"], "alpha_lr"),
    (["table2", "--data", "/nonexistent", "--sac", "target_kl"], "NAME=VALUE"),
    (["table2", "--data", "/nonexistent", "--records", "/nonexistent.json"],
     "not a readable online record"),
])
def test_bad_input_is_a_clear_error(argv, match):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert match in str(e.value)


def test_negative_max_steps_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["online", "--data", "/nonexistent", "--max-steps", "-1"])
    assert e.value.code == 2 and "--max-steps must be >= 0" in capsys.readouterr().err


def test_existing_output_is_not_overwritten(tmp_path):
    out = tmp_path / "scene.png"
    out.write_bytes(b"keep")
    with pytest.raises(SystemExit) as e:
        cli.main(["render", "--out", str(out)])
    assert "exists" in str(e.value) and out.read_bytes() == b"keep"


def test_console_script_entry():
    r = subprocess.run([sys.executable, "-m", "train.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "quickstart" in r.stdout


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
    with pytest.raises(SystemExit, match="unknown level 'level9'"):
        cli.main(["tables", src, "--out", str(tmp_path / "o2"), "--levels", "level9"])
    assert not (tmp_path / "o2").exists()
    assert cli.main(["tables", src, "--out", out, "--overwrite", "--domains", "wind"]) == 0
    (tmp_path / "src2" / "table1.json").write_text("{")
    with pytest.raises(SystemExit, match="table1.json is not valid JSON"):
        cli.main(["tables", src2, "--out", out, "--overwrite", "--domains", "wind"])
