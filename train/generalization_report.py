"""The files of a generalization run (:mod:`train.generalization`), from its (method,
domain) records: ``generalization.md`` and ``generalization.json``, and per domain the shift
curve ``generalization_<domain>.png`` (and ``.pdf``), each written atomically; and the
robustness summary they share (:func:`robustness`)."""

from __future__ import annotations

import dataclasses
import datetime
import os

import jax
import mujoco
import numpy as np

import envs
from duskill_base.distributed import on_main
from duskill_base.files import jsonable, write_json, write_text
from duskill_base.provenance import loaded_code
from experts.heldout import KINDS, parse_orders
from train.generalization_config import GeneralizationConfig
from train.plots import generalization_figure, save_figure
from train.table_config import TableConfig
from train.table_report import stage_lines, stage_share

KIND_LABELS = {"odd_omega": "odd omegas", "unseen_order": "unseen orders"}
REPORT_NAME = "generalization"


def output_names(cfg: GeneralizationConfig) -> list[str]:
    """The files a run writes into ``cfg.out`` (besides its cached records and demos)."""
    return [f"{REPORT_NAME}.md", f"{REPORT_NAME}.json"] + [
        f"{REPORT_NAME}_{d}.{ext}" for d in cfg.domains for ext in ("png", "pdf")]


def _over(a, b) -> float | None:
    """a / b as a float, None where b is 0 (a score relative to none)."""
    return float(a / b) if b > 0 else None


def _trapezoid(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The trapezoid-rule integral of ``y`` (..., W) over ``x`` (W,), along the last axis."""
    return ((y[..., 1:] + y[..., :-1]) / 2 * np.diff(x)).sum(-1)


def robustness(scores, omegas, target_omegas) -> dict:
    """The shift curve's robustness summary.

    Args:
      scores: (K, T, S, W) mean stages completed (0..4) of K targets with each of T swept
        stages at each of W omegas, per seed (S).
      omegas: (W,) the sweep's omegas, increasing.
      target_omegas: (K, T) each target's own omega of each swept stage (one of ``omegas``).

    Returns a dict of plain floats (and per-seed lists): ``auc``, the area under the curve
    (the mean over targets and stages) divided by the sweep's omega span, i.e. the curve's
    mean height in stages (0..4); ``own``, the score at the target's own omega;
    ``farthest``, the score at the sweep's omega farthest from it (the mean of both ends
    where two are as far, as from a target at 4 on 0..8); ``farthest_over_own``, their
    ratio (None where ``own`` is 0); and ``farthest_distance``, how far that point is.
    """
    y, x = np.asarray(scores, float), np.asarray(omegas, float)
    own_w = np.asarray(target_omegas, float)
    k, t, s, _ = y.shape
    own, far, dist = np.zeros((k, t, s)), np.zeros((k, t, s)), np.zeros((k, t))
    for i, j in np.ndindex(k, t):
        d = np.abs(x - own_w[i, j])
        own[i, j] = y[i, j, :, int(np.argmin(d))]
        far[i, j] = y[i, j][:, d == d.max()].mean(-1)
        dist[i, j] = d.max()
    auc = _trapezoid(y.mean(axis=(0, 1)), x) / (x[-1] - x[0])  # (S,)
    own_s, far_s = own.mean(axis=(0, 1)), far.mean(axis=(0, 1))
    return {"auc": float(auc.mean()), "auc_per_seed": auc.tolist(),
            "own": float(own_s.mean()), "own_per_seed": own_s.tolist(),
            "farthest": float(far_s.mean()), "farthest_per_seed": far_s.tolist(),
            "farthest_over_own": _over(far_s.mean(), own_s.mean()),
            "farthest_over_own_per_seed": [_over(a, b) for a, b in zip(far_s, own_s)],
            "farthest_distance": float(dist.mean())}


def summary(rec: dict) -> dict:
    """A (method, domain) record's robustness row: the shift's :func:`robustness` and, per
    held-out kind, its mean over levels beside Table 1's and their ratio."""
    out = {"method": rec["method"], "domain": rec["domain"], **rec["shift"]["summary"]}
    for kind in KINDS:
        held = [v[kind]["mean"] for v in rec["heldout"].values()]
        table1 = [v[kind]["table1"]["mean"] for v in rec["heldout"].values()]
        out[kind] = {"mean": float(np.mean(held)), "table1": float(np.mean(table1)),
                     "relative": _over(np.mean(held), np.mean(table1))}
    return out


def _ratio(v) -> str:
    return "—" if v is None else f"{v:.2f}"


def _heldout_lines(recs: dict, cfg: GeneralizationConfig, names: list) -> list[str]:
    lines = []
    for kind in KINDS:
        lines += ["", f"### {KIND_LABELS[kind].capitalize()}", "",
                  "| domain | level | " + " | ".join(names) + " |",
                  "|---|---|" + "---:|" * len(names)]
        for d in cfg.domains:
            for lv in cfg.levels:
                row = []
                for m in cfg.methods:
                    h = recs[(m.lower(), d)]["heldout"][lv][kind]
                    row.append(f"{h['mean']:.2f} ± {h['std']:.2f} ({h['table1']['mean']:.2f})")
                lines.append(f"| {d} | {lv} | " + " | ".join(row) + " |")
    return lines


def _shift_lines(recs: dict, cfg: GeneralizationConfig, names: list) -> list[str]:
    first = recs[(cfg.methods[0].lower(), cfg.domains[0])]["shift"]
    omegas, marks = first["omegas"], set(first["target_omegas"])
    lines = []
    for d in cfg.domains:
        lines += ["", f"### {d}", "", "| omega | " + " | ".join(names) + " |",
                  "|---:|" + "---:|" * len(names)]
        for j, w in enumerate(omegas):
            row = [f"{recs[(m.lower(), d)]['shift']['curve']['mean'][j]:.2f} ± "
                   f"{recs[(m.lower(), d)]['shift']['curve']['std'][j]:.2f}" for m in cfg.methods]
            label = f"**{w:g}** (target)" if w in marks else f"{w:g}"
            lines.append(f"| {label} | " + " | ".join(row) + " |")
    head = " | ".join(f"{w:g}" for w in omegas)
    lines += ["", ("Per swept stage: stages completed (mean over seeds) at each omega of that "
                   "stage, the other stages at the target's."), "",
              f"| method | domain | stage | {head} |", "|---|---|---:|" + "---:|" * len(omegas)]
    swept = ["", ("The swept stage itself: share completed (share timed out) at each omega, over "
                  "the swept stages, targets, seeds and episodes."), "",
             f"| method | domain | {head} |", "|---|---|" + "---:|" * len(omegas)]
    for m in cfg.methods:
        for d in cfg.domains:
            rec = recs[(m.lower(), d)]
            for st, v in rec["shift"]["per_stage"].items():
                lines.append(f"| {rec['method']} | {d} | {st} | "
                             + " | ".join(f"{y:.2f}" for y in v["mean"]) + " |")
            groups = []
            for j in range(len(omegas)):
                counts = [v["stages"][j][st] for st, v in rec["shift"]["per_stage"].items()]
                groups.append({k: sum(c[k] for c in counts) for k in counts[0]})
            swept.append(f"| {rec['method']} | {d} | "
                         + " | ".join(stage_share(g) for g in groups) + " |")
    return lines + swept


def _mean_row(method: str, rows: list[dict]) -> dict:
    """The mean over domains of a method's :func:`summary` rows (ratios of the means)."""
    mean = lambda k: float(np.mean([r[k] for r in rows]))
    kinds = {k: {"relative": _over(np.mean([r[k]["mean"] for r in rows]),
                                   np.mean([r[k]["table1"] for r in rows]))} for k in KINDS}
    return {"method": method, "domain": "mean", "auc": mean("auc"), "own": mean("own"),
            "farthest": mean("farthest"),
            "farthest_over_own": _over(mean("farthest"), mean("own")), **kinds}


def _robustness_lines(rows: list[dict]) -> list[str]:
    lines = [("| method | domain | area / span | at the target's omega | farthest | "
              "farthest / target's | odd omegas / Table 1 | unseen orders / Table 1 |"),
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    by_method: dict = {}
    for r in rows:
        by_method.setdefault(r["method"], []).append(r)
    for m, mine in by_method.items():
        for r in mine + ([_mean_row(m, mine)] if len(mine) > 1 else []):
            lines.append(f"| {r['method']} | {r['domain']} | {r['auc']:.2f} | {r['own']:.2f} | "
                         f"{r['farthest']:.2f} | {_ratio(r['farthest_over_own'])} | "
                         f"{_ratio(r['odd_omega']['relative'])} | "
                         f"{_ratio(r['unseen_order']['relative'])} |")
    return lines


def _outcome_lines(recs: dict, cfg: GeneralizationConfig) -> list[str]:
    lines = ["", ("Per episode (mean): stages reached, reached but over the domain's constraint, "
                  "timed out; the share of episodes with all four."), "",
             ("| method | domain | level | targets | reached | over constraint | timed out | "
              "all four |"), "|---|---|---|---|---:|---:|---:|---:|"]
    cells, names = {}, {}
    for (m, d), rec in recs.items():
        names[m] = rec["method"]
        for lv, kinds in rec["heldout"].items():
            for kind, h in kinds.items():
                o = h["outcomes"]
                lines.append(f"| {rec['method']} | {d} | {lv} | {KIND_LABELS[kind]} | "
                             f"{o['reached']:.2f} | {o['over_constraint']:.2f} | "
                             f"{o['timed_out']:.2f} | {h['all_four']:.2f} |")
                cells[(m, d, f"{lv}, {KIND_LABELS[kind]}")] = h
    return lines + stage_lines(cells, names)


def write_report(cfg: GeneralizationConfig, tcfgs: dict[str, TableConfig], records: list[dict],
                 wall_s: float | None = None) -> dict:
    """Writes the report files of ``records`` (one per method and domain of ``cfg``) into
    ``cfg.out``; returns the JSON record. ``tcfgs``: each method's Table-1 settings."""
    recs = {(r["key"], r["domain"]): r for r in records}
    names = [recs[(m.lower(), cfg.domains[0])]["method"] for m in cfg.methods]
    rows = [summary(recs[(m.lower(), d)]) for m in cfg.methods for d in cfg.domains]
    commit, source = loaded_code()
    cards = sorted({r["device"] for r in records})
    date = datetime.datetime.now(datetime.UTC).date().isoformat()
    first = recs[(cfg.methods[0].lower(), cfg.domains[0])]["shift"]
    orders = parse_orders(cfg.orders)
    t1 = {m: {"seeds": t.seeds, "seed": t.seed, "episodes_per_target_and_seed": t.episodes,
              "pretrain_steps": t.pretrain_steps, "max_steps": t.max_steps,
              "fewshot": dataclasses.asdict(t.fewshot)} for m, t in tcfgs.items()}
    lines = [
        "# Generalization: held-out targets and shift without re-adapting", "",
        (f"card: {', '.join(cards)}; date: {date}; commit: {commit} (source digest {source}); "
         f"env `{envs.ENV_VERSION}`; jax {jax.__version__}, mujoco {mujoco.__version__}."),
        f"Models: the pretrained models kept by the Table-1 run in `{cfg.table1}` (none "
        "pretrained here); its cells' settings: " + "; ".join(
            f"{m}: {v['seeds']} seeds, {v['pretrain_steps']} pretraining steps, "
            f"{v['fewshot']['steps']} few-shot steps, {v['episodes_per_target_and_seed']} "
            "episodes per target and seed" for m, v in t1.items()) + ".",
        "", "## Held-out targets", "",
        (f"Fine-tuned from each target's own {cfg.demos_per_target} expert demonstrations "
         f"(seed {cfg.demo_seed}) and evaluated as Table 1: mean stages completed "
         "(0..4) ± std over seeds, Table 1's cell of the level in brackets. Odd omegas: the "
         "level's targets with every omega moved 0->1, 2->3, 4->5, 6->7, 8->7; unseen orders: "
         f"{len(orders)} of the orders no dataset holds, at the level's target omegas.")]
    lines += _heldout_lines(recs, cfg, names)
    lines += ["", "## Shift without re-adapting", "",
              (f"Table 1's few-shot policies of the {first['level']} targets "
               f"{', '.join(first['targets'])}, fine-tuned again with Table 1's keys, evaluated "
               f"with stage {', '.join(str(s) for s in first['stages'])} swept (each on its "
               "own, the others at the target's omegas); stages completed, mean over the swept "
               "stages, targets and episodes, ± std over seeds. Bold: the target's own omega.")]
    lines += _shift_lines(recs, cfg, names)
    lines += ["", "## Robustness", "",
              ("Per method and domain: the shift curve's area over its omega span (its mean "
               "height, 0..4), its score at the target's own omega and at the farthest omega "
               "of the sweep (the mean of both ends where they are as far), their ratio, and "
               "each held-out kind's mean over levels over Table 1's."), ""]
    lines += _robustness_lines(rows)
    lines += ["", "## Why stages failed (held-out targets)"] + _outcome_lines(recs, cfg)
    lines += ["", "time (s), each record's pass (few-shot: its method's whole pass): " + "; ".join(
        f"{r['method']} {r['domain']}: few-shot {r['wall_s']['fewshot']:.0f}, evaluation "
        f"{r['wall_s']['evaluate']:.0f}" for r in records)
        + ("" if wall_s is None else f"; this call {wall_s:.0f}"),
        (f"settings: levels {', '.join(cfg.levels)}; orders {', '.join(orders)}; shift omegas "
         f"{', '.join(f'{w:g}' for w in first['omegas'])}")]
    record = {"result": "generalization: held-out targets and shift without re-adapting "
                        "(stages completed, 0..4)",
              "card": cards[0] if len(cards) == 1 else cards, "date": date, "commit": commit,
              "source_digest": source, "env_version": envs.ENV_VERSION,
              "jax": jax.__version__, "mujoco": mujoco.__version__,
              "config": jsonable(dataclasses.asdict(cfg)), "table1_settings": t1,
              "wall_s": wall_s, "summary": rows, "records": records}

    def write():  # process 0 alone writes (every process computed the same report)
        write_text(os.path.join(cfg.out, f"{REPORT_NAME}.md"), "\n".join(lines) + "\n")
        for d in cfg.domains:
            save_figure(generalization_figure(records, d),
                        os.path.join(cfg.out, f"{REPORT_NAME}_{d}.png"))
        write_json(os.path.join(cfg.out, f"{REPORT_NAME}.json"), record)

    on_main("generalization report", write)
    return record


__all__ = ["KIND_LABELS", "REPORT_NAME", "output_names", "robustness", "summary", "write_report"]
