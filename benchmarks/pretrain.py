"""Pretraining update steps per second: 1 seed and N vmapped seeds (paper model size).

Uses a synthetic dataset with the real shapes (80-D observations, 4-D actions, episodes
of 1,000 steps) so that it measures the model, not the data; the update is the same
jitted chunk as ``duskill-mjx pretrain``.

  python benchmarks/pretrain.py --seeds 1 8 --chunk 1000 --chunks 3 --unroll 1 4
  python benchmarks/pretrain.py --seeds 1 8 --fuse-heads 0 1      # the two eps-head layouts
  python benchmarks/pretrain.py --seeds 12 --methods bc spirl-c fist* du hdu duskill
      # every method at a Table-1 domain's 4 levels x 3 seeds in one program

SPiRL* and SPiRL-c* pretrain as SPiRL and SPiRL-c (``Method.pretrain_name``; a table run
trains them once), so their rows would repeat those.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from report import add_out_arguments, refuse_overwrite  # benchmarks/report.py

from duskill_base.files import write_json
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import DeviceDataset
from duskill_mjx.methods import make_method, method_names
from train.pretrain import PretrainConfig, make_pretrain, run_keys


def synthetic(n: int = 120, t: int = 1000) -> DeviceDataset:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, t + 1, 80)).astype(np.float32)
    act = np.tanh(rng.normal(size=(n, t, 4))).astype(np.float32)
    return DeviceDataset(observations=jnp.asarray(obs), actions=jnp.asarray(act),
                         valid=jnp.ones((n, t), bool),
                         omega=jnp.asarray(rng.choice([0.0, 2, 4, 6, 8], (n, t)), jnp.float32),
                         subtask=jnp.zeros((n, t), jnp.int32), stage=jnp.zeros((n, t), jnp.int32),
                         lengths=jnp.full((n,), t, jnp.int32))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 8])
    p.add_argument("--chunk", type=int, default=1000)
    p.add_argument("--chunks", type=int, default=3, help="timed chunks after the first")
    p.add_argument("--unroll", type=int, nargs="+", default=[1],
                   help="scan unroll factors to compare (PretrainConfig.unroll)")
    p.add_argument("--fuse-heads", type=int, nargs="+", default=[1], choices=[0, 1],
                   help="DuSkillConfig.fuse_heads values to compare (0: two eps calls; "
                   "default 1, what the default config resolves to)")
    p.add_argument("--methods", nargs="+", default=["duskill"], help="methods to time "
                   "(default duskill; --fuse-heads applies to DuSkill's rows only)")
    add_out_arguments(p, default="out/benchmarks")
    args = p.parse_args()
    refuse_overwrite(p, args, "pretrain.json")
    unknown = [m for m in args.methods if m.lower() not in method_names()]
    if unknown:
        p.error(f"unknown method {unknown[0]!r}; known: {', '.join(method_names())}")
    data = synthetic()
    rows = []
    for name, seeds, unroll, fuse in [
            (m.lower(), s, u, f) for m in args.methods for s in args.seeds for u in args.unroll
            for f in (args.fuse_heads if m.lower() == "duskill" else [None])]:
        method = (make_method(name, DuSkillConfig(fuse_heads=bool(fuse))) if fuse is not None
                  else make_method(name))
        cfg = method.config
        pcfg = PretrainConfig(chunk=args.chunk, seeds=seeds, unroll=unroll)
        init, run_chunk = make_pretrain(method, data, pcfg)
        state = init(*run_keys(pcfg))
        t0 = time.perf_counter()
        state, _ = jax.block_until_ready(run_chunk(state))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(args.chunks):
            state, _ = run_chunk(state)
        jax.block_until_ready(state)
        wall = time.perf_counter() - t0
        sps = args.chunk * args.chunks / wall
        rows.append(dict(method=method.name, seeds=seeds, unroll=unroll,
                         fuse_heads=None if fuse is None else bool(fuse),
                         batch=cfg.batch_size, horizon=cfg.horizon,
                         compile_and_first_chunk_s=first, steps_per_s=sps,
                         seconds_per_1e5_steps=1e5 / sps))
        print(json.dumps(rows[-1]), flush=True)
    duskill = DuSkillConfig()
    record = dict(device=jax.devices()[0].device_kind, batch=duskill.batch_size,
                  horizon=duskill.horizon, diffusion_steps=duskill.diffusion_steps, rows=rows)
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "pretrain.json"), record)
    for r in rows:
        heads = "" if r["fuse_heads"] is None else f", fused heads {r['fuse_heads']}"
        print(f"card {record['device']}: {r['method']}, {r['seeds']} seed(s), unroll "
              f"{r['unroll']}{heads}: {r['steps_per_s']:,.0f} update steps/s (each of "
              f"all the seeds), 1e5 steps in {r['seconds_per_1e5_steps']:.1f} s")


if __name__ == "__main__":
    main()
