"""XLA's options for the project's programs: ``jit`` for programs that step MJX, the
background compile, and the persistent compilation cache.

XLA's CPU backend emits fused loops with its "fusion emitters" by default. For MJX's
programs (large graphs of small gathers, scatters and elementwise ops) they take about half
again as long to compile as the older elemental emitters, and run no faster: on a 2-core
CPU one env step compiled in 33.1 s with ``jax.jit`` and 20.8 s with :func:`jit`, then ran
3.5 ms per step against 4.4 ms, and the test suite took 970 s instead of 1,203 s. For the
networks alone the fusion emitters win (DuSkill pretraining compiled its first chunk in
17.4 s against 29.4 s and ran 28.5 against 21.5 steps/s), so the choice is made per
program, through ``compiler_options``, not for the process. On a GPU no option is passed:
the programs compile exactly as ``jax.jit`` would.
"""

import concurrent.futures
import functools
import os
import warnings
from typing import Any, Callable, Optional

import jax

MJX_CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
"""XLA options of an MJX program compiled for a CPU."""


@functools.lru_cache(maxsize=None)
def _cpu_takes(options: tuple) -> bool:
    """Whether this jaxlib's CPU compiler takes ``options`` ((name, value) pairs).

    XLA renames and drops options between releases, and a compile that passes one it does
    not know fails. The options only make MJX's programs compile faster, so where a jaxlib
    lacks one, :func:`jit` compiles with XLA's defaults instead and says so (jaxlib 0.10.2
    takes them). One tiny compile per process."""
    try:
        jax.jit(lambda x: x + 1, compiler_options=dict(options)).lower(
            jax.ShapeDtypeStruct((), "float32")).compile()
        return True
    except Exception as e:  # XLA's INVALID_ARGUMENT ("No such compile option"), by release
        warnings.warn(f"this jaxlib ({jax.__version__}) does not take the CPU compiler options "
                      f"{dict(options)} ({type(e).__name__}: {str(e)[:200]}); MJX programs "
                      "compile with XLA's defaults (slower to compile, same results)")
        return False


def mjx_compiler_options() -> Optional[dict]:
    """The ``compiler_options`` for a program that steps MJX on the default backend:
    MJX_CPU_COMPILER_OPTIONS on a CPU whose jaxlib takes them, None (XLA's defaults)
    elsewhere. It asks for the default backend, so call it when the program is built, not
    at import."""
    if jax.default_backend() != "cpu":
        return None
    options = dict(MJX_CPU_COMPILER_OPTIONS)
    return options if _cpu_takes(tuple(sorted(options.items()))) else None


def jit(fun: Optional[Callable] = None, **kwargs) -> Callable:
    """``jax.jit(fun, **kwargs)`` with ``compiler_options=mjx_compiler_options()``. Also a
    decorator, bare (``@jit``) or with arguments (``@jit(static_argnames=...)``).

    JAX takes compiler options only for a program it compiles: traced into another one
    (called inside a jit, ``jax.eval_shape``, ``jax.make_jaxpr``) a function becomes part of
    that program, compiled with its options. So where options apply, a call whose arguments
    hold a tracer runs the plain ``jax.jit(fun, **kwargs)`` instead. (A call traced with no
    tracer among its arguments, every input a closed-over constant, would stage the optioned
    program and JAX would refuse it with a ValueError naming ``compiler_options``.) The result
    has ``lower`` and ``trace`` (the optioned program's) and ``eval_shape``."""
    if fun is None:
        return functools.partial(jit, **kwargs)
    plain = jax.jit(fun, **kwargs)
    options = mjx_compiler_options()
    if options is None:
        return plain
    top = jax.jit(fun, compiler_options=options, **kwargs)

    @functools.wraps(fun)
    def call(*args, **kw):
        traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kw)))
        return (plain if traced else top)(*args, **kw)

    call.lower, call.trace, call.eval_shape = top.lower, top.trace, plain.eval_shape
    return call


def in_background(fn: Callable[..., Any], *args, name: str = "compile") -> Callable[[], Any]:
    """Starts ``fn(*args)`` (a program's lowering and compile, say) on a worker thread and
    returns a function that waits for it and returns its result, or raises its error.

    For a compile that overlaps other work (the evaluation program beside Table 1's
    pretraining, the online trainer's chunk program beside SAC's init).
    A pool's worker, not a daemon thread: at exit Python waits for a compile in flight
    instead of tearing the thread down inside XLA. ``name`` prefixes the thread's name."""
    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=name)
    future = pool.submit(fn, *args)
    pool.shutdown(wait=False)  # the worker ends when fn returns; nothing else is submitted
    return future.result


def enable_compilation_cache() -> None:
    """Points JAX's persistent compilation cache at ``$DUSKILL_MJX_CACHE`` (default
    ``~/.cache/duskill_mjx/jax``), keeping programs that took over a second to compile:
    MJX compiles take 20-100 s on a CPU, so every command of the CLI calls this first."""
    cache = os.environ.get("DUSKILL_MJX_CACHE",
                           os.path.join(os.path.expanduser("~"), ".cache", "duskill_mjx", "jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


DETERMINISTIC_GPU_OPS = "--xla_gpu_deterministic_ops=true"
"""XLA's flag that runs a GPU's scatters and reductions in a fixed order. Without it, the
same dataset suite generated twice on one GPU differs in every dataset, by up to 2.6e-2
in observations and in episode lengths (an H200, jax 0.11.2); with it, every array is bit-identical in one process and across fresh
processes, and the full suite takes 18.0 s instead of 10.7 s after compilation
(``benchmarks/reproducibility.py``; docs/results/reproducibility.md). CPU programs are
deterministic either way; the flag is accepted and ignored there."""

NONDETERMINISTIC_ENV = "DUSKILL_MJX_NONDETERMINISTIC"
"""Set to 1 to run GPU programs with XLA's faster, nondeterministic defaults."""


def use_deterministic_gpu_ops() -> bool:
    """Adds :data:`DETERMINISTIC_GPU_OPS` to ``XLA_FLAGS`` for this process, unless
    ``$DUSKILL_MJX_NONDETERMINISTIC`` is 1 or the flags already name the option; every CLI
    command calls it first. XLA reads its flags when JAX starts a backend, so after that a
    call changes nothing: on a CPU (deterministic anyway) it says so by returning True, on
    a GPU it warns. Returns whether the process's programs are deterministic."""
    from jax._src import xla_bridge  # JAX's own record of whether a backend has started

    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get(NONDETERMINISTIC_ENV) == "1":
        return False
    if "xla_gpu_deterministic_ops" in flags:
        return "xla_gpu_deterministic_ops=false" not in flags
    if xla_bridge.backends_are_initialized():
        if jax.default_backend() == "cpu":
            return True
        warnings.warn("use_deterministic_gpu_ops() came after JAX's first computation, when "
                      "XLA had read XLA_FLAGS: this process's GPU programs are not deterministic")
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {DETERMINISTIC_GPU_OPS}".strip()
    return True


__all__ = ["DETERMINISTIC_GPU_OPS", "MJX_CPU_COMPILER_OPTIONS", "NONDETERMINISTIC_ENV",
           "enable_compilation_cache", "in_background", "jit", "mjx_compiler_options",
           "use_deterministic_gpu_ops"]
