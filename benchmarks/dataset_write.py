"""Host side of the dataset suite: writing the full suite's 84 files, by thread count.

``generate_suite`` spends its time in two places: the jitted collection on the device and
this host work afterwards (stacking each dataset's episodes, npz, fsync, sha256:
``experts.datasets.write_datasets``). This script times the second on synthetic episodes
with the full plan's counts (2,376 episodes, 80-D observations), so that it runs without
a GPU and does not depend on the device. Episode lengths are uniform in [400, 1400]
steps (the GPU suite's mean was about 900) and one episode per dataset has 1,944 steps
(the GPU suite's longest). Format 1 files padded every dataset to that length (an upper
bound on its bytes); format 2 files hold the episodes' own steps.

  python benchmarks/dataset_write.py --threads 1 2 --out benchmarks/results/cpu_checks
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time

import numpy as np

from experts import datasets as D
from experts.dataset_format import write_json
from envs.tasks import parse_sequence
from report import add_out_arguments, refuse_overwrite  # benchmarks/report.py

LONGEST = 1944


def synthetic_slots(seed: int = 0) -> tuple[list, list]:
    """The full plan's jobs and slots, each slot filled with synthetic valid episodes."""
    jobs = D.plan(D.SuiteRequest())
    slots = [D._Slot(j, c, job.per_config) for j, job in enumerate(jobs) for c in job.configs]
    rng = np.random.default_rng(seed)
    first_of_job = set()
    for s in slots:
        for _ in range(s.needed):
            longest = s.job not in first_of_job
            first_of_job.add(s.job)
            n = LONGEST if longest else int(rng.integers(400, 1401))
            seq = parse_sequence(s.config.sequence)
            s.kept.append(dict(  # a lane's own steps, as experts.generate.HostRollout.lane
                observations=rng.normal(size=(n + 1, 80)).astype(np.float32),
                actions=rng.uniform(-1, 1, (n, 4)).astype(np.float32),
                rewards=rng.uniform(0, 1, n).astype(np.float32),
                stage=np.zeros(n, np.int8), subtask=np.full(n, seq[0], np.int8),
                omega=np.full(n, s.config.omega[0], np.float32), lengths=np.int32(n),
                sequence=seq, config_omega=s.config.omega, seed=0,
                stages_completed=np.int8(4)))
    return jobs, slots


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, nargs="+", default=[1, os.cpu_count() or 1])
    p.add_argument("--repeats", type=int, default=2, help="best of this many writes")
    p.add_argument("--tmp", default=None, help="folder to write into (default: system tmp)")
    add_out_arguments(p, help="folder for dataset_write.json")
    args = p.parse_args()
    refuse_overwrite(p, args, "dataset_write.json")
    if any(t < 1 for t in args.threads):
        raise SystemExit(f"--threads must be >= 1, got {args.threads}")
    jobs, slots = synthetic_slots()
    rows = []
    for threads in args.threads:
        walls = []
        for _ in range(args.repeats):
            root = tempfile.mkdtemp(prefix="suite_write", dir=args.tmp)
            try:
                t0 = time.perf_counter()
                entries, missing = D.write_datasets(root, jobs, slots, overwrite=False,
                                                    threads=threads)
                walls.append(time.perf_counter() - t0)
                size = sum(os.path.getsize(os.path.join(root, e["file"])) for e in entries)
            finally:
                shutil.rmtree(root)
        assert not missing and len(entries) == len(jobs)
        rows.append(dict(threads=threads, best_wall_s=min(walls), walls_s=walls,
                         datasets=len(entries), bytes=size))
        print(json.dumps(rows[-1]), flush=True)
    record = dict(machine=platform.processor() or platform.machine(), cpus=os.cpu_count(),
                  episodes=sum(s.needed for s in slots), rows=rows)
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "dataset_write.json"), record)
    for r in rows:
        print(f"{r['threads']} thread(s): {r['datasets']} files, {r['bytes'] / 1e9:.2f} GB in "
              f"{r['best_wall_s']:.2f} s (best of {args.repeats})")


if __name__ == "__main__":
    main()
