"""What ``envs.jit``'s CPU compiler options buy: one env step compiled by ``jax.jit``
(XLA's defaults) and by ``envs.jit`` (``envs.MJX_CPU_COMPILER_OPTIONS`` on a CPU), with
XLA's compile time and the compiled step's run time for each. Each runs in a process of
its own (a process's first XLA compile pays a few seconds of start-up that a second one
would not) with no persistent cache, so both compile from scratch; the XLA compile is timed
apart from the trace and lowering.

  python benchmarks/mjx_compile_options.py            # on a CPU; on a GPU both are jax.jit
  python benchmarks/mjx_compile_options.py --steps 50
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import jax
import jax.numpy as jnp

import envs
from report import require_positive  # benchmarks/report.py


VARIANTS = {"jax.jit": jax.jit, "envs.jit": envs.jit}


def measure(name: str, steps: int) -> None:
    env = envs.make("drawer-puck-button-door", "speed", 4.0)
    params = envs.make_params("drawer-puck-button-door", "speed", 4.0)
    state = jax.jit(env.reset_with_params)(jax.random.PRNGKey(0), params)
    action = jnp.full(4, 0.3)
    t0 = time.perf_counter()
    lowered = VARIANTS[name](env.step).lower(state, action)
    t1 = time.perf_counter()
    step = lowered.compile()
    t2 = time.perf_counter()
    s = jax.block_until_ready(step(state, action))  # first call outside the timing
    t3 = time.perf_counter()
    for _ in range(steps):
        s = step(s, action)
    jax.block_until_ready(s)
    run = (time.perf_counter() - t3) / steps
    print(f"{jax.devices()[0].device_kind}; {name:8s}: trace + lower {t1 - t0:.1f} s, "
          f"XLA compile {t2 - t1:.1f} s, {run * 1e3:.1f} ms per step ({steps} steps)",
          flush=True)


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=20, help="timed calls of each compiled step")
    p.add_argument("--only", choices=sorted(VARIANTS), help=argparse.SUPPRESS)  # the child
    args = p.parse_args()
    require_positive(p, args, "steps")
    if args.only:
        return measure(args.only, args.steps)
    print(f"envs.jit's options here: {envs.mjx_compiler_options()}", flush=True)
    for name in VARIANTS:
        subprocess.run([sys.executable, __file__, "--only", name, "--steps", str(args.steps)],
                       check=True)

if __name__ == "__main__":
    main()
