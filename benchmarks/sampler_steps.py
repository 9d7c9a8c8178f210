"""The diffusion sampler's effect on Table-1 cells: table runs that differ in their
sampler alone (``duskill-mjx table1 --sample-steps N`` into folders holding a copy of one
run's ``models/``, as gpu_session.sh's ``t1s<N>`` step does), compared cell by cell.

    python benchmarks/sampler_steps.py RUN_FULL RUN_DDIM20 RUN_DDIM10 --out OUT

The first folder is the reference. Per cell (method, domain, level) and run it writes the
sampler (from the cell's config), the score, its change from the reference's (mean over
the cell's targets of the per-target change, with its standard error over targets: the
runs share models, few-shot policies and episode layouts, so the targets pair), the
stages over the domain's constraint and timed out per episode, and the seconds of the
evaluation program of the pass that computed the cell (one program for all of a pass's
cells). Refuses runs whose cells were computed from other pretrained models or under
other settings than the reference's (only the sampler may differ). Output:
OUT/sampler_steps.md and .json.
"""

from __future__ import annotations

import argparse
import glob
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import report  # noqa: E402  (benchmarks/report.py)

# What a paired run must share with the reference (the sampler is in "config")
SHARED = ("pretrain_identity", "episodes_per_target_and_seed", "max_steps", "fewshot",
          "fewshot_data", "seeds")


def load_run(folder: str) -> dict:
    """{(method key, domain, level): cell} of a table run's ``cells/``, each read by
    :func:`train.tables.load_cell` (a corrupt or foreign file raises ValueError)."""
    from train.tables import load_cell

    cells = {}
    for path in sorted(glob.glob(os.path.join(folder, "cells", "*", "*.json"))):
        domain, _, level = os.path.splitext(os.path.basename(path))[0].partition("_")
        c = load_cell(folder, os.path.basename(os.path.dirname(path)), domain, level)
        cells[(c["key"], c["domain"], c["level"])] = c
    if not cells:
        raise ValueError(f"{folder} holds no cells (expected {folder}/cells/<method>/*.json)")
    return cells


def compare(folders: list[str]) -> dict:
    """The comparison record (see the module doc)."""
    runs = [load_run(f) for f in folders]
    ref = runs[0]
    rows = []
    for key in sorted(ref):
        base = ref[key]
        for folder, run in zip(folders, runs):
            c = run.get(key)
            if c is None:
                continue
            differ = [k for k in SHARED if c.get(k) != base.get(k)]
            if differ:
                raise ValueError(f"{folder}: cell {'/'.join(key)} differs from the reference's "
                                 f"in {differ}, not only in its sampler")
            targets = sorted(base["per_target"])
            diffs = [c["per_target"][t] - base["per_target"][t] for t in targets]
            n = len(diffs)
            mean = sum(diffs) / n
            se = (math.sqrt(sum((d - mean) ** 2 for d in diffs) / (n - 1) / n) if n > 1
                  else None)
            rows.append(dict(method=c["method"], domain=key[1], level=key[2], run=folder,
                             sample_steps=c["config"].get("sample_steps"), mean=c["mean"],
                             change=mean, change_se=se, targets=n,
                             over_constraint=c["outcomes"]["over_constraint"],
                             timed_out=c["outcomes"]["timed_out"],
                             evaluate_s=c["wall_s"]["evaluate"], commit=c.get("commit"),
                             source=c.get("source"), device=c.get("device")))
    return dict(runs=folders, rows=rows)


def markdown(record: dict) -> list[str]:
    lines = ["| method | domain | level | sampler | score | change (se over targets) | "
             "over constraint | timed out | evaluation (s) |",
             "|---|---|---|---|---:|---:|---:|---:|---:|"]
    for r in record["rows"]:
        sampler = "DDPM, all K" if r["sample_steps"] is None else f"DDIM {r['sample_steps']}"
        se = "" if r["change_se"] is None else f" ({r['change_se']:.2f})"
        lines.append(f"| {r['method']} | {r['domain']} | {r['level']} | {sampler} | "
                     f"{r['mean']:.2f} | {r['change']:+.2f}{se} | {r['over_constraint']:.2f} | "
                     f"{r['timed_out']:.2f} | {r['evaluate_s']:.1f} |")
    lines += ["", "runs: " + "; ".join(record["runs"]),
              "devices: " + ", ".join(sorted({str(r["device"]) for r in record["rows"]})),
              "commits: " + ", ".join(sorted({str(r["commit"]) for r in record["rows"]}))]
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="table run folders; the first is the reference")
    report.add_out_arguments(p, help="folder for sampler_steps.md and .json")
    args = p.parse_args(argv)
    report.refuse_overwrite(p, args, "sampler_steps.md", "sampler_steps.json")
    try:
        record = compare(args.runs)
    except (ValueError, KeyError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    report.publish(args.out, "sampler_steps", record, markdown(record))
    return 0


if __name__ == "__main__":
    sys.exit(main())
