"""Kills: a pretraining, a few-shot and an online run SIGKILLed part way (in a subprocess,
on the CPU), then resumed here, end with the parameters and the logs (log.jsonl and the
TensorBoard scalars) of the same run never stopped.

The worker (tests/fault_worker.py) sleeps after each chunk's log line, where the chunk's
log row is written and its checkpoint not yet: the kill lands there, after the first
chunk's checkpoint and the second chunk's row, so the resume also has to drop a row that
its checkpoint does not hold. The runs are tiny (a few chunks of a few steps); the
subprocesses find the programs that this process compiled in the persistent cache.
"""

import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import fault_worker
from duskill_base.runlog import read_jsonl, read_scalars
from train.checkpoints import SEAL

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


@pytest.fixture(scope="module")
def root(tiny_data_root):
    return tiny_data_root


@pytest.fixture(scope="module")
def pretrained(tiny_pretraining):
    """The uninterrupted pretraining: (run folder, final state, log rows)."""
    return tiny_pretraining


def _kill_after_rows(args, log_path: str, rows: int, sealed: int,
                     timeout: float = 240.0) -> None:
    """Starts the worker and SIGKILLs it once ``log_path`` holds ``rows`` rows and the
    checkpoint of step ``sealed`` is sealed (on the saver's thread, while the run goes on)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [ROOT, HERE] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    proc = subprocess.Popen([sys.executable, os.path.join(HERE, "fault_worker.py"), *args],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    t0 = time.monotonic()
    try:
        folder = os.path.dirname(log_path)
        while len(read_jsonl(log_path)) < rows or not os.path.exists(
                os.path.join(folder, "checkpoints", str(sealed), SEAL)):
            if proc.poll() is not None:
                raise AssertionError(f"the worker ended (status {proc.returncode}) before "
                                     f"{rows} log rows:\n{proc.stdout.read()}")
            if time.monotonic() - t0 > timeout:
                raise AssertionError(f"no {rows} log rows in {timeout} s")
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL


def _sealed(folder: str) -> list[int]:
    ckpts = os.path.join(folder, "checkpoints")
    return sorted(int(s) for s in os.listdir(ckpts)
                  if s.isdigit() and os.path.exists(os.path.join(ckpts, s, SEAL)))


def _timeless(rows):
    return [{k: v for k, v in r.items() if not k.endswith("wall_s")} for r in rows]


def _same_leaves(a, b) -> None:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _same_logs(killed: str, full: str) -> None:
    rows = read_jsonl(os.path.join(killed, "log.jsonl"))
    assert _timeless(rows) == _timeless(read_jsonl(os.path.join(full, "log.jsonl")))
    assert read_scalars(killed) == read_scalars(full)


def test_killed_pretraining_resumes_to_the_uninterrupted_end(root, pretrained, tmp_path):
    full, full_state, full_rows = pretrained
    out = str(tmp_path / "killed")
    _kill_after_rows(["pretrain", root, out], os.path.join(out, "log.jsonl"), 2, sealed=4)
    # killed after chunk 2's row, before its checkpoint: the log runs ahead of it
    assert _sealed(out) == [4]
    assert [r["step"] for r in read_jsonl(os.path.join(out, "log.jsonl"))] == [4, 8]
    msgs = []
    state, rows = fault_worker.pretrain_run(root, out, log=msgs.append)
    assert any("resumed from step 4" in m for m in msgs)
    _same_leaves(state.params, full_state.params)
    _same_leaves(state.opt_state, full_state.opt_state)
    assert _timeless(rows) == _timeless(full_rows)
    _same_logs(out, full)
    tags = read_scalars(out)
    assert {"pretrain/loss", "pretrain/rec", "pretrain/kl_rho"} <= set(tags)
    assert [s for s, _ in tags["pretrain/loss"]] == [4, 8, 12]


def test_killed_fewshot_resumes_to_the_uninterrupted_end(root, pretrained, tmp_path):
    from train.checkpoints import restore_tree

    run = pretrained[0]
    full, out = str(tmp_path / "full"), str(tmp_path / "killed")
    rec = fault_worker.fewshot(run, root, full)
    _kill_after_rows(["fewshot", run, root, out], os.path.join(out, "log.jsonl"), 2, sealed=4)
    assert _sealed(out) == [4] and not os.path.exists(os.path.join(out, "fewshot.json"))
    msgs = []
    resumed = fault_worker.fewshot(run, root, out, log=msgs.append)
    assert any("resumed from few-shot step 4" in m for m in msgs)
    assert resumed["metrics"] == rec["metrics"]
    target = jax.tree.map(np.asarray, restore_tree(os.path.join(full, "policy"), None))
    _same_leaves(restore_tree(os.path.join(out, "policy"), target), target)
    _same_logs(out, full)
    tags = read_scalars(out)
    assert [s for s, _ in tags["fewshot/loss"]] == [4, 8, 12]


def test_killed_online_run_resumes_to_the_uninterrupted_end(tmp_path):
    full, out = str(tmp_path / "full"), str(tmp_path / "killed")
    full_state, full_logs = fault_worker.online(full)
    # rows: the warm-up, then chunks 1 and 2 (the kill comes before chunk 2's checkpoint)
    _kill_after_rows(["online", out], os.path.join(out, "log.jsonl"), 3, sealed=1)
    assert _sealed(out) == [1]
    msgs = []
    state, logs = fault_worker.online(out, log=msgs.append)
    assert any("resumed after chunk 1" in m for m in msgs)
    _same_leaves(state, full_state)
    assert _timeless(logs) == _timeless(full_logs)
    _same_logs(out, full)
    rows = read_jsonl(os.path.join(out, "log.jsonl"))
    assert [r["phase"] for r in rows] == ["warmup"] + ["train"] * 3 + ["evaluation"] * 4
    tags = read_scalars(out)
    assert {"train/alpha", "train/critic_loss", "train/q", "train/return", "eval/score",
            "eval/return", "eval/start_score"} <= set(tags)
    assert [s for s, _ in tags["eval/score"]] == [0, 16, 32, 48]
    assert [s for s, _ in tags["train/alpha"]] == [16, 32, 48]
