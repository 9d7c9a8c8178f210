"""Pretraining update steps per second: 1 seed and N vmapped seeds (paper model size).

Uses a synthetic dataset with the real shapes (80-D observations, 4-D actions, episodes
of 1,000 steps) so that it measures the model, not the data; the update is the same
jitted chunk as ``duskill-mjx pretrain``.

  python benchmarks/pretrain.py --seeds 1 8 --chunk 1000 --chunks 3 --unroll 1 4
  python benchmarks/pretrain.py --seeds 1 8 --fuse-heads 0 1      # the two eps-head layouts
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import DeviceDataset
from experts.dataset_format import write_json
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
    p.add_argument("--out", default="benchmarks/results")
    args = p.parse_args()
    data = synthetic()
    rows = []
    for seeds, unroll, fuse in [(s, u, f) for s in args.seeds for u in args.unroll
                                for f in args.fuse_heads]:
        cfg = DuSkillConfig(fuse_heads=bool(fuse))
        pcfg = PretrainConfig(chunk=args.chunk, seeds=seeds, unroll=unroll)
        init, run_chunk = make_pretrain(cfg, data, pcfg)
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
        rows.append(dict(seeds=seeds, unroll=unroll, fuse_heads=bool(fuse),
                         compile_and_first_chunk_s=first, steps_per_s=sps,
                         seconds_per_1e5_steps=1e5 / sps))
        print(json.dumps(rows[-1]), flush=True)
    record = dict(device=jax.devices()[0].device_kind, batch=cfg.batch_size,
                  horizon=cfg.horizon, diffusion_steps=cfg.diffusion_steps, rows=rows)
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "pretrain.json"), record)
    for r in rows:
        print(f"card {record['device']}: {r['seeds']} seed(s), unroll {r['unroll']}, "
              f"fused heads {r['fuse_heads']}: "
              f"{r['steps_per_s']:,.0f} update "
              f"steps/s per seed, 1e5 steps in {r['seconds_per_1e5_steps']:.1f} s")


if __name__ == "__main__":
    main()
