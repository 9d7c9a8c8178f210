"""On a GPU: the same command gives bit-identical results, in one process and across fresh
processes (every command runs with XLA's deterministic GPU ops, duskill_base.xla): a small
dataset suite, and pretraining, few-shot fine-tuning and evaluation on it. Skipped on a
machine without a GPU (tests/conftest.py); each test starts its own processes, so they
run with the CLI's XLA flags, not the test process's."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL_SUITE = ["--domains", "speed", "--levels", "source", "--train-per-config", "2",
               "--fewshot-per-config", "1", "--spare-per-config", "0"]


def _run(*args, timeout=600):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # the CLI's own flags
    proc = subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def _strip(record, folder: str):
    """A record without its timings and the paths inside ``folder``."""
    if isinstance(record, dict):
        return {k: _strip(v, folder) for k, v in record.items()
                if "wall" not in k and not k.endswith("_s")
                and not (isinstance(v, str) and folder in v)}
    if isinstance(record, list):
        return [_strip(v, folder) for v in record]
    return record


@pytest.mark.gpu
def test_dataset_suite_is_bit_identical_in_one_process_and_across_processes(tmp_path):
    _run(os.path.join(ROOT, "benchmarks", "reproducibility.py"), "--out", str(tmp_path),
         "--modes", "deterministic", *SMALL_SUITE)
    record = json.load(open(tmp_path / "reproducibility.json"))["modes"]["deterministic"]
    assert record["same_process"]["datasets"] > 0
    assert record["same_process"]["identical"], record["same_process"]["differences"]
    assert record["fresh_process"]["identical"], record["fresh_process"]["differences"]


@pytest.mark.gpu
def test_pretraining_fewshot_and_evaluation_are_bit_identical_across_processes(tmp_path):
    cli = ["-m", "train.cli"]
    data = str(tmp_path / "data")
    _run(*cli, "datasets", "--out", data, *SMALL_SUITE)
    manifest = json.load(open(os.path.join(data, "manifest.json")))
    target = next(e for e in manifest["datasets"] if e["split"] == "fewshot")["configs"][0]
    name = f"{target['sequence']}_{'-'.join(str(int(w)) for w in target['omega'])}"
    results = []
    for run in ("a", "b"):
        out = tmp_path / run
        _run(*cli, "pretrain", "--data", data, "--steps", "200", "--chunk", "100", "--seeds",
             "2", "--out", str(out / "pt"))
        _run(*cli, "fewshot", "--checkpoint", str(out / "pt" / "checkpoints"), "--data", data,
             "--domain", "speed", "--level", "source", "--target", name, "--steps", "100",
             "--out", str(out / "fs"))
        _run(*cli, "evaluate", "--fewshot", str(out / "fs"), "--episodes", "2", "--max-steps",
             "300", "--out", str(out / "ev"))
        sys.path.insert(0, ROOT)
        from train.pretrain import load_pretrained

        _, params, _ = load_pretrained(str(out / "pt"))
        records = [_strip(json.load(open(p)), str(out)) for p in
                   (out / "fs" / "fewshot.json", out / "ev" / "evaluation.json")]
        results.append((params, records))
    import jax

    (pa, ea), (pb, eb) = results
    leaves_a, leaves_b = jax.tree.leaves(pa), jax.tree.leaves(pb)
    assert len(leaves_a) == len(leaves_b) > 0
    for u, v in zip(leaves_a, leaves_b):
        assert np.asarray(u).tobytes() == np.asarray(v).tobytes()
    assert ea == eb
