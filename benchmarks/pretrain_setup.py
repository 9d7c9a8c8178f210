"""What a Table-1 pass spends before its first pretraining chunk, part by part.

A table pass times its pretraining from before ``stack_datasets`` to the last chunk
(``wall_s.pretrain`` in each cell's record), and the records do not split the part
before the first chunk: 18 to 58 s per pass on an H100 (sessions 52 and 53). This
script does, on the same datasets and the same programs, one part at a time in a fresh
process:

- ``load_s``: ``load_dataset`` of every cell's training set (sha256 checked, as the
  table does);
- ``stack_s``: ``duskill_mjx.data.stack_datasets`` of those sets, as the table calls it;
  ``stack_again_s`` the same once more (the first call also pays for first touching that
  much memory);
- ``make_s``: ``make_pretrain``;
- ``init_compile_s`` and ``init_run_s``: its ``init`` of the pass's cells x seeds runs,
  compiled ahead and then run.

  python benchmarks/pretrain_setup.py --data /tmp/suite --out /tmp/ps  # every cell
  python benchmarks/pretrain_setup.py --data D --domains speed --levels source --seeds 1

In a table pass the evaluation's program compiles on a thread beside this (so both
compete for the host's cores and Python's lock); here nothing runs beside it, so a part
that is much faster here than its share of the pass's time points at that contention.
On DuSkill's 12 cells (H100, session 53) the parts took 20.7 s from the stack to a ready
state, against 58 s in the pass. That run also timed a host-side stack (one allocation
and one device copy per field) at 0.93 s against ``stack_datasets``' 3.39 s, which then
sent each set to the device and back; ``stack_datasets`` builds its stack that way since.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from duskill_mjx.data import stack_datasets
from duskill_mjx.methods import make_method, method_names
from envs.tasks import DOMAINS
from experts.dataset_format import load_dataset
from experts.suite import LEVELS
from report import add_out_arguments, publish, refuse_overwrite, require_positive  # benchmarks/report.py


def timed(fn):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - t0


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="dataset root (`duskill-mjx datasets`)")
    p.add_argument("--method", default="duskill", help="the method whose pass to set up "
                   "(default duskill)")
    p.add_argument("--domains", nargs="+", default=list(DOMAINS), choices=list(DOMAINS))
    p.add_argument("--levels", nargs="+", default=list(LEVELS), choices=list(LEVELS))
    p.add_argument("--seeds", type=int, default=3, help="seeds per cell (default 3)")
    add_out_arguments(p, default="benchmarks/results")
    args = p.parse_args()
    require_positive(p, args, "seeds")
    if args.method.lower() not in method_names():
        p.error(f"unknown method {args.method!r}; known: {', '.join(method_names())}")
    refuse_overwrite(p, args, "pretrain_setup.json", "pretrain_setup.md")
    from train.pretrain import PretrainConfig, make_pretrain, run_keys

    method = make_method(args.method.lower())
    cells = [(d, lv) for d in args.domains for lv in args.levels]
    t0 = time.perf_counter()
    sets = [load_dataset(args.data, d, lv, "train") for d, lv in cells]
    load_s = time.perf_counter() - t0
    jax.block_until_ready(jnp.zeros(1))  # the device's start outside every timed part
    stack, stack_s = timed(lambda: stack_datasets(sets, method.horizon))
    # stack_s is what a table pass pays; the second call shows the first-touch share
    _, stack_again_s = timed(lambda: stack_datasets(sets, method.horizon).data)
    cfg = PretrainConfig(steps=method.config.num_steps, seeds=args.seeds)
    t0 = time.perf_counter()
    init, _ = make_pretrain(method, stack, cfg)
    keys, index = run_keys(cfg, len(cells))
    make_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    compiled = init.lower(keys, index).compile()
    init_compile_s = time.perf_counter() - t0
    _, init_run_s = timed(lambda: compiled(keys, index))
    obs = stack.data.observations
    record = dict(device=jax.devices()[0].device_kind, method=method.name, cells=cells,
                  seeds=args.seeds, runs=len(cells) * args.seeds,
                  stacked_shape=list(obs.shape),
                  stacked_gib=sum(x.nbytes for x in jax.tree.leaves(stack.data)) / 2**30,
                  load_s=load_s, stack_s=stack_s, stack_again_s=stack_again_s, make_s=make_s,
                  init_compile_s=init_compile_s, init_run_s=init_run_s)
    from train.tables import loaded_code
    record["commit"], record["source"] = loaded_code()
    lines = [f"{method.name}: {len(cells)} cells x {args.seeds} seeds, stacked "
             f"{tuple(obs.shape)} ({record['stacked_gib']:.2f} GiB), card {record['device']}",
             "", "| part | s |", "|---|---:|"]
    for name in ("load_s", "stack_s", "stack_again_s", "make_s", "init_compile_s",
                 "init_run_s"):
        lines.append(f"| {name[:-2]} | {record[name]:.2f} |")
    publish(args.out, "pretrain_setup", record, lines)


if __name__ == "__main__":
    main()
