"""Wall time of the full dataset suite (all domains, levels and splits) on the device.

Runs the suite twice in one process per round-1 schedule (``--schedule``; lockstep and
queue by default, see ``experts.datasets.SuiteRequest.schedule``): the first run includes
compilation, the second (fresh seeds, same shapes) is the time after compilation.
Reports env steps per second during generation (valid expert steps, and lane-steps
actually simulated) and the split of the wall time: the jitted collection on the device,
the copy of the episodes to the host and the writing of the files (stacking, npz, fsync,
sha256).

  python benchmarks/datasets.py --out out/benchmarks
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time

import jax
from report import add_out_arguments, refuse_overwrite  # benchmarks/report.py

import envs
from duskill_base.files import write_json
from experts.datasets import SCHEDULES, SuiteRequest, generate_suite


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_out_arguments(p, default="out/benchmarks")
    p.add_argument("--keep", default="", help="folder to keep the first schedule's second "
                   "run's datasets in")
    p.add_argument("--schedule", nargs="+", choices=SCHEDULES, default=list(SCHEDULES),
                   help="round 1's schedules to time, each with its own compile (default: all)")
    args = p.parse_args()
    refuse_overwrite(p, args, "datasets.json")
    if args.keep:  # a suite kept there earlier is replaced only with --overwrite too
        refuse_overwrite(p, args, "manifest.json", folder=args.keep, option="--keep")
    runs = []
    env = envs.MultiStageEnv()  # one env for both runs: the second reuses the compiled collector
    for schedule, seed in [(sc, sd) for sc in args.schedule for sd in (0, 1)]:
        keep = args.keep and seed == 1 and schedule == args.schedule[0]
        root = args.keep if keep else tempfile.mkdtemp(prefix="suite")
        t0 = time.perf_counter()
        manifest = generate_suite(root, SuiteRequest(seed=seed, schedule=schedule),
                                  overwrite=True, env=env)
        wall = time.perf_counter() - t0
        rounds = manifest["generator"]["timings"]["rounds"]
        gen = sum(r["wall_s"] for r in rounds)
        host = sum(r["host_s"] for r in rounds)  # episodes to the host, sorted into datasets
        valid_steps = sum(r["valid_env_steps"] for r in rounds)
        # Lane-steps simulated: lanes (queue: slots) x the loop's steps (lockstep: the longest
        # episode; queue: at least that, so a lower bound there).
        lane_steps = sum((r["slots"] or r["lanes"]) * r["longest_episode"] for r in rounds)
        runs.append(dict(schedule=schedule, slots=rounds[0]["slots"], seed=seed, wall_s=wall,
                         device_s=gen, host_s=host,
                         write_s=manifest["generator"]["timings"]["write_s"], rounds=len(rounds),
                         episodes=sum(r["lanes"] for r in rounds),
                         valid_env_steps=valid_steps, simulated_lane_steps=lane_steps,
                         valid_steps_per_s=valid_steps / gen, lane_steps_per_s=lane_steps / gen,
                         datasets=len(manifest["datasets"]),
                         success_rate=min(e["success_rate"] for e in manifest["datasets"])))
        print(json.dumps(runs[-1]), flush=True)
        if not keep:
            shutil.rmtree(root)
    record = dict(device=jax.devices()[0].device_kind, runs=runs)
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "datasets.json"), record)
    for first, second in zip(runs[0::2], runs[1::2]):
        via = f" through {second['slots']} slots" if second["slots"] else ""
        print(f"card: {record['device']}; {second['schedule']}{via}: full suite "
              f"{first['wall_s']:.1f} s including compilation, "
              f"{second['wall_s']:.1f} s after it ({second['device_s']:.1f} s on the device, "
              f"{second['host_s']:.1f} s to the host, {second['write_s']:.1f} s writing); "
              f"{second['valid_steps_per_s']:,.0f} valid env steps/s, "
              f"{second['lane_steps_per_s']:,.0f} simulated lane-steps/s")


if __name__ == "__main__":
    main()
