"""Compile cost of a pretraining chunk over a large dataset stack (runs on a CPU).

Table 1 pretrains every cell of a method in one program, over a stack of several
levels' training sets (hundreds of MB to GBs). This times the first call of the chunk
(compilation and one short chunk) and reports the process's peak resident memory, for a
synthetic stack of the given size. A jitted function that closes over the stack instead
of taking it as an argument bakes it into the program as constants, which shows here as
a longer compile and a higher peak; run the script with PYTHONPATH at another checkout to
compare versions:

  python benchmarks/pretrain_compile.py --datasets 4 --episodes 300 --steps 1900 --seeds 3
"""

from __future__ import annotations

import argparse
import resource
import time

import jax

from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import stack_datasets
from pretrain import synthetic  # benchmarks/pretrain.py: the paper's shapes
from report import require_positive  # benchmarks/report.py
from train.pretrain import PretrainConfig, make_pretrain, run_keys


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--datasets", type=int, default=4, help="datasets in the stack")
    p.add_argument("--episodes", type=int, default=300, help="episodes per dataset")
    p.add_argument("--steps", type=int, default=1900, help="steps per episode")
    p.add_argument("--seeds", type=int, default=3, help="seeds per dataset")
    args = p.parse_args()
    require_positive(p, args, "datasets", "episodes", "steps", "seeds")
    stack = stack_datasets([synthetic(args.episodes, args.steps)
                            for _ in range(args.datasets)], DuSkillConfig().horizon)
    gb = sum(x.nbytes for x in jax.tree.leaves(stack)) / 1e9
    cfg = PretrainConfig(chunk=2, seeds=args.seeds)
    init, run_chunk = make_pretrain(DuSkillConfig(), stack, cfg)
    state = init(*run_keys(cfg, args.datasets))
    t0 = time.perf_counter()
    jax.block_until_ready(run_chunk(state))
    first = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # KB on Linux -> GB
    print(f"{jax.devices()[0].device_kind}: stack {gb:.2f} GB, {args.datasets} x "
          f"{args.seeds} runs: compile + first chunk {first:.1f} s, peak resident {peak:.2f} GB")


if __name__ == "__main__":
    main()
