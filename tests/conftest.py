"""Shared test setup: JAX's persistent compilation cache, a GPU marker, the compiled
programs that several test files share, and the early start of the sharding worker (in
a serial run; under pytest-xdist, as the README runs the suite, it starts when
tests/test_sharding.py first asks for it).

MJX compiles take 20-100 s on a CPU, so the compiled functions are module-scoped
fixtures (session-scoped where several files call the same program, see
tests/shared_programs.py) and the cache (``.cache/jax`` in the repository, or
$DUSKILL_MJX_CACHE) carries them across runs and between the xdist workers.
"""

import os
import shutil
import tempfile

import pytest

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# One cache folder for the whole run, named in both variables: the CLI's commands (called
# by tests/test_cli.py and others) point JAX at $DUSKILL_MJX_CACHE, and without it at
# ~/.cache/duskill_mjx. A switch would also change every later program's cache key (JAX
# hashes the folder into the compile options), so the process that ran them would no
# longer find what the other xdist worker compiled (measured: the 1-device collector of
# tests/test_sharding.py compiled a second time, 71 s).
_CACHE = (os.environ.get("DUSKILL_MJX_CACHE") or os.environ.get("JAX_COMPILATION_CACHE_DIR")
          or os.path.join(_ROOT, ".cache", "jax"))
os.environ["DUSKILL_MJX_CACHE"] = os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
# XLA options for every program the tests compile (the CLI commands and the sharding worker
# that tests start inherit them): LLVM optimization level 0 and no CPU fusion emitters.
# Compiling, not running, is most of the suite's time on a CPU, and these options change how
# fast a program runs, not what it computes. Measured on this project's 2-core CPU with cold
# caches: tests/test_duskill.py took 200 CPU-s with XLA's defaults, 127 at level 0 and 101
# with both; the whole suite (`pytest -n 2 --dist loadfile`, fresh clones) 744 to 902 s with
# the defaults (four runs), 551 s at level 0 and 503 s with both. Set XLA_FLAGS yourself to
# test with other options (XLA_FLAGS= for XLA's defaults).
# They are CPU options, measured with a CPU-only jaxlib 0.10, so they are set only there:
# XLA ends the process with status 1 on an XLA_FLAGS flag it does not take, and under
# pytest's output capture that leaves no message at all (seen here with
# `XLA_FLAGS=--xla_bogus_flag=1`). A GPU jaxlib (0.11.2 with its CUDA plugin) given
# them ends so: status 1, nothing printed. Elsewhere the tests run
# with XLA's defaults, only slower to compile.


def _gpu_plugin_installed() -> bool:
    """Whether a GPU PJRT plugin of jax (jax-cuda*-plugin, jax-rocm*-plugin) is installed,
    so that jax would run the tests on a GPU. Read from the installed packages' metadata,
    since importing jax here would fix its options before XLA_FLAGS is set."""
    from importlib import metadata

    names = ((d.metadata["Name"] or "").lower().replace("_", "-")
             for d in metadata.distributions())
    return any(n.startswith(("jax-cuda", "jax-rocm")) and n.endswith("-plugin") for n in names)


def _jaxlib_measured() -> bool:
    """Whether the installed jaxlib is of the release line the flags were measured with."""
    from importlib import metadata

    try:
        return metadata.version("jaxlib").startswith("0.10.")
    except metadata.PackageNotFoundError:
        return False


if _jaxlib_measured() and (os.environ.get("JAX_PLATFORMS", "").strip().lower() == "cpu"
                           or not _gpu_plugin_installed()):
    os.environ.setdefault("XLA_FLAGS",
                          "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false")


# The files that cost most, longest first (seconds of a cold run, `pytest -n 2 --dist
# loadfile` on 2 cores: 450, 290, 140, 105); the rest follow, most tests first. Under
# pytest-xdist's loadfile each file goes whole to the worker that asks next, in this order
# (pytest_configure turns off xdist's own reordering by test count): the 2x2-processes run
# of test_multiprocess.py (3 processes of its own) then starts at once and overlaps every
# other file, instead of starting midway and running on alone at the end.
HEAVY_FIRST = ("test_multiprocess.py", "test_experts.py", "test_cli.py", "test_evaluate.py")


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def _order_files(items):
    files = {}
    for item in items:
        files.setdefault(item.nodeid.split("::")[0], []).append(item)

    def rank(name):
        base = os.path.basename(name)
        first = HEAVY_FIRST.index(base) if base in HEAVY_FIRST else len(HEAVY_FIRST)
        return first, -len(files[name])

    items[:] = [item for name in sorted(files, key=rank) for item in files[name]]


def pytest_collection_modifyitems(config, items):
    import jax

    _order_files(items)
    if jax.default_backend() == "gpu":
        return
    skip = pytest.mark.skip(reason="needs a GPU")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


# ---- programs shared by several test files ---------------------------------------------


@pytest.fixture(scope="session")
def tiny_data_root(tmp_path_factory):
    """The tiny dataset folder of tests/dataset_helpers.py (every domain, level and split),
    built once; tests read it and copy what they damage."""
    from dataset_helpers import build_root

    path = str(tmp_path_factory.mktemp("data"))
    build_root(path)
    return path


@pytest.fixture(scope="session")
def tiny_pretraining(tiny_data_root, tmp_path_factory):
    """A finished tiny pretraining run on ``tiny_data_root`` (tests/fault_worker.py's, its
    checkpoints of steps 8 and 12): (run folder, final state, log rows). Read-only."""
    import fault_worker

    out = str(tmp_path_factory.mktemp("pretrain"))
    state, rows = fault_worker.pretrain_run(tiny_data_root, out)
    return out, state, rows


@pytest.fixture(scope="session")
def mjx_env():
    """One MultiStageEnv for every file that calls the shared expert collector."""
    import envs

    return envs.MultiStageEnv()


@pytest.fixture(scope="session")
def expert_collect(mjx_env):
    """The 150-step expert collector (tests/shared_programs.py), compiled once for LANES
    lanes. It is generate_suite's own cached collector for (mjx_env, COLLECTOR), so a suite
    generated with that env and config runs this very program too."""
    from shared_programs import COLLECTOR

    from experts.datasets import cached_collector

    return cached_collector(mjx_env, COLLECTOR)


# ---- the 4-device half of tests/test_sharding.py, started early -------------------------

_WORKER = pytest.StashKey()


def _start_worker(config):
    import sharding_worker

    out = tempfile.mkdtemp(prefix="duskill_four_devices_")
    config.stash[_WORKER] = (sharding_worker.start(out), out)


def pytest_collection_finish(session):
    """Starts tests/sharding_worker.py as soon as the tests are known, if one of them needs
    it: its compile (about a minute of one core) then overlaps the tests that run before
    tests/test_sharding.py instead of being waited for there."""
    if session.config.option.collectonly:
        return
    if os.environ.get("PYTEST_XDIST_WORKER"):  # every xdist worker collects every test:
        return  # the one that runs test_sharding.py starts it from the fixture instead
    if any("four_device_results" in getattr(item, "fixturenames", ()) for item in session.items):
        _start_worker(session.config)


@pytest.fixture(scope="session")
def four_device_worker(request):
    """(the running or finished worker process, its output folder)."""
    if _WORKER not in request.config.stash:  # not started at collection: start it now
        _start_worker(request.config)
    return request.config.stash[_WORKER]


def pytest_sessionfinish(session):
    """Ends a worker still running (its tests failed or were interrupted) and removes its
    folder."""
    worker = session.config.stash.get(_WORKER, None)
    if worker is not None:
        proc, out = worker
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        shutil.rmtree(out, ignore_errors=True)
