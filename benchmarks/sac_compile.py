"""Compile cost of the online-SAC chunk program (runs on a CPU or a GPU).

Traces, lowers and compiles the chunk program exactly as ``train.online.compiled_programs``
jits it (``jit(...).lower(states, iters).compile()``; nothing runs), for DuSkill in the MJX
env with a synthetic warm-up trajectory, and prints the two times. The compile time is
what dominated a GPU run in session 5 (about 190 s of 355 s); this measures it without
the run. Run it with PYTHONPATH at another checkout to compare versions (each process
compiles afresh: no persistent cache is enabled here):

  python benchmarks/sac_compile.py                 # paper-size DuSkill and SAC networks
  python benchmarks/sac_compile.py --tiny          # benchmarks/sac.py --tiny's networks
  PYTHONPATH=/path/to/old/checkout python benchmarks/sac_compile.py
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from duskill_mjx.config import DuSkillConfig
from duskill_mjx.sac import SACConfig
from report import require_positive  # benchmarks/report.py
from sac import setup  # benchmarks/sac.py: the same runs as the throughput benchmark
from train.online import OnlineConfig, compiled_programs


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=1, help="runs vmapped in the program")
    p.add_argument("--num-envs", type=int, default=2, help="training envs per run")
    p.add_argument("--eval-envs", type=int, default=1, help="evaluation episodes per run")
    p.add_argument("--tiny", action="store_true", help="sac.py --tiny's small networks")
    args = p.parse_args()
    require_positive(p, args, "runs", "num_envs", "eval_envs")
    # The schedule only sets loop counts (traced values), not the program's size.
    sac = SACConfig(hidden=32, depth=2, batch_size=8) if args.tiny else SACConfig()
    model = DuSkillConfig(hidden=32, depth=2, diffusion_steps=5) if args.tiny else DuSkillConfig()
    online = OnlineConfig(total_env_steps=40 * args.num_envs, num_envs=args.num_envs,
                          chunk_env_steps=20 * args.num_envs, updates_per_iteration=2,
                          eval_envs=args.eval_envs, max_steps=20, warmup_steps=2, sac=sac)
    R = args.runs
    _, _, trainer, keys, runs = setup("duskill", R, online, model)
    init, chunk = compiled_programs(trainer)
    states = jax.eval_shape(init, keys, runs)[0]
    t0 = time.perf_counter()
    lowered = chunk.lower(states, jax.ShapeDtypeStruct((), jnp.int32))
    t1 = time.perf_counter()
    lowered.compile()
    t2 = time.perf_counter()
    print(f"{jax.devices()[0].device_kind}; {'tiny' if args.tiny else 'paper-size'} networks, "
          f"{R} run(s) x {args.num_envs} envs, {args.eval_envs} evaluation episode(s): chunk "
          f"program trace + lower {t1 - t0:.1f} s, compile {t2 - t1:.1f} s", flush=True)


if __name__ == "__main__":
    main()
