"""The benchmark scripts' output folder: a rerun into a folder holding a published record
stops, naming the file, before any work, unless --overwrite is given."""

import argparse
import os
import subprocess
import sys

import pytest

_BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                      "benchmarks")
sys.path.insert(0, _BENCH)
import report  # noqa: E402  (benchmarks/report.py; the scripts import it the same way)


def _parser(default=None):
    p = argparse.ArgumentParser(prog="bench")
    report.add_out_arguments(p, default=default)
    return p


def test_refuse_overwrite_names_the_file(tmp_path, capsys):
    (tmp_path / "b.json").write_text("{}")
    p = _parser()
    args = p.parse_args(["--out", str(tmp_path)])
    report.refuse_overwrite(p, args, "a.json")  # absent: no error
    with pytest.raises(SystemExit) as e:
        report.refuse_overwrite(p, args, "a.json", "b.json")
    assert e.value.code == 2
    assert f"{tmp_path / 'b.json'} exists; pass --overwrite" in capsys.readouterr().err
    report.refuse_overwrite(p, p.parse_args(["--out", str(tmp_path), "--overwrite"]),
                            "b.json")
    with pytest.raises(SystemExit):  # another folder than --out, as datasets.py's --keep
        report.refuse_overwrite(p, _parser().parse_args(["--out", "/nonexistent"]),
                                "b.json", folder=str(tmp_path))


def test_out_is_required_without_a_default(capsys):
    with pytest.raises(SystemExit):
        _parser().parse_args([])
    assert _parser(default="somewhere").parse_args([]).out == "somewhere"


def test_script_stops_before_its_run(tmp_path):
    """expert_acceptance.py would compile and roll out the expert for minutes on a CPU:
    the refusal comes first."""
    (tmp_path / "expert_acceptance.md").write_text("published\n")
    proc = subprocess.run([sys.executable, os.path.join(_BENCH, "expert_acceptance.py"),
                           "--out", str(tmp_path)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "expert_acceptance.md exists" in proc.stderr
    assert (tmp_path / "expert_acceptance.md").read_text() == "published\n"
