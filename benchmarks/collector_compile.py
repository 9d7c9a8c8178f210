"""Compile cost of the expert collector: lockstep against the slot queue (runs on a CPU
or a GPU; nothing runs, the programs are only lowered and compiled).

``experts.generate.make_collector``'s ``collect`` for a few lanes of one configuration,
once with every lane at once (lockstep) and once through fewer slots (the queue of
``SuiteRequest(schedule="queue")``). The shapes are small so that it runs on a CPU; the
queue's extra cost is its refill logic and its second reset. Run it with PYTHONPATH at
another checkout to compare versions (no persistent cache is enabled here):

  python benchmarks/collector_compile.py
  PYTHONPATH=/path/to/old/checkout python benchmarks/collector_compile.py
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

import envs
from experts.generate import CollectorConfig, make_collector
from report import require_positive  # benchmarks/report.py


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lanes", type=int, default=4)
    p.add_argument("--slots", type=int, default=2, help="the queue's slots (< lanes)")
    p.add_argument("--max-steps", type=int, default=40)
    args = p.parse_args()
    require_positive(p, args, "lanes", "slots", "max_steps")
    if args.slots >= args.lanes:
        p.error(f"--slots {args.slots} must be below --lanes {args.lanes} (else lockstep)")
    env = envs.MultiStageEnv()
    collect = make_collector(env, CollectorConfig(max_steps=args.max_steps))
    one = envs.make_params("puck-drawer-door-button", "speed", 4.0)
    params = jax.tree.map(lambda x: jnp.stack([x] * args.lanes), one)
    keys = jax.random.split(jax.random.PRNGKey(0), args.lanes)
    for name, slots in (("lockstep", None), ("queue", args.slots)):
        t0 = time.perf_counter()
        collect.lower(keys, params, params.omega, slots=slots).compile()
        print(f"{jax.devices()[0].device_kind}; {name} ({args.lanes} lanes"
              + (f", {slots} slots" if slots else "") + f", {args.max_steps} steps): "
              f"lower + compile {time.perf_counter() - t0:.1f} s", flush=True)


if __name__ == "__main__":
    main()
