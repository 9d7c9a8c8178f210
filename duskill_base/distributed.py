"""Several processes, on one machine or many: ``jax.distributed`` from the environment, and
a launcher that starts N local processes for a try on one machine.

Every process runs the same command (``duskill-mjx <job> ...`` unchanged); the CLI calls
:func:`initialize_from_env` first, which joins the processes when the environment says
there are several:

==============================  ===========================================================
``JAX_COORDINATOR_ADDRESS``     ``host:port`` of process 0, where the coordinator listens
                                (JAX's own variable)
``JAX_NUM_PROCESSES``           how many processes the run has (1 or unset: one, nothing
                                to join)
``JAX_PROCESS_ID``              this process's number, 0 .. JAX_NUM_PROCESSES - 1
``JAX_LOCAL_DEVICE_IDS``        optional, JAX's own: the GPUs of this process (``0,1``)
``DUSKILL_MJX_TIMEOUT``         seconds (default 300) to wait for every process to join,
                                and for process 0's host work (writing files) later
``DUSKILL_MJX_HEARTBEAT_TIMEOUT``  seconds (default 100) after which a process that died
                                or hangs without heartbeats makes every other one stop
                                with an error naming it
``DUSKILL_MJX_DISTRIBUTED``     ``off``: never join; ``auto``: JAX's own cluster detection
                                (Kubernetes, TPU pods, mpi4py, ...)
==============================  ===========================================================

Without the three ``JAX_*`` variables, a SLURM step (``srun``, ``SLURM_NTASKS`` > 1) or an
Open MPI run (``mpirun``, ``OMPI_COMM_WORLD_SIZE`` > 1) is detected as JAX detects it
(``jax.distributed.initialize()`` with no arguments). CPU collectives go through gloo.

After joining, the mesh of :mod:`duskill_base.lanes` spans every process's devices: the
dataset suite and the evaluations run their lanes over all of them, pretraining its seeds
and online RL its runs; process 0 alone writes files (:func:`on_main`) and reads
checkpoints back (the others get its arrays through :func:`from_main`), process 0 alone
logs and draws progress bars (:mod:`duskill_base.progress`), and every process returns
the same results.

Try it on one machine, N processes with D forced CPU devices each::

  python -m duskill_base.distributed --processes 2 --cpu-devices 2 -- \\
      duskill-mjx datasets --out out/data --domains speed --levels source

which is the same as starting, for i = 0 and 1 (the port is any free one)::

  JAX_COORDINATOR_ADDRESS=127.0.0.1:8476 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=$i \\
  JAX_PLATFORMS=cpu XLA_FLAGS=--xla_force_host_platform_device_count=2 \\
      duskill-mjx datasets --out out/data --domains speed --levels source &

On a cluster, start the command once per host with the variables set (process 0's host
in JAX_COORDINATOR_ADDRESS), or under ``srun`` / ``mpirun`` with none of them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

ADDRESS_VAR = "JAX_COORDINATOR_ADDRESS"
COUNT_VAR = "JAX_NUM_PROCESSES"
ID_VAR = "JAX_PROCESS_ID"
TIMEOUT_VAR = "DUSKILL_MJX_TIMEOUT"
HEARTBEAT_VAR = "DUSKILL_MJX_HEARTBEAT_TIMEOUT"
SWITCH_VAR = "DUSKILL_MJX_DISTRIBUTED"
DEFAULT_TIMEOUT_S = 300
DEFAULT_HEARTBEAT_S = 100


@dataclasses.dataclass(frozen=True)
class Settings:
    """How to join: from the variables (``auto`` False) or by JAX's cluster detection."""

    processes: Optional[int]
    process_id: Optional[int]
    address: Optional[str]
    timeout_s: int = DEFAULT_TIMEOUT_S
    heartbeat_s: int = DEFAULT_HEARTBEAT_S
    auto: bool = False


def _int(environ: Mapping[str, str], name: str, default: Optional[int] = None,
         low: int = 0) -> Optional[int]:
    raw = environ.get(name, "").strip()
    if not raw:
        return default
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(f"{name}={raw!r} is not an integer") from None
    if value < low:
        raise ValueError(f"{name}={value} must be >= {low}")
    return value


def settings_from_env(environ: Mapping[str, str] = os.environ) -> Optional[Settings]:
    """What the environment asks for: None for a run of one process.

    Raises:
      ValueError: a variable is malformed, or the JAX_* variables are set in part.
    """
    switch = environ.get(SWITCH_VAR, "").strip().lower()
    if switch in ("0", "off", "false", "no"):
        return None
    if switch not in ("", "auto", "1", "on", "true", "yes"):
        raise ValueError(f"{SWITCH_VAR}={switch!r}: use off or auto")
    timeout = _int(environ, TIMEOUT_VAR, DEFAULT_TIMEOUT_S, low=1)
    heartbeat = _int(environ, HEARTBEAT_VAR, DEFAULT_HEARTBEAT_S, low=1)
    count = _int(environ, COUNT_VAR, low=1)
    pid = _int(environ, ID_VAR)
    address = environ.get(ADDRESS_VAR, "").strip() or None
    if count is not None:
        if count == 1:
            return None
        missing = [n for n, v in ((ID_VAR, pid), (ADDRESS_VAR, address)) if v is None]
        if missing:
            raise ValueError(f"{COUNT_VAR}={count} needs {' and '.join(missing)} too "
                             f"(every process: the same {ADDRESS_VAR} and {COUNT_VAR}, its own "
                             f"{ID_VAR} in 0..{count - 1})")
        if pid >= count:
            raise ValueError(f"{ID_VAR}={pid} is not in 0..{count - 1} ({COUNT_VAR}={count})")
        if ":" not in address:
            raise ValueError(f"{ADDRESS_VAR}={address!r} needs a port: host:port")
        return Settings(count, pid, address, timeout, heartbeat)
    if pid is not None:
        raise ValueError(f"{ID_VAR}={pid} is set without {COUNT_VAR}")
    if switch or _cluster_detected(environ):
        return Settings(None, None, address, timeout, heartbeat, auto=True)
    return None


def _cluster_detected(environ: Mapping[str, str]) -> bool:
    """A SLURM step or an Open MPI run of more than one process."""
    def more_than_one(name):
        try:
            return int(environ.get(name, "1")) > 1
        except ValueError:
            return False

    return (("SLURM_JOB_ID" in environ and "SLURM_PROCID" in environ
             and more_than_one("SLURM_NTASKS"))
            or more_than_one("OMPI_COMM_WORLD_SIZE"))


_settings: Optional[Settings] = None
_counters: dict[str, int] = {}


def initialize_from_env(environ: Optional[Mapping[str, str]] = None) -> bool:
    """Joins the processes the environment describes (module docstring); returns whether
    this is a run of several. Call it first, before anything runs on a device. A second
    call does nothing.

    Raises:
      ValueError: malformed variables (:func:`settings_from_env`).
      RuntimeError: the processes did not all join within the timeout, or jax already ran
        something on a device.
    """
    global _settings
    settings = settings_from_env(os.environ if environ is None else environ)
    if settings is None:
        return False
    if jax.distributed.is_initialized():
        return True
    from jax._src import xla_bridge  # JAX's own record of whether a backend has started

    if xla_bridge.backends_are_initialized():
        raise RuntimeError("initialize_from_env() came after JAX's first computation: call it "
                           "before anything runs on a device (the CLI does, in main)")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    kwargs = dict(initialization_timeout=settings.timeout_s,
                  heartbeat_timeout_seconds=settings.heartbeat_s,
                  shutdown_timeout_seconds=settings.timeout_s)
    if not settings.auto:
        kwargs.update(coordinator_address=settings.address,
                      num_processes=settings.processes, process_id=settings.process_id)
    who = ("this process" if settings.auto else
           f"process {settings.process_id} of {settings.processes}")
    # A join that times out ends the process inside jaxlib (a fatal error naming
    # RegisterTask), past any Python handler: this line says what it was waiting for.
    print(f"{who} joins the run at {settings.address or 'the detected coordinator'}, "
          f"waiting up to {settings.timeout_s} s for every process ({TIMEOUT_VAR})",
          file=sys.stderr, flush=True)
    if not settings.auto and settings.process_id:
        _wait_for_coordinator(settings.address, settings.timeout_s, who)
    try:
        jax.distributed.initialize(**kwargs)
    except Exception as e:  # jaxlib's errors (DEADLINE_EXCEEDED, UNAVAILABLE, ...) by release
        first = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
        raise RuntimeError(
            f"{who}: the run's processes did not all join the coordinator "
            f"{settings.address or '(detected)'} within {settings.timeout_s} s "
            f"({TIMEOUT_VAR}): {type(e).__name__}: {first}. Start every process with the "
            f"same {ADDRESS_VAR} and {COUNT_VAR} and its own {ID_VAR}, before anything "
            "runs on a device") from None
    _settings = settings
    _first_collective()
    _stop_the_run_on_errors()
    return True


def _stop_the_run_on_errors() -> None:
    """An uncaught error ends this process at once, past JAX's shutdown barrier: the others
    then fail within a collective or a wait on this one (connection closed), instead of
    waiting in it while this process waits for them at the barrier."""
    previous = sys.excepthook
    who = f"process {jax.process_index()} of {jax.process_count()}"

    def hook(kind, value, traceback):
        previous(kind, value, traceback)
        print(f"{who}: ending after this error; the other processes stop when they next need "
              "this one", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(1)

    sys.excepthook = hook


def _wait_for_coordinator(address: str, timeout: float, who: str) -> None:
    """Waits until process 0's coordinator at ``address`` takes connections; RuntimeError if
    it does not within ``timeout`` seconds."""
    host, _, port = address.rpartition(":")
    host = host.strip("[]")
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection((host, int(port)), timeout=2):
                return
        except OSError as e:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{who}: no coordinator at {address} within {timeout:g} s "
                                   f"({TIMEOUT_VAR}; {e}): is process 0 running, with "
                                   f"{ADDRESS_VAR} naming its host?") from None
            time.sleep(0.5)


def timeout_s() -> int:
    """The run's timeout for host-side waits (:data:`TIMEOUT_VAR`)."""
    return (_settings or settings_from_env() or Settings(None, None, None)).timeout_s


def _first_collective() -> None:
    """One sum over every device of the run, while the processes are in step after joining.

    It checks that they reach each other, and on a CPU it sets up gloo's connections among
    all devices: gloo gives the first collective of a group of devices 30 s for all of them
    to arrive, and later ones as long as they need, so a process that compiles a program
    longer than another (as one loading it from the persistent cache) would otherwise fail
    there."""
    mesh = Mesh(np.array(jax.devices()), ("all",))
    ones = jax.device_put(np.ones(mesh.devices.size, np.int32), NamedSharding(mesh, P("all")))
    total = jax.jit(jnp.sum, out_shardings=NamedSharding(mesh, P()))(ones)
    if int(np.asarray(total)) != mesh.devices.size:
        raise RuntimeError(f"a sum over the run's {mesh.devices.size} devices gave {total}")


def _client():
    from jax._src import distributed

    return distributed.global_state.client


def _key(name: str) -> str:
    """A fresh key for ``name``: every process makes the same calls in the same order."""
    _counters[name] = _counters.get(name, 0) + 1
    return f"duskill_mjx/{name}/{_counters[name]}"


def is_main() -> bool:
    """Whether this is process 0 (always, in a run of one process)."""
    return jax.process_index() == 0


def barrier(name: str, timeout: Optional[float] = None) -> None:
    """Waits until every process got here (nothing in a run of one process)."""
    if jax.process_count() == 1:
        return
    wait = timeout or timeout_s()
    try:
        _client().wait_at_barrier(_key(name), int(wait * 1000))
    except Exception as e:
        raise RuntimeError(f"process {jax.process_index()}: not every process reached "
                           f"{name!r} within {wait:g} s: {type(e).__name__}: "
                           f"{str(e).strip()[:300]}") from None


# Errors of process 0's work that the others raise as they are (same type, same message):
# bad input or a missing or existing file, which a command turns into its one-line error on
# every process alike.
_SHARED_ERRORS = (ValueError, FileNotFoundError, FileExistsError)


def on_main(name: str, work: Callable[[], Any], timeout: Optional[float] = None) -> Any:
    """``work()`` on process 0 alone (the host side: files, manifests), its JSON-able result
    returned on every process. An error of ``work`` is raised on process 0 and on every
    other one: a ValueError, FileNotFoundError or FileExistsError (or a subclass) as that
    type with its message, any other as a RuntimeError naming it. The others wait for at
    most ``timeout`` (default :func:`timeout_s`) seconds."""
    if jax.process_count() == 1:
        return work()
    key = _key(name)
    if jax.process_index() == 0:
        try:
            value = work()
        except BaseException as e:
            shared = next((k.__name__ for k in _SHARED_ERRORS if isinstance(e, k)), None)
            _client().key_value_set(key, json.dumps({"error": f"{type(e).__name__}: {e}",
                                                     "type": shared, "message": str(e)}))
            raise
        _client().key_value_set(key, json.dumps({"value": value}))
        return value
    wait = timeout or timeout_s()
    try:
        record = json.loads(_client().blocking_key_value_get(key, int(wait * 1000)))
    except Exception as e:
        raise RuntimeError(f"process {jax.process_index()}: process 0 did not finish {name!r} "
                           f"within {wait:g} s: {type(e).__name__}: {str(e).strip()[:300]}"
                           ) from None
    if "error" in record:
        shared = {k.__name__: k for k in _SHARED_ERRORS}.get(record.get("type"))
        if shared is not None:
            raise shared(record["message"])
        raise RuntimeError(f"process 0 failed in {name!r}: {record['error']}")
    return record["value"]


def from_main(tree):
    """Process 0's values of ``tree`` (numpy arrays of the same shapes and dtypes on every
    process; what the others pass is ignored) on every process, bit for bit: each leaf goes
    as its bytes, summed as integers with the others' zeros, so that -0.0 and NaN payloads
    come through as they are (a float sum would turn -0.0 into 0.0). In a run of one
    process: the tree as numpy arrays."""
    leaves, treedef = jax.tree.flatten(tree)
    arrays = [np.ascontiguousarray(x) for x in leaves]
    if jax.process_count() == 1:
        return treedef.unflatten(arrays)
    from jax.experimental import multihost_utils

    sent = [i for i, a in enumerate(arrays) if a.size]
    raw = multihost_utils.broadcast_one_to_all([arrays[i].reshape(-1).view(np.uint8)
                                                for i in sent])
    for i, r in zip(sent, raw):
        arrays[i] = np.asarray(r).view(arrays[i].dtype).reshape(arrays[i].shape)
    return treedef.unflatten(arrays)


# ---- the local launcher ---------------------------------------------------------------


def free_port() -> int:
    """A TCP port free on this machine now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_env(base: Mapping[str, str], index: int, processes: int, port: int,
                cpu_devices: Optional[int] = None, gpus_per_process: Optional[int] = None,
                timeout: Optional[int] = None,
                heartbeat: Optional[int] = None) -> dict[str, str]:
    """The environment of local process ``index`` of ``processes``: the coordinator on
    127.0.0.1:``port``, and with ``cpu_devices`` that many forced CPU devices, or with
    ``gpus_per_process`` its own GPUs (of CUDA_VISIBLE_DEVICES, or 0, 1, ...)."""
    env = dict(base)
    env.update({ADDRESS_VAR: f"127.0.0.1:{port}", COUNT_VAR: str(processes),
                ID_VAR: str(index), "PYTHONUNBUFFERED": "1"})
    if timeout:
        env[TIMEOUT_VAR] = str(timeout)
    if heartbeat:
        env[HEARTBEAT_VAR] = str(heartbeat)
    if cpu_devices:
        flags = [f for f in env.get("XLA_FLAGS", "").split()
                 if not f.startswith("--xla_force_host_platform_device_count")]
        env["XLA_FLAGS"] = " ".join(flags + [
            f"--xla_force_host_platform_device_count={cpu_devices}"])
        env["JAX_PLATFORMS"] = "cpu"
    if gpus_per_process:
        visible = [g for g in base.get("CUDA_VISIBLE_DEVICES", "").split(",") if g.strip()]
        visible = visible or [str(g) for g in range(processes * gpus_per_process)]
        mine = visible[index * gpus_per_process:(index + 1) * gpus_per_process]
        if len(mine) < gpus_per_process:
            raise ValueError(f"{processes} processes x {gpus_per_process} GPUs need "
                             f"{processes * gpus_per_process} GPUs, {len(visible)} visible")
        env["CUDA_VISIBLE_DEVICES"] = ",".join(mine)
    return env


def _relay(index: int, stream, out, lock: threading.Lock) -> None:
    for line in iter(stream.readline, ""):
        with lock:
            out.write(f"[{index}] {line}")
            out.flush()
    stream.close()


def launch(command: list[str], processes: int, *, cpu_devices: Optional[int] = None,
           gpus_per_process: Optional[int] = None, port: Optional[int] = None,
           timeout: Optional[int] = None, heartbeat: Optional[int] = None,
           grace: float = 15.0, out=None, env: Optional[Mapping[str, str]] = None) -> int:
    """Runs ``command`` as ``processes`` local processes of one run and waits for them; their
    output goes to ``out`` (default stdout), each line prefixed ``[i]``. Once one fails,
    the others get ``grace`` seconds to stop on their own (they do: a collective with it
    fails, or its heartbeats stop) and are then terminated. Returns 0, or the status of
    the first process that failed."""
    out = out or sys.stdout
    port = port or free_port()
    lock = threading.Lock()
    procs, relays = [], []
    for i in range(processes):
        penv = process_env(os.environ if env is None else env, i, processes, port,
                           cpu_devices, gpus_per_process, timeout, heartbeat)
        p = subprocess.Popen(command, env=penv, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, errors="replace")
        procs.append(p)
        t = threading.Thread(target=_relay, args=(i, p.stdout, out, lock), daemon=True)
        t.start()
        relays.append(t)
    ended: dict[int, float] = {}  # process -> when it ended (its own waiter thread)
    for i, p in enumerate(procs):
        threading.Thread(target=lambda i=i, p=p: (p.wait(), ended.setdefault(
            i, time.monotonic())), daemon=True).start()
    try:
        while len(ended) < processes:
            failed = [i for i in ended if procs[i].returncode]
            if failed and time.monotonic() - min(ended[i] for i in failed) > grace:
                _stop([p for p in procs if p.poll() is None])
                break
            time.sleep(0.1)
    except KeyboardInterrupt:
        _stop([p for p in procs if p.poll() is None])
        raise
    for p in procs:
        p.wait()
    for t in relays:
        t.join(timeout=5)
    codes = [p.returncode for p in procs]
    failed = sorted((ended.get(i, float("inf")), i) for i, c in enumerate(codes) if c)
    if not failed:
        return 0
    first = failed[0][1]
    with lock:
        print(f"process {first} of {processes} failed first (status {codes[first]}); "
              f"statuses {codes}", file=sys.stderr, flush=True)
    return codes[first] or 1


def _stop(procs: list) -> None:
    for p in procs:
        p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 5
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m duskill_base.distributed",
        description="Runs COMMAND as N processes of one run on this machine (a try of a "
        "run over several hosts): each gets the JAX_* variables of its process, and its "
        "output lines are prefixed with [i].",
        epilog="example: python -m duskill_base.distributed --processes 2 --cpu-devices 2 "
        "-- duskill-mjx datasets --out out/data --domains speed --levels source")
    p.add_argument("--processes", "-n", type=int, required=True)
    p.add_argument("--cpu-devices", type=int, default=None,
                   help="forced CPU devices per process (sets JAX_PLATFORMS=cpu)")
    p.add_argument("--gpus-per-process", type=int, default=None,
                   help="GPUs per process, split off CUDA_VISIBLE_DEVICES")
    p.add_argument("--port", type=int, default=None, help="coordinator port (default: a free one)")
    p.add_argument("--timeout", type=int, default=None,
                   help=f"seconds to join and to wait for process 0 ({TIMEOUT_VAR}, "
                        f"default {DEFAULT_TIMEOUT_S})")
    p.add_argument("--heartbeat-timeout", type=int, default=None,
                   help=f"seconds before a silent process stops the others ({HEARTBEAT_VAR}, "
                        f"default {DEFAULT_HEARTBEAT_S})")
    p.add_argument("--grace", type=float, default=15.0,
                   help="seconds the others get to stop after one fails (default %(default)s)")
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND ARGS...")
    args = p.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        p.error("give the command after --")
    for name in ("processes", "cpu_devices", "gpus_per_process"):
        value = getattr(args, name)
        if value is not None and value < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.cpu_devices and args.gpus_per_process:
        p.error("--cpu-devices and --gpus-per-process exclude each other")
    return launch(command, args.processes, cpu_devices=args.cpu_devices,
                  gpus_per_process=args.gpus_per_process, port=args.port,
                  timeout=args.timeout, heartbeat=args.heartbeat_timeout, grace=args.grace)


__all__ = ["Settings", "barrier", "from_main", "initialize_from_env", "is_main", "launch",
           "on_main", "process_env", "settings_from_env", "timeout_s"]


if __name__ == "__main__":
    sys.exit(main())
