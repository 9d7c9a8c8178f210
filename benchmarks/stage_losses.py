"""Where a method loses its stages: a Table-1 record's per-stage outcomes, one method against
another in every row.

For each (domain, level) row of a ``table1.json`` (``duskill-mjx table1``'s record, or the
published ``docs/results/table1.json``), the studied method (``--method``, default DuSkill)
against ``--against`` (default: the best other method of that row), on the same layouts
and episodes: per episode, the stages completed, timed out (the stage's budget ran out)
and over the constraint (reached outside the domain's constraint: the speed cap or the
energy capacity), and the completion rate per sub-task, per omega and per position in the
sequence, with each group's deficit in stages per episode. The rows' largest deficits are
listed first. Nothing is run: the numbers are the record's.

  python benchmarks/stage_losses.py --table1 docs/results/table1.json --out out/benchmarks
"""

from __future__ import annotations

import argparse
import json
import os

from report import add_out_arguments, publish, refuse_overwrite  # benchmarks/report.py

GROUPS = ("by_subtask", "by_omega", "by_position")
OUTCOMES = ("completed", "timed_out", "over_constraint", "cut_off", "not_begun")


def episodes(cell: dict) -> int:
    """The episodes behind a cell: each has one stage at position 1."""
    return int(cell["stages"]["by_position"]["1"]["stages"])


def per_episode(cell: dict) -> dict:
    """{outcome: stages per episode} over the whole cell."""
    n = episodes(cell)
    totals = {k: 0 for k in OUTCOMES}
    for group in cell["stages"]["by_position"].values():
        for k in OUTCOMES:
            totals[k] += group.get(k, 0)
    return {k: v / n for k, v in totals.items()}


def group_rows(a: dict, b: dict, group: str) -> list[dict]:
    """One row per key of ``group`` (a sub-task, an omega or a position) present in both
    cells: each method's completion rate and time-outs per stage, and the deficit of ``a``
    in completed stages per episode (positive: ``a`` completes fewer)."""
    na, nb = episodes(a), episodes(b)
    ga, gb = a["stages"][group], b["stages"][group]
    rows = []
    for key in sorted(set(ga) & set(gb), key=lambda k: (len(k), k)):
        sa, sb = ga[key], gb[key]
        rows.append({
            "group": group.removeprefix("by_"), "key": key,
            "rate": sa["completed"] / max(sa["stages"], 1),
            "rate_against": sb["completed"] / max(sb["stages"], 1),
            "timed_out": sa["timed_out"] / max(sa["stages"], 1),
            "timed_out_against": sb["timed_out"] / max(sb["stages"], 1),
            "deficit": sb["completed"] / nb - sa["completed"] / na})
    return rows


def compare(record: dict, method: str, against: str | None) -> list[dict]:
    """Every row of ``record`` where ``method`` (a cell ``key``) has a cell: the comparison
    against ``against``'s cell, or the best other method's of the row (highest mean); rows
    without the other method are left out."""
    rows: dict = {}
    for c in record["cells"]:
        rows.setdefault((c["domain"], c["level"]), {})[c["key"]] = c
    out = []
    for (domain, level), cells in rows.items():
        if method not in cells:
            continue
        others = {k: c for k, c in cells.items() if k != method}
        if against is not None:
            if against not in cells:
                continue
            other = cells[against]
        elif others:
            other = max(others.values(), key=lambda c: c["mean"])
        else:
            continue
        a = cells[method]
        groups = [r for g in GROUPS for r in group_rows(a, other, g)]
        out.append({"domain": domain, "level": level, "method": a["method"],
                    "mean": a["mean"], "against": other["method"],
                    "mean_against": other["mean"], "per_episode": per_episode(a),
                    "per_episode_against": per_episode(other),
                    "groups": sorted(groups, key=lambda r: -r["deficit"])})
    return out


def markdown(rows: list[dict], source: str, record: dict, top: int) -> list[str]:
    """The page: a summary table, then each row's ``top`` largest deficits."""
    lines = [f"# Where stages are lost: {rows[0]['method'] if rows else ''}", "",
             f"From `{source}` ({record.get('card', '?')}, {record.get('date', '?')}, "
             f"commit {record.get('commit', '?')}): per episode, stages completed, timed "
             "out and over the constraint, the studied method first, the other after the "
             "slash. Nothing was run to make this page.", "",
             "| domain | level | against | stages | timed out | over constraint "
             "| largest deficits (stages per episode) |",
             "|---|---|---|---:|---:|---:|---|"]
    for r in rows:
        pa, pb = r["per_episode"], r["per_episode_against"]
        worst = ", ".join(f"{g['group']} {g['key']} {g['deficit']:+.2f}"
                          for g in r["groups"][:top] if g["deficit"] > 0) or "none"
        lines.append(f"| {r['domain']} | {r['level']} | {r['against']} "
                     f"| {pa['completed']:.2f} / {pb['completed']:.2f} "
                     f"| {pa['timed_out']:.2f} / {pb['timed_out']:.2f} "
                     f"| {pa['over_constraint']:.2f} / {pb['over_constraint']:.2f} | {worst} |")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--table1", required=True, help="a table1.json record")
    p.add_argument("--method", default="duskill", help="the studied method's key "
                   "(default %(default)s)")
    p.add_argument("--against", default=None,
                   help="the other method's key (default: the best other method per row)")
    p.add_argument("--top", type=int, default=3, help="deficits listed per row (default 3)")
    add_out_arguments(p, default="out/benchmarks")
    args = p.parse_args(argv)
    if args.top < 1:
        p.error(f"--top must be >= 1, got {args.top}")
    if not os.path.isfile(args.table1):
        p.error(f"--table1 {args.table1!r} is not a file")
    refuse_overwrite(p, args, "stage_losses.json", "stage_losses.md")
    try:
        with open(args.table1) as f:
            record = json.load(f)
        if not isinstance(record, dict) or "cells" not in record:
            raise ValueError("it has no cells")
        keys = {c["key"] for c in record["cells"]}
    except (ValueError, KeyError, TypeError, json.JSONDecodeError) as e:
        p.error(f"--table1 {args.table1!r}: not a table1.json record ({e})")
    method, against = args.method.lower(), args.against and args.against.lower()
    for name, flag in ((method, "--method"), (against, "--against")):
        if name is not None and name not in keys:
            p.error(f"{flag} {name!r}: no such method in the record; it has "
                    f"{', '.join(sorted(keys))}")
    try:
        rows = compare(record, method, against)
    except (KeyError, TypeError) as e:
        p.error(f"--table1 {args.table1!r}: a cell lacks its per-stage outcomes ({e})")
    if not rows:
        p.error(f"--method {args.method!r}: no row of the record compares it")
    publish(args.out, "stage_losses",
            {"source": args.table1, "card": record.get("card"), "date": record.get("date"),
             "commit": record.get("commit"), "method": args.method, "against": args.against,
             "rows": rows},
            markdown(rows, args.table1, record, args.top))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
