"""CLI behaviour that needs no compile: help, bad input, refusing to overwrite."""

import subprocess
import sys

import pytest

from train import cli


def test_help_for_each_command(capsys):
    for argv in (["--help"], ["quickstart", "--help"], ["render", "--help"]):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 0
    assert "render" in capsys.readouterr().out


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
