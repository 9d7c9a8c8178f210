"""The files of a few-shot table: ``<name>.md``, ``.csv`` and ``.json`` from the cached
cells of a run's output folder (:func:`write_tables`), ours beside the paper's, with the
statistics the Markdown adds under the table: the drop from Source to Level 3, why stages
failed, the stages by omega, sub-task and position, the time by phase and the settings
the cells were computed under."""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Optional

import envs
from duskill_base.distributed import on_main
from duskill_base.files import jsonable, read_json, write_json, write_text
from train import paper_results
from train.cells import load_cell
from train.table_config import TableConfig


def stage_share(group: dict) -> str:
    """"completed (timed out)": a stage group's shares of its stages
    (:func:`duskill_mjx.evaluate.stage_breakdown`'s counts), as the tables print them."""
    return (f"{group['completed'] / group['stages']:.2f} "
            f"({group['timed_out'] / group['stages']:.2f})")


def stage_lines(cells: dict, names: dict) -> list[str]:
    """Markdown lines: per cell, the share of stages completed, by the stage's omega, by
    its sub-task and by its position in the sequence (1 to 4), with the share timed out in
    parentheses (the cells that record them; none: no lines)."""
    rows = [(m, d, lv, c["stages"]) for (m, d, lv), c in cells.items() if c and c.get("stages")]
    if not rows:
        return []
    omegas = sorted({w for *_, st in rows for w in st["by_omega"]}, key=float)
    subtasks = [t for t in envs.SUBTASKS if any(t in st["by_subtask"] for *_, st in rows)]
    positions = sorted({p for *_, st in rows for p in st["by_position"]}, key=int)
    share = lambda g: "" if g is None else stage_share(g)
    lines = ["", "Per stage: share of stages completed (share timed out), by the stage's "
                 "omega, by its sub-task and by its position in the sequence.", "",
             "| method | domain | level | " + " | ".join(
                 [f"omega {w}" for w in omegas] + subtasks + [f"stage {p}" for p in positions])
             + " |",
             "|---|---|---|" + "---:|" * (len(omegas) + len(subtasks) + len(positions))]
    for m, d, lv, st in rows:
        groups = ([st["by_omega"].get(w) for w in omegas]
                  + [st["by_subtask"].get(t) for t in subtasks]
                  + [st["by_position"].get(p) for p in positions])
        lines.append(f"| {names.get(m, m)} | {d} | {lv} | "
                     + " | ".join(share(g) for g in groups) + " |")
    return lines


def passes(cells: dict) -> dict:
    """The cells grouped by the pass (one ``run_method`` call) that computed them:
    {(method, pass index): [cells]}. A pass's cells share its few-shot and evaluation
    times, which are measured once per pass."""
    out: dict = {}
    for (m, _, _), c in cells.items():
        if c:
            w = c["wall_s"]
            out.setdefault((m, w["fewshot"], w["evaluate"]), []).append(c)
    return {(m, i): v for i, ((m, *_), v) in enumerate(out.items())}


def time_lines(cells: dict, names: dict) -> list[str]:
    """Markdown lines: the table's time by method and phase, summed over its passes
    (pretraining counted once per pass, with its first chunk, which holds the compile;
    evaluation with the wait for its program, compiled ahead)."""
    rows, total = [], dict(pretrain=0.0, first=0.0, fewshot=0.0, evaluate=0.0, compile=0.0)
    by_method: dict = {}
    for (m, _), group in passes(cells).items():
        w = group[0]["wall_s"]
        # The pass's own pretraining program is one time shared by its cells; loaded
        # models (a twin's) each took their own loading time.
        mine = lambda c: c["pretrained_by"] == m
        program = {c["wall_s"]["pretrain"]: c["wall_s"].get("pretrain_first_chunk_s", 0.0)
                   for c in group if mine(c)}
        t = by_method.setdefault(m, dict(passes=0, cells=0, **{k: 0.0 for k in total}))
        t["passes"] += 1
        t["cells"] += len(group)
        t["pretrain"] += sum(program.keys()) + sum(c["wall_s"]["pretrain"] for c in group
                                                   if not mine(c))
        t["first"] += sum(program.values())
        t["fewshot"] += w["fewshot"]
        t["evaluate"] += w["evaluate"]
        t["compile"] += w.get("evaluate_compile") or 0.0
    if not by_method:
        return []
    lines = ["", "Time (s) by phase, summed over each method's passes; pretraining's first "
                 "chunk holds its compile, evaluation's compile is the wait for its program "
                 "(compiled on a thread beside the pretraining and few-shot, so only what "
                 "they did not cover; process start, data loading and the embedding figure "
                 "are not counted):", "",
             "| method | passes | cells | pretrain (first chunk) | few-shot | evaluation "
             "(compile) | total |", "|---|---:|---:|---:|---:|---:|---:|"]
    for m, t in by_method.items():
        for k in total:
            total[k] += t[k]
        rows.append((names.get(m, m), t))
    for label, t in rows + [("all", dict(passes=sum(r["passes"] for _, r in rows),
                                         cells=sum(r["cells"] for _, r in rows), **total))]:
        lines.append(f"| {label} | {t['passes']} | {t['cells']} | {t['pretrain']:.0f} "
                     f"({t['first']:.0f}) | {t['fewshot']:.0f} | {t['evaluate']:.0f} "
                     f"({t['compile']:.0f}) | "
                     f"{t['pretrain'] + t['fewshot'] + t['evaluate']:.0f} |")
    return lines


def settings_lines(cells: dict, names: dict) -> list:
    """Markdown lines naming the settings the table's cells were computed under (from each
    cell's :func:`train.cells.cell_protocol`), so that a table gathered from several runs
    (:func:`train.cells.gather_cells`) says where they differ: the evaluation episodes per
    target and seed, their cap, the few-shot schedule, and each method's pretraining steps
    and first seed. A setting no cell records is left out.

    Args:
      cells: (method key, domain, level) -> the cell's record, or None where missing.
      names: method key -> the method's display name.
    """
    done = {k: c for k, c in cells.items() if c}
    shown = lambda v: "env's" if v is None else json.dumps(v, sort_keys=True)
    order = lambda values: sorted(values, key=lambda v: (len(v), v))  # 2 before 10
    parts, differ = [], []
    for field, label in (("episodes_per_target_and_seed", "episodes per target and seed"),
                         ("max_steps", "evaluation cap (steps)"), ("fewshot", "few-shot")):
        values = order({shown(c[field]) for c in done.values() if field in c})
        if values:
            parts.append(f"{label}: {' / '.join(values)}")
            differ += [label] if len(values) > 1 else []
    for m in dict.fromkeys(k[0] for k in done):
        ids = [c["pretrain_identity"] for k, c in done.items()
               if k[0] == m and "pretrain_identity" in c]
        for field, label in (("steps", "pretraining steps"), ("seed", "first seed")):
            values = order({str(i[field]) for i in ids})
            if values:
                parts.append(f"{names.get(m, m)} {label}: {' / '.join(values)}")
                differ += [f"{names.get(m, m)} {label}"] if len(values) > 1 else []
    if not parts:
        return []
    lines = ["", "settings: " + "; ".join(parts)]
    if differ:
        lines.append(f"**The cells were computed under different settings** ({', '.join(differ)}): "
                     "compare them with care, or recompute the odd ones.")
    return lines


def write_tables(cfg: TableConfig, wall_s: Optional[float] = 0.0, name: str = "table1",
                 gathered_from: Optional[dict] = None) -> dict:
    """<name>.md / .csv / .json from the cached cells (ours beside the paper's).

    Args:
      wall_s: the run's seconds, recorded in the JSON; None for a gathered table, whose
        cells were computed by other runs.
      gathered_from: for a gathered table, each source folder's own ``wall_s`` (None where
        the source holds no ``<name>.json``), recorded in the JSON and listed in the
        Markdown, so that the table's time is the sum of its runs'.
    """
    cells = {(m.lower(), d, lv): load_cell(cfg.out, m, d, lv)
             for m in cfg.methods for d in cfg.domains for lv in cfg.levels}
    names = {m.lower(): c["method"] for (m, _, _), c in cells.items() if c}
    fmt = lambda mean, std: f"{mean:.2f} ± {std:.2f}"
    header = "| domain | level | " + " | ".join(
        f"{names.get(m.lower(), m)} (ours) | paper" for m in cfg.methods) + " |"
    lines = [header, "|---|---|" + "---:|---:|" * len(cfg.methods)]
    csv = ["method,domain,level,mean,std,paper_mean,paper_std,seeds,episodes_per_seed,device"]
    for d in cfg.domains:
        for lv in cfg.levels:
            row = [d, lv]
            for m in cfg.methods:
                c = cells[(m.lower(), d, lv)]
                p = paper_results.fewshot(m.lower(), d, lv)
                row.append("—" if c is None else fmt(c["mean"], c["std"]))
                row.append("—" if p is None else fmt(*p))
                if c is not None:
                    eps = c["episodes_per_target_and_seed"] * len(c["per_target"])
                    csv.append(",".join(str(x) for x in (
                        m.lower(), d, lv, f"{c['mean']:.4f}", f"{c['std']:.4f}",
                        "" if p is None else p[0], "" if p is None else p[1], c["seeds"],
                        eps, c["device"])))
            lines.append("| " + " | ".join(row) + " |")
    # Robustness: drop from Source to Level 3, per method and domain, ours and the paper's.
    drops = {}
    for m in cfg.methods:
        for d in cfg.domains:
            src, l3 = cells.get((m.lower(), d, "source")), cells.get((m.lower(), d, "level3"))
            if src and l3 and src["mean"] > 0:
                drops[f"{m.lower()}/{d}"] = 1.0 - l3["mean"] / src["mean"]
    if drops:
        lines += ["", "Drop from Source to Level 3 (1 - L3 / Source), ours:"]
        lines += [f"- {k}: {v:.1%}" for k, v in drops.items()]
    # Why stages failed.
    why = [(m, d, lv, c["outcomes"]) for (m, d, lv), c in cells.items() if c]
    if why:
        lines += ["", "Per episode (mean): stages reached, reached but over the domain's "
                      "constraint, timed out; energy: median stage energy / capacity.", "",
                  "| method | domain | level | reached | over constraint | timed out | "
                  "energy / capacity |", "|---|---|---|---:|---:|---:|---:|"]
        for m, d, lv, o in why:
            e = o.get("energy_over_capacity_median")
            lines.append(f"| {names.get(m, m)} | {d} | {lv} | {o['reached']:.2f} | "
                         f"{o['over_constraint']:.2f} | {o['timed_out']:.2f} | "
                         f"{'' if e is None else f'{e:.2f}'} |")
    lines += stage_lines(cells, names)
    lines += time_lines(cells, names)
    done = [c for c in cells.values() if c]
    devices = sorted({c["device"] for c in done})
    lines += ["", f"cards: {', '.join(devices) or '—'}; seeds per cell: "
                  f"{sorted({c['seeds'] for c in done})}; commits: "
                  f"{sorted({str(c['commit']) for c in done})}; sources: "
                  f"{sorted({str(c.get('source')) for c in done})}"]
    lines += settings_lines(cells, names)
    if gathered_from:
        lines += ["", "gathered from (each run's wall time): " + "; ".join(
            f"{src} ({'—' if w is None else f'{w:.1f} s'})" for src, w in gathered_from.items())]
    record = dict(config=jsonable(dataclasses.asdict(cfg)),
                  wall_s=wall_s, drops=drops,
                  cells=[c for c in done])
    if gathered_from is not None:
        record["gathered_from"] = dict(gathered_from)

    def write():  # process 0 alone writes (every process computed the same tables)
        for ext, text in (("md", lines), ("csv", csv)):
            write_text(os.path.join(cfg.out, f"{name}.{ext}"), "\n".join(text) + "\n")
        write_json(os.path.join(cfg.out, f"{name}.json"), record)

    on_main(f"tables {name}", write)
    return record


def source_wall(src: str, name: str = "table1") -> Optional[float]:
    """The ``wall_s`` of the table that the run in ``src`` wrote (``src/<name>.json``), or
    None where it wrote none or was itself gathered. A corrupt file raises ValueError."""
    record = read_json(os.path.join(src, f"{name}.json"), "delete it or gather without it")
    wall = (record or {}).get("wall_s")
    return float(wall) if isinstance(wall, (int, float)) else None


__all__ = ["passes", "settings_lines", "source_wall", "stage_lines", "stage_share",
           "time_lines", "write_tables"]
