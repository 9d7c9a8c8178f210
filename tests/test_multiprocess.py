"""Several processes on one CPU machine (duskill_base/distributed.py): the variables, the
launcher, a run of 2 processes x 2 forced devices against 1 process x 4, a process that
dies or never comes, and the tables command's files written once.

The comparison (``slow``) runs tests/multiprocess_worker.py both ways at once: the same
4-device programs, so the dataset files, the evaluations' final states, the pretrained,
fine-tuned and online states and their logs must agree bit for bit, and process 0 alone
writes. (Against 1 process x 1 device they agree in every discrete field and in floats up
to what tests/test_sharding.py allows: a partitioned program is compiled differently from
an unpartitioned one.) The three processes compile their programs once each: the
persistent cache's keys of a CPU run of several processes differ by process, and JAX
writes only process 0's, so the worker has process 1 write its own
(multiprocess_worker.cache_every_process); with the cache of tests/conftest.py filled no
process compiles. Measured on a 2-core CPU, with the rest of the suite beside it: about 7
minutes cold; warm, 140 s (250 s while process 1 compiled everything again).
"""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from duskill_base import distributed
from duskill_base.distributed import Settings, process_env, settings_from_env
from duskill_base.lanes import to_host

_HERE = os.path.dirname(os.path.abspath(__file__))
_ROOT = os.path.dirname(_HERE)
WORKER = os.path.join(_HERE, "multiprocess_worker.py")


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in (distributed.ADDRESS_VAR, distributed.COUNT_VAR, distributed.ID_VAR)}
    env["PYTHONPATH"] = os.pathsep.join([_ROOT] + [p for p in [env.get("PYTHONPATH")] if p])
    env.update(extra)
    return env


def _launch(n: int, devices: int, command: list, timeout: float, **flags) -> tuple:
    """(status, output, seconds) of ``python -m duskill_base.distributed``."""
    argv = [sys.executable, "-m", "duskill_base.distributed", "--processes", str(n),
            "--cpu-devices", str(devices)]
    for name, value in flags.items():
        argv += [f"--{name.replace('_', '-')}", str(value)]
    t0 = time.perf_counter()
    proc = subprocess.run(argv + ["--"] + command, cwd=_ROOT, env=_env(), capture_output=True,
                          text=True, timeout=timeout)
    return proc.returncode, proc.stdout + proc.stderr, time.perf_counter() - t0


# ---- the variables and the launcher's environments (no process started) ---------------


def test_settings_from_the_variables():
    assert settings_from_env({}) is None
    assert settings_from_env({"JAX_NUM_PROCESSES": "1"}) is None
    s = settings_from_env({"JAX_COORDINATOR_ADDRESS": "10.0.0.1:8476", "JAX_NUM_PROCESSES": "4",
                           "JAX_PROCESS_ID": "3", "DUSKILL_MJX_TIMEOUT": "60"})
    assert s == Settings(4, 3, "10.0.0.1:8476", timeout_s=60, heartbeat_s=100)
    # A SLURM step or an Open MPI run of several processes: JAX's own detection.
    slurm = {"SLURM_JOB_ID": "7", "SLURM_PROCID": "0", "SLURM_NTASKS": "2"}
    assert settings_from_env(slurm).auto
    assert settings_from_env(dict(slurm, SLURM_NTASKS="1")) is None
    assert settings_from_env({"OMPI_COMM_WORLD_SIZE": "2"}).auto
    assert settings_from_env(dict(slurm, DUSKILL_MJX_DISTRIBUTED="off")) is None
    assert settings_from_env({"DUSKILL_MJX_DISTRIBUTED": "auto"}).auto


@pytest.mark.parametrize("environ, message", [
    ({"JAX_NUM_PROCESSES": "2"}, "needs JAX_PROCESS_ID and JAX_COORDINATOR_ADDRESS"),
    ({"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "2", "JAX_COORDINATOR_ADDRESS": "h:1"},
     r"JAX_PROCESS_ID=2 is not in 0\.\.1"),
    ({"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0", "JAX_COORDINATOR_ADDRESS": "h"},
     "needs a port"),
    ({"JAX_NUM_PROCESSES": "two"}, "'two' is not an integer"),
    ({"JAX_PROCESS_ID": "1"}, "without JAX_NUM_PROCESSES"),
    ({"DUSKILL_MJX_TIMEOUT": "0", "JAX_NUM_PROCESSES": "2"}, "must be >= 1"),
    ({"DUSKILL_MJX_DISTRIBUTED": "maybe"}, "use off or auto"),
])
def test_bad_variables_raise(environ, message):
    with pytest.raises(ValueError, match=message):
        settings_from_env(environ)


def test_process_environments():
    base = {"XLA_FLAGS": "--xla_backend_optimization_level=0 "
                         "--xla_force_host_platform_device_count=8",
            "CUDA_VISIBLE_DEVICES": "4,5,6,7"}
    env = process_env(base, 1, 2, 1234, cpu_devices=2, timeout=30)
    assert (env["JAX_COORDINATOR_ADDRESS"], env["JAX_NUM_PROCESSES"], env["JAX_PROCESS_ID"]) == (
        "127.0.0.1:1234", "2", "1")
    assert env["XLA_FLAGS"] == ("--xla_backend_optimization_level=0 "
                                "--xla_force_host_platform_device_count=2")
    assert env["JAX_PLATFORMS"] == "cpu" and env["DUSKILL_MJX_TIMEOUT"] == "30"
    assert process_env(base, 1, 2, 1, gpus_per_process=2)["CUDA_VISIBLE_DEVICES"] == "6,7"
    assert process_env({}, 2, 4, 1, gpus_per_process=1)["CUDA_VISIBLE_DEVICES"] == "2"
    with pytest.raises(ValueError, match="need 6 GPUs, 4 visible"):
        process_env(base, 2, 3, 1, gpus_per_process=2)


def test_one_process_helpers():
    """In a run of one process the helpers do what the code did without them."""
    assert not distributed.initialize_from_env({}) and distributed.is_main()
    distributed.barrier("nothing to wait for")
    assert distributed.on_main("work", lambda: {"a": [1]}) == {"a": [1]}
    with pytest.raises(ZeroDivisionError):
        distributed.on_main("failing work", lambda: 1 / 0)
    import jax.numpy as jnp

    host = to_host({"x": jnp.arange(3), "n": 2})
    assert isinstance(host["x"], np.ndarray) and host["n"] == 2
    # Joining needs the backend unstarted; this process has computed already.
    several = {"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0",
               "JAX_COORDINATOR_ADDRESS": "127.0.0.1:1"}
    with pytest.raises(RuntimeError, match="came after JAX's first computation"):
        distributed.initialize_from_env(several)


# ---- processes -------------------------------------------------------------------------

_DIES = """
import os, sys, time
from duskill_base import distributed
distributed.initialize_from_env()
import jax, jax.numpy as jnp
from duskill_base.lanes import map_lanes, to_host
if jax.process_index() == 1:
    os._exit(7)
f = jax.jit(lambda x: map_lanes(lambda v: v + 1, (x,)))
for i in range(10 ** 6):  # process 1 is gone: the first gather fails
    to_host(f(jnp.arange(4.0)))
    time.sleep(0.1)
"""


def test_a_process_that_dies_stops_the_others():
    status, out, wall = _launch(2, 2, [sys.executable, "-c", _DIES], timeout=120,
                                heartbeat_timeout=5, grace=20)
    assert status == 7, out[-3000:]
    assert "process 1 of 2 failed first (status 7)" in out
    # Process 0 stopped by itself (not by the launcher's grace), with an error that says
    # why: its collective lost its peer, or the coordinator the heartbeats of process 1.
    assert ("heartbeat" in out or "Connection" in out or "Gloo" in out), out[-3000:]
    assert wall < 60, (wall, out[-3000:])


def test_a_process_that_never_comes_times_out():
    env = dict(JAX_COORDINATOR_ADDRESS="127.0.0.1:1", JAX_NUM_PROCESSES="2",
               JAX_PROCESS_ID="1", DUSKILL_MJX_TIMEOUT="2", JAX_PLATFORMS="cpu")
    code = "from duskill_base import distributed; distributed.initialize_from_env()"
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], cwd=_ROOT, env=_env(**env),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert "process 1 of 2: no coordinator at 127.0.0.1:1 within 2 s" in proc.stderr
    # Process 0 alone waits for the missing one as long as the timeout says, then ends.
    env.update(JAX_PROCESS_ID="0", JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{distributed.free_port()}")
    proc = subprocess.run([sys.executable, "-c", code], cwd=_ROOT, env=_env(**env),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert "process 0 of 2 joins the run" in proc.stderr
    assert "RegisterTask" in proc.stderr or "DEADLINE_EXCEEDED" in proc.stderr, proc.stderr
    assert time.perf_counter() - t0 < 45


@pytest.mark.slow
def test_two_processes_of_two_devices_give_one_process_of_four(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    env = _env()
    env["XLA_FLAGS"] = " ".join(
        [f for f in env.get("XLA_FLAGS", "").split()
         if not f.startswith("--xla_force_host_platform_device_count")]
        + ["--xla_force_host_platform_device_count=4"])
    with open(tmp_path / "one.log", "w") as log:
        ref = subprocess.Popen([sys.executable, WORKER, str(one)], cwd=_ROOT, env=env,
                               stdout=log, stderr=subprocess.STDOUT)
        status, out, _ = _launch(2, 2, [sys.executable, WORKER, str(two)], timeout=900)
        ref.wait(timeout=900)
    assert status == 0, out[-6000:]
    assert ref.returncode == 0, (tmp_path / "one.log").read_text()[-6000:]
    solo = json.loads((one / "process0.json").read_text())
    runs = [json.loads((two / f"process{i}.json").read_text()) for i in range(2)]
    assert (solo["processes"], solo["devices"], solo["joined"]) == (1, 4, False)
    assert [(r["processes"], r["devices"], r["local_devices"], r["joined"]) for r in runs] == [
        (2, 4, 2, True)] * 2
    # The host side once: process 0 wrote the 3 files, process 1 none.
    assert solo["files_written"] == runs[0]["files_written"] == 3
    assert runs[1]["files_written"] == 0
    # Bit for bit: every dataset file (its sha256 and the rest of its entry), on both
    # processes, and the evaluation's final states and scores.
    assert len(solo["datasets"]) == 3
    assert runs[0]["datasets"] == runs[1]["datasets"] == solo["datasets"]
    for entry in solo["datasets"]:
        a = (one / "data" / entry["file"]).read_bytes()
        assert a == (two / "data" / entry["file"]).read_bytes(), entry["file"]
    assert runs[0]["scores"] == runs[1]["scores"] == solo["scores"]
    assert np.asarray(solo["scores"]).max() >= 1  # the expert closed drawers in 150 steps
    a, b = np.load(one / "evaluation.npz"), np.load(two / "evaluation.npz")
    assert sorted(a.files) == sorted(b.files) and len(a.files) > 10
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not (two / "process1").exists() and sorted(os.listdir(two / "data")) == [
        "manifest.json", "speed"]
    _same_training(one, two, solo, runs)


def _entries(folder) -> list:
    """The files and folders of ``folder`` two levels deep (a run's logs, its checkpoints'
    steps), relative, the event files' names (their time and process id) cut to their
    prefix. Not deeper: orbax lays out the arrays of one process (the host copies that
    process 0 writes) otherwise than those of a run of one."""
    out = []
    for dirpath, dirs, names in os.walk(folder):
        rel = os.path.relpath(dirpath, folder)
        if rel.count(os.sep) >= 1:
            continue
        for n in dirs + names:
            path = os.path.normpath(os.path.join(rel, n))
            out.append(path.split(".out.tfevents.")[0] if ".out.tfevents." in path else path)
    return sorted(out)


def _same_training(one, two, solo, runs):
    """The worker's pretraining (stopped and resumed), few-shot, evaluation and online run
    (stopped and resumed): the same on both processes as in one, process 0 alone logging
    and writing."""
    for stage in ("pretrain", "fewshot", "evaluation", "online"):
        assert runs[0][stage] == runs[1][stage] == solo[stage], stage
    pt, fs, ev, online = (solo[k] for k in ("pretrain", "fewshot", "evaluation", "online"))
    # the parameters trained, those load_pretrained read back, those the few-shot and the
    # evaluation started from: one digest
    assert pt["params"] == pt["loaded"] == fs["params_sha256"] == ev["params"]
    assert [r["step"] for r in pt["logs"]] == [2, 4] and fs["runs"] == len(ev["per_seed"]) == 4
    assert [r["chunk"] for r in online["logs"]] == [0, 1, 2, 3]
    # both runs resumed their first chunk's checkpoint; process 1 logged nothing
    for record in (solo, runs[0]):
        assert any("resumed from step 2" in m for m in record["messages"]), record["messages"]
        assert any("resumed after chunk 1" in m for m in record["messages"])
    assert runs[1]["messages"] == []
    # Process 0 alone wrote: process 1 made, opened, moved or removed nothing in OUT; every
    # file of the run folders is one that process 0 wrote or moved into place (orbax's
    # arrays are written by tensorstore, in a folder that it renames), and the folders hold
    # the logs and checkpoint steps of 1 process's run.
    assert runs[1]["written"] == {"opened": [], "moved_to": [], "made_or_removed": []}
    mine = runs[0]["written"]
    for run in ("pt", "fs", "online"):
        assert _entries(one / run) == _entries(two / run), run
        for dirpath, _, names in os.walk(two / run):
            for n in names:
                rel = os.path.relpath(os.path.join(dirpath, n), two)
                placed = [rel]  # the file, or a folder above it, moved into place
                while os.path.dirname(placed[-1]):
                    placed.append(os.path.dirname(placed[-1]))
                assert rel in mine["opened"] or any(p in mine["moved_to"] for p in placed), rel


_TABLES = """
import json, os, sys
sys.path.insert(0, {tests!r})
from multiprocess_worker import audit_writes
seen = audit_writes({out!r})
from train import cli
status = cli.main(["tables", {a!r}, {b!r}, "--out", {out!r}, "--methods", "duskill"])
import jax
with open(os.path.join({logs!r}, f"process{{jax.process_index()}}.json"), "w") as f:
    json.dump({{k: sorted(v) for k, v in seen.items()}}, f)
sys.exit(status)
"""


def test_tables_over_two_processes_write_once(tmp_path):
    """``duskill-mjx tables`` in 2 processes: the gathered cells and the table files are
    written by process 0 alone (Python's audit events of each process under --out), and
    they are those of one process."""
    from table_helpers import write_cell

    a, b, logs = (str(tmp_path / n) for n in ("a", "b", "logs"))
    os.makedirs(logs)
    write_cell(a, "DuSkill", "speed", "source", 3.9)
    write_cell(b, "DuSkill", "speed", "level3", 3.4)
    outs = {}
    for n in (1, 2):
        out = str(tmp_path / f"out{n}")
        code = _TABLES.format(tests=_HERE, out=out, a=a, b=b, logs=logs)
        if n == 1:
            proc = subprocess.run([sys.executable, "-c", code], cwd=_ROOT, env=_env(),
                                  capture_output=True, text=True, timeout=300)
            status, text = proc.returncode, proc.stdout + proc.stderr
        else:
            status, text, _ = _launch(2, 1, [sys.executable, "-c", code], timeout=300)
        assert status == 0, text[-3000:]
        outs[n] = {os.path.relpath(os.path.join(d, f), out): open(os.path.join(d, f)).read()
                   for d, _, fs in os.walk(out) for f in fs}
        seen = [json.load(open(os.path.join(logs, f"process{i}.json"))) for i in range(n)]
        assert "table1.md" in seen[0]["opened"] or "table1.md" in seen[0]["moved_to"]
        if n == 2:
            assert not any(seen[1].values()), seen[1]
    assert set(outs[1]) == set(outs[2]) and "cells/duskill/speed_level3.json" in outs[2]
    assert outs[1]["table1.csv"] == outs[2]["table1.csv"]
