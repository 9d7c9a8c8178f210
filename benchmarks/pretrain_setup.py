"""What a Table-1 pass spends before its first pretraining chunk, part by part.

A table pass times its pretraining from before ``stack_datasets`` to the last chunk
(``wall_s.pretrain`` in each cell's record). DuSkill's pass on an H100 (session 52)
spent 57 of its 313 s there before the first chunk's step began, against 38 s on an
H200; the records do not split it. This script does, on the same datasets and the same
programs, one part at a time in a fresh process:

- ``load_s``: ``load_dataset`` of every cell's training set (sha256 checked, as the
  table does);
- ``stack_s``: ``duskill_mjx.data.stack_datasets`` of those sets, as the table calls it
  (each set to the device and back, padded and stacked on the host, then to the device);
- ``host_stack_s``: a candidate that pads every field into one host array per field and
  copies it to the device once. Its arrays are checked equal to ``stack_s``'s;
- ``stack_again_s`` and ``host_stack_again_s``: both once more, after each ran once (the
  first call pays for first touching that much memory, whichever it is);
- ``init_compile_s`` and ``init_run_s``: ``make_pretrain``'s ``init`` of the pass's
  cells x seeds runs, compiled ahead and then run.

  python benchmarks/pretrain_setup.py --data /tmp/suite --out /tmp/ps  # every cell
  python benchmarks/pretrain_setup.py --data D --domains speed --levels source --seeds 1

In a table pass the evaluation's program compiles on a thread beside this (so both
compete for the host's cores); here nothing runs beside it, so a part that is much
faster here than its share of the 57 s points at that contention.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from duskill_mjx.data import DeviceDataset, device_dataset_spec, stack_datasets
from duskill_mjx.methods import make_method, method_names
from envs.tasks import DOMAINS
from experts.dataset_format import load_dataset
from experts.suite import LEVELS
from report import add_out_arguments, publish, refuse_overwrite, require_positive  # benchmarks/report.py


def host_stack(parts, dtypes: dict) -> DeviceDataset:
    """The candidate: ``stack_datasets``'s padded (P, N, T(+1), ...) arrays built on the
    host, each field allocated once at its final shape and copied to the device once.
    ``parts``: Trajectories; ``dtypes``: DeviceDataset field -> device dtype."""
    n = max(len(p.lengths) for p in parts)
    t = max(np.shape(p.actions)[1] for p in parts)
    fields = {}
    for name, dtype in dtypes.items():
        xs = [np.asarray(getattr(p, name)) for p in parts]
        shape = list(xs[0].shape)
        shape[0] = n
        if len(shape) >= 2:  # time axis: T + 1 for observations, T otherwise
            shape[1] = t + (1 if name == "observations" else 0)
        out = np.full([len(parts)] + shape, -1 if name == "subtask" else 0,
                      np.dtype(dtype))
        for i, x in enumerate(xs):
            out[(i,) + tuple(slice(0, s) for s in x.shape)] = x
        fields[name] = jnp.asarray(out)
    return DeviceDataset(**fields)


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
    dtypes = {f.name: getattr(device_dataset_spec(sets[0]), f.name).dtype
              for f in dataclasses.fields(DeviceDataset)}
    candidate, host_stack_s = timed(lambda: host_stack(sets, dtypes))
    for f in dataclasses.fields(DeviceDataset):
        a, b = getattr(stack.data, f.name), getattr(candidate, f.name)
        if a.shape != b.shape or a.dtype != b.dtype or not bool(jnp.array_equal(a, b)):
            sys.exit(f"error: the candidate's {f.name} differs from stack_datasets' "
                     f"({a.shape} {a.dtype} against {b.shape} {b.dtype})")
    del candidate
    # The first call also pays for the process's first pass over that much memory, so
    # each is timed again after both ran once: that pair's difference is the candidate's
    # saving, and stack_s is what a table pass pays.
    _, stack_again_s = timed(lambda: stack_datasets(sets, method.horizon).data)
    _, host_stack_again_s = timed(lambda: host_stack(sets, dtypes))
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
                  load_s=load_s, stack_s=stack_s, host_stack_s=host_stack_s,
                  stack_again_s=stack_again_s, host_stack_again_s=host_stack_again_s,
                  make_s=make_s,
                  init_compile_s=init_compile_s, init_run_s=init_run_s)
    from train.tables import loaded_code
    record["commit"], record["source"] = loaded_code()
    lines = [f"{method.name}: {len(cells)} cells x {args.seeds} seeds, stacked "
             f"{tuple(obs.shape)} ({record['stacked_gib']:.2f} GiB), card {record['device']}",
             "", "| part | s |", "|---|---:|"]
    for name in ("load_s", "stack_s", "host_stack_s", "stack_again_s", "host_stack_again_s",
                 "make_s", "init_compile_s", "init_run_s"):
        lines.append(f"| {name[:-2]} | {record[name]:.2f} |")
    publish(args.out, "pretrain_setup", record, lines)


if __name__ == "__main__":
    main()
