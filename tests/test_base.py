"""duskill_base: atomic files and JSON, provenance (the commit and source digest of
records), and XLA's options for MJX programs."""

import hashlib
import json
import os
import re
import shutil
import subprocess
import threading
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from duskill_base import files, provenance, xla


def test_atomic_write_replaces_whole_files_and_refuses_unasked(tmp_path):
    """A write lands whole or not at all (no temporary file left behind, even when the
    writer fails midway), and an existing file is kept unless overwrite is asked for."""
    path = str(tmp_path / "sub" / "r.json")
    files.write_json(path, {"a": 1})
    assert json.load(open(path)) == {"a": 1}
    with pytest.raises(FileExistsError, match="r.json exists"):
        files.write_json(path, {"a": 2}, overwrite=False)

    def broken(f):
        f.write(b"half")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        files.atomic_write(path, broken, overwrite=True)
    assert json.load(open(path)) == {"a": 1}
    assert os.listdir(tmp_path / "sub") == ["r.json"]
    files.write_json(path, {"a": 3})
    assert files.read_json(path, "delete it") == {"a": 3}
    assert files.read_json(str(tmp_path / "none.json"), "x") is None
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="bad.json is not valid JSON.*delete it"):
        files.read_json(str(tmp_path / "bad.json"), "delete it")
    assert files.sha256_file(path) == hashlib.sha256(open(path, "rb").read()).hexdigest()
    assert files.jsonable({"t": (1, 2), "p": tmp_path}) == {"t": [1, 2], "p": str(tmp_path)}


def test_git_commit_marks_a_tree_that_differs_from_its_commit(monkeypatch):
    """A record's commit says "-dirty" where tracked files were changed, so a result of
    uncommitted code (or of a device copy whose .git lags its files) does not pass for
    that commit's."""
    status = {"out": ""}

    def fake_run(cmd, **kw):
        out = "abc1234" if "rev-parse" in cmd else status["out"]
        return types.SimpleNamespace(stdout=out + "\n")

    monkeypatch.setattr(subprocess, "run", fake_run)
    assert provenance.git_commit() == "abc1234"
    status["out"] = " M train/provenance.py"
    assert provenance.git_commit() == "abc1234-dirty"


def test_records_name_the_code_loaded_not_the_checkout_at_the_end(monkeypatch):
    """Results take the commit and digest of the code at the process's first ask: a commit
    made in the checkout while a run goes on must not be named by its records."""
    loaded = provenance.loaded_code()
    assert loaded == provenance._LOADED and len(loaded[1]) == 12
    monkeypatch.setattr(provenance, "git_commit", lambda: "later00")
    monkeypatch.setattr(provenance, "source_digest", lambda root=None: "0" * 12)
    assert provenance.loaded_code() == loaded


def test_source_digest_follows_the_code_files_and_nothing_else(tmp_path):
    """The digest recorded beside the commit changes with a code or asset file's bytes or
    name, not with bytecode, other files or timestamps, and a copy of a tree has its
    tree's; this checkout's is 12 hex digits."""
    for top in provenance.SOURCE_DIRS:
        (tmp_path / "a" / top / "sub").mkdir(parents=True)
        (tmp_path / "a" / top / "m.py").write_text(f"X = '{top}'\n")
    (tmp_path / "a" / "envs" / "sub" / "scene.xml").write_text("<mujoco/>\n")
    a = str(tmp_path / "a")
    base = provenance.source_digest(a)
    shutil.copytree(a, tmp_path / "b")
    assert provenance.source_digest(str(tmp_path / "b")) == base
    (tmp_path / "a" / "train" / "__pycache__").mkdir()
    (tmp_path / "a" / "train" / "__pycache__" / "m.cpython-311.pyc").write_bytes(b"\0")
    (tmp_path / "a" / "train" / "notes.txt").write_text("not code")
    (tmp_path / "a" / "README.md").write_text("docs")
    os.utime(tmp_path / "a" / "envs" / "m.py", (0, 0))
    assert provenance.source_digest(a) == base
    (tmp_path / "a" / "envs" / "sub" / "scene.xml").write_text("<mujoco />\n")
    assert provenance.source_digest(a) != base
    (tmp_path / "a" / "envs" / "sub" / "scene.xml").write_text("<mujoco/>\n")
    assert provenance.source_digest(a) == base
    os.rename(tmp_path / "a" / "train" / "m.py", tmp_path / "a" / "train" / "n.py")
    assert provenance.source_digest(a) != base
    assert re.fullmatch("[0-9a-f]{12}", provenance.source_digest())


def test_mjx_jit_hands_its_options_to_xla(monkeypatch):
    """xla.jit is jax.jit plus MJX_CPU_COMPILER_OPTIONS on a CPU: the three call forms
    compute what jax.jit does, the options reach XLA's compiler (an option XLA does not
    know fails the compile, which it could not if they were dropped), and where this
    jaxlib does not take one, xla.jit warns and compiles with XLA's defaults."""
    taken = jax.default_backend() == "cpu" and xla._cpu_takes(
        tuple(sorted(xla.MJX_CPU_COMPILER_OPTIONS.items())))  # False where a jaxlib lacks one
    assert xla.mjx_compiler_options() == (xla.MJX_CPU_COMPILER_OPTIONS if taken else None)

    def f(x, n):
        return x * n

    x = jnp.arange(3.0)
    for jitted in (xla.jit(f, static_argnames="n"), xla.jit(static_argnames="n")(f)):
        np.testing.assert_array_equal(jitted(x, n=2), x * 2)
    np.testing.assert_array_equal(xla.jit(lambda v: v + 1)(x), x + 1)
    # traced into another program (as run_online's eval_shape of init does): plain jax.jit
    g = xla.jit(lambda v: v * 3.0)
    assert jax.eval_shape(g, x).shape == (3,) and g.eval_shape(x).shape == (3,)
    np.testing.assert_array_equal(jax.jit(lambda v: g(v) + 1)(x), x * 3 + 1)
    assert "mul" in str(jax.make_jaxpr(g)(x))
    if jax.default_backend() == "cpu":
        bogus = {"xla_no_such_option_of_duskill_mjx": True}
        monkeypatch.setattr(xla, "MJX_CPU_COMPILER_OPTIONS", bogus)
        # an option this jaxlib does not take is dropped, with a warning naming it ...
        with pytest.warns(UserWarning, match="xla_no_such_option_of_duskill_mjx"):
            assert xla.mjx_compiler_options() is None
        np.testing.assert_array_equal(xla.jit(lambda v: v - 1)(x), x - 1)
        # ... and one it takes reaches XLA's compiler: told that the bogus one is taken,
        # xla.jit hands it on and the compile fails on it
        monkeypatch.setattr(xla, "_cpu_takes", lambda options: True)
        with pytest.raises(Exception, match="xla_no_such_option_of_duskill_mjx"):
            xla.jit(lambda v: v - 2)(x)


def test_in_background_returns_the_result_or_raises_its_error():
    """xla.in_background runs its function on another thread at once (the caller goes on
    before the result is asked for) and gives back its result, or raises its error."""
    started, release, names = threading.Event(), threading.Event(), []

    def work(a, b):
        names.append(threading.current_thread().name)
        started.set()
        assert release.wait(10), "the caller never released the worker"
        return a + b

    result = xla.in_background(work, 2, 3, name="test-compile")
    assert started.wait(10), "the worker did not start before its result was asked for"
    release.set()
    assert result() == 5 and names[0].startswith("test-compile")
    assert names[0] != threading.current_thread().name
    x = jnp.arange(3.0)
    compiled = xla.in_background(lambda: jax.jit(lambda v: v * 2).lower(x).compile())()
    np.testing.assert_array_equal(compiled(x), x * 2)

    def fail():
        raise ValueError("bad shape 7")

    with pytest.raises(ValueError, match="bad shape 7"):
        xla.in_background(fail)()


def test_deterministic_gpu_ops_are_asked_for_unless_the_user_opts_out(monkeypatch):
    """The CLI's first step adds XLA's deterministic-ops flag to XLA_FLAGS; a user's own
    setting of it, or $DUSKILL_MJX_NONDETERMINISTIC=1, is left as it is; after JAX has
    started (as here) a CPU process is deterministic anyway."""
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=false")
    assert xla.use_deterministic_gpu_ops() is False
    assert os.environ["XLA_FLAGS"] == "--xla_gpu_deterministic_ops=false"
    monkeypatch.setenv("XLA_FLAGS", "--a=1 " + xla.DETERMINISTIC_GPU_OPS)
    assert xla.use_deterministic_gpu_ops() is True
    monkeypatch.setenv(xla.NONDETERMINISTIC_ENV, "1")
    monkeypatch.setenv("XLA_FLAGS", "--a=1")
    assert xla.use_deterministic_gpu_ops() is False and os.environ["XLA_FLAGS"] == "--a=1"
    monkeypatch.delenv(xla.NONDETERMINISTIC_ENV)
    jnp.ones(1).block_until_ready()  # JAX's backend has started
    assert xla.use_deterministic_gpu_ops() is (jax.default_backend() == "cpu")
    assert os.environ["XLA_FLAGS"] == "--a=1"
    from jax._src import xla_bridge

    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)
    assert xla.use_deterministic_gpu_ops() is True
    assert os.environ["XLA_FLAGS"] == "--a=1 " + xla.DETERMINISTIC_GPU_OPS
