"""``jax.jit`` for programs that step MJX.

XLA's CPU backend emits fused loops with its "fusion emitters" by default. For MJX's
programs (large graphs of small gathers, scatters and elementwise ops) they compile about a
quarter slower than the older elemental emitters and run no faster: on this project's
2-core CPU one env step compiled in 22.7 s instead of 32.6 s (``lower().compile()``), the
quick start took 74 s instead of 118 s and the test suite 938 s instead of 1,203 s. For the
networks alone the fusion emitters win (DuSkill pretraining compiled its first chunk in
17.4 s against 29.4 s and ran 28.5 against 21.5 steps/s), so the choice is made per
program, through ``compiler_options``, rather than for the process through ``XLA_FLAGS``.
On a GPU no option is passed: the programs compile exactly as ``jax.jit`` would.
"""

import functools
from typing import Callable, Optional

import jax

MJX_CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
"""XLA options of an MJX program compiled for a CPU."""


def mjx_compiler_options() -> Optional[dict]:
    """The ``compiler_options`` for a program that steps MJX on the default backend:
    MJX_CPU_COMPILER_OPTIONS on a CPU, None (XLA's defaults) elsewhere. It asks for the
    default backend, so call it when the program is built, not at import."""
    return dict(MJX_CPU_COMPILER_OPTIONS) if jax.default_backend() == "cpu" else None


def jit(fun: Optional[Callable] = None, **kwargs) -> Callable:
    """``jax.jit(fun, **kwargs)`` with ``compiler_options=mjx_compiler_options()``. Also a
    decorator, bare (``@envs.jit``) or with arguments (``@envs.jit(static_argnames=...)``)."""
    if fun is None:
        return functools.partial(jit, **kwargs)
    return jax.jit(fun, compiler_options=mjx_compiler_options(), **kwargs)
