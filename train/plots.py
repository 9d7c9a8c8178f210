"""The project's figures, drawn with matplotlib from the records the runs write.

Each figure is a function of a result record (a run's JSON, read back with ``json.load``,
or the same dicts before they are written) and returns a matplotlib ``Figure``;
:func:`save_figure` writes it as a PNG (for the README and the docs) with a PDF beside it
(vector, for a paper). So any past run's figure can be drawn again from its JSON:

  fig = learning_curves_figure(json.load(open("t2/table2.json")))
  save_figure(fig, "t2/curves.png")                      # writes curves.png and curves.pdf

- :func:`learning_curves_figure`: Table 2's learning curves (stages completed against env
  steps, a panel per level, mean over seeds with the seeds' std shaded, as in the paper's
  Fig. 5b).
- :func:`fewshot_curve_figure`: the few-shot sample-efficiency curve (stages completed
  against few-shot trajectories, Fig. 5a).
- :func:`embedding_figure`: the embedding figure (Fig. 4): the 2-D projection of z_rho
  coloured by sub-task and of z_sigma by omega (and by domain type where the windows
  come from several). :func:`embedding_points` packs the points into the record.
- :func:`domain_matrix_figure`: the scripted expert's domain-shift heat map.
- :func:`generalization_figure`: the generalization run's shift curve (stages completed
  against the swept stage's omega, a line per method, the target's omega marked).

Figures are made through matplotlib's object API on an explicit Agg canvas, never
through pyplot, so no display is needed and no global backend is changed.
"""

from __future__ import annotations

import io
from typing import Iterable, Optional, Sequence

import numpy as np
from matplotlib import colormaps, rc_context
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import FuncFormatter, MaxNLocator

from duskill_base.files import write_bytes
from duskill_mjx.probes import OMEGA_CLASSES
from envs.tasks import DOMAINS, SUBTASKS

STAGES = 4  # stages of a task: every score here is stages completed, 0..4
STAGES_LABEL = "stages completed (of 4)"
METHOD_COLORS = {"BC+SAC": "tab:red", "BC": "tab:red", "SPiRL-c": "tab:blue",
                 "DuSkill": "tab:green", "SPiRL-c*": "tab:orange", "FIST*": "tab:purple",
                 "SPiRL*": "tab:brown", "DU": "tab:olive", "HDU": "tab:cyan"}
SUBTASK_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red")  # by envs.tasks.SUBTASKS
DOMAIN_COLORS = ("tab:blue", "tab:orange", "tab:green")  # by envs.tasks.DOMAINS
_EXTRA_COLORS = ("tab:pink", "tab:gray", "black", "gold")
_OMEGA_CMAP = "viridis"
_PNG_DPI = 150


# ---- figures and files ---------------------------------------------------------------------

def new_figure(width: float, height: float) -> Figure:
    """A Figure of ``width`` x ``height`` inches on an Agg canvas (no display), in the
    project's style: white, constrained layout."""
    fig = Figure(figsize=(width, height), layout="constrained", facecolor="white")
    FigureCanvasAgg(fig)
    return fig


def figure_bytes(fig: Figure, fmt: str = "png") -> bytes:
    """``fig`` encoded as ``fmt`` ('png', 'pdf' or 'svg'); no timestamps, so the same
    figure gives the same bytes."""
    metadata = {"png": {"Software": None}, "pdf": {"CreationDate": None, "Producer": None},
                "svg": {"Date": None}}
    if fmt not in metadata:
        raise ValueError(f"figure_bytes: fmt must be one of {sorted(metadata)}, got {fmt!r}")
    buf = io.BytesIO()
    with rc_context({"svg.hashsalt": "duskill-mjx"}):  # SVG ids from a fixed salt
        fig.savefig(buf, format=fmt, dpi=_PNG_DPI, metadata=metadata[fmt])
    return buf.getvalue()


def save_figure(fig: Figure, png_path: str, vector: str = "pdf") -> tuple[str, str]:
    """Writes ``fig`` to ``png_path`` and, as ``vector`` ('pdf' or 'svg'), beside it with
    that suffix, each atomically; returns the two paths."""
    if vector not in ("pdf", "svg"):
        raise ValueError(f"save_figure: vector must be 'pdf' or 'svg', got {vector!r}")
    if not png_path.endswith(".png"):
        raise ValueError(f"save_figure: the path must end in .png, got {png_path!r}")
    vector_path = png_path[:-len(".png")] + "." + vector
    write_bytes(png_path, figure_bytes(fig, "png"))
    write_bytes(vector_path, figure_bytes(fig, vector))
    return png_path, vector_path


def _method_color(name: str, others: Iterable[str]):
    """METHOD_COLORS[name]; a method not in it gets the next of _EXTRA_COLORS, in the
    order of ``others`` (all the figure's method names)."""
    if name in METHOD_COLORS:
        return METHOD_COLORS[name]
    extra = [n for n in dict.fromkeys(others) if n not in METHOD_COLORS]
    return _EXTRA_COLORS[extra.index(name) % len(_EXTRA_COLORS)]


def _stage_axis(ax) -> None:
    ax.set_ylim(-0.1, STAGES + 0.1)
    ax.set_yticks(range(STAGES + 1))
    ax.set_ylabel(STAGES_LABEL)
    ax.grid(True, color="0.9", linewidth=0.8)
    ax.set_axisbelow(True)


def _band(ax, x, mean, std, color, label) -> None:
    """A mean line with markers and a band of +- std, clipped to the 0..4 stages. Bands
    lie under every line (zorder), so no method's band hides another's line."""
    x, mean, std = (np.asarray(v, float) for v in (x, mean, std))
    ax.fill_between(x, np.clip(mean - std, 0, STAGES), np.clip(mean + std, 0, STAGES),
                    color=color, alpha=0.2, linewidth=0, zorder=1)
    ax.plot(x, mean, color=color, marker="o", markersize=3.5, linewidth=1.8, label=label,
            zorder=2)


def _spread_handle():
    return Patch(facecolor="0.6", alpha=0.35, label="± 1 std over seeds")


# ---- Table 2: learning curves --------------------------------------------------------------

def curve_cells(record, setting: Optional[str] = None) -> list[dict]:
    """Table 2's learning curves as ``[{"method", "level", "row", "env_steps", "curve"}]``
    (``curve``: one ``{"mean", "std", ...}`` per evaluation, at ``env_steps``), from any
    of the records that hold them:

    - a run's ``table2.json`` (``{"methods": {key: method record}}``, written by
      ``duskill-mjx table2``);
    - a list of method records (each with ``column``, ``env_steps`` and
      ``levels[level]["curve"]``), as the run has them before writing;
    - the results page's ``table2.json`` (``{"cells": [...]}``, each cell with its
      ``setting``): pass ``setting`` where it holds several.

    Raises:
      ValueError: a record of none of these forms, or several settings and none chosen
        (or one that is not there).
    """
    if isinstance(record, dict) and "cells" in record:
        cells = [c for c in record["cells"] if "curve" in c]
        settings = list(dict.fromkeys(c.get("setting") for c in cells))
        if setting is None and len(settings) > 1:
            raise ValueError(f"curve_cells: the record holds the settings {settings}; pass "
                             "setting=")
        if setting is not None:
            if setting not in settings:
                raise ValueError(f"curve_cells: no setting {setting!r} in {settings}")
            cells = [c for c in cells if c.get("setting") == setting]
        return [dict(method=c["method"], level=c["level"], row=c.get("row", c["level"]),
                     env_steps=list(c["env_steps"]), curve=list(c["curve"])) for c in cells]
    if isinstance(record, dict) and "methods" in record:
        methods = list(record["methods"].values())
    elif isinstance(record, dict) and "levels" in record:
        methods = [record]
    elif isinstance(record, (list, tuple)):
        methods = list(record)
    else:
        raise ValueError("curve_cells: expected a table2.json record (with 'methods' or "
                         "'cells') or a list of method records")
    out = []
    for m in methods:
        for lv, c in m["levels"].items():
            out.append(dict(method=m.get("column", m.get("method")), level=lv,
                            row=c.get("row", lv), env_steps=list(m["env_steps"]),
                            curve=list(c["curve"])))
    return out


def learning_curves_figure(record, *, levels: Optional[Sequence[str]] = None,
                           methods: Optional[Sequence[str]] = None,
                           setting: Optional[str] = None,
                           title: Optional[str] = None) -> Figure:
    """Table 2's learning curves: a panel per level, stages completed (0..4) at each
    evaluation against env steps, a line per method (mean over seeds) with the seeds'
    std shaded.

    Args:
      record: a record :func:`curve_cells` reads (a run's ``table2.json``, its method
        records, or the results page's ``table2.json``).
      levels: the levels to draw, in order (default: all, in the record's order).
      methods: the methods (columns, e.g. "DuSkill") to draw (default: all).
      setting: which SAC setting of a page that holds several.
      title: a line above the panels.

    Raises:
      ValueError: a record :func:`curve_cells` does not read, or nothing left to draw.
    """
    cells = curve_cells(record, setting)
    if methods is not None:
        cells = [c for c in cells if c["method"] in methods]
    levels = list(dict.fromkeys(c["level"] for c in cells)) if levels is None else list(levels)
    cells = [c for c in cells if c["level"] in levels and c["curve"]]
    if not cells:
        raise ValueError("learning_curves_figure: no curve to draw for these levels and "
                         "methods")
    names = [c["method"] for c in cells]
    fig = new_figure(4.6 * len(levels), 3.6)
    axes = fig.subplots(1, len(levels), sharey=True, squeeze=False)[0]
    x_max = max(max(c["env_steps"]) for c in cells)
    for ax, lv in zip(axes, levels):
        here = [c for c in cells if c["level"] == lv]
        for c in here:
            steps = c["env_steps"][:len(c["curve"])]
            _band(ax, steps, [p["mean"] for p in c["curve"]], [p["std"] for p in c["curve"]],
                  _method_color(c["method"], names), c["method"])
        row = here[0]["row"] if here else lv
        ax.set_title(row if row == lv else f"{row} ({lv})")
        _stage_axis(ax)
        ax.set_xlim(0, max(x_max, 1))
        ax.xaxis.set_major_locator(MaxNLocator(7, steps=[1, 2, 5, 10]))
        ax.xaxis.set_major_formatter(FuncFormatter(
            lambda v, _: f"{v / 1000:g}k" if x_max >= 10_000 else f"{v:g}"))
        ax.set_xlabel("environment steps")
        if ax is not axes[0]:
            ax.set_ylabel("")
    handles = [Line2D([], [], color=_method_color(n, names), marker="o", markersize=3.5,
                      label=n) for n in dict.fromkeys(names)] + [_spread_handle()]
    fig.legend(handles=handles, loc="outside upper center", ncols=len(handles), frameon=False)
    if title:
        fig.suptitle(title)
    return fig


# ---- few-shot sample efficiency ------------------------------------------------------------

def fewshot_points(curves) -> list[dict]:
    """The few-shot curve's points as ``[{"method", "domain", "level", "trajectories",
    "mean", "std", "seeds"}]``, from the run's ``fewshot_curve.json`` (a list of
    ``{"method", "level", "curve": {k: [mean, std]}}``, keys int or str) or the results
    page's (``{"points": [...]}``).

    Raises:
      ValueError: a record of neither form.
    """
    if isinstance(curves, dict) and "points" in curves:
        return [dict(method=p["method"], domain=p.get("domain"), level=p.get("level"),
                     trajectories=int(p["trajectories"]), mean=float(p["mean"]),
                     std=float(p["std"]), seeds=p.get("seeds")) for p in curves["points"]]
    if not isinstance(curves, (list, tuple)) or not all(
            isinstance(c, dict) and "curve" in c for c in curves):
        raise ValueError("fewshot_points: expected fewshot_curve.json's list of curves or a "
                         "record with 'points'")
    return [dict(method=c["method"], domain=c.get("domain"), level=c.get("level"),
                 trajectories=int(k), mean=float(v[0]), std=float(v[1]), seeds=c.get("seeds"))
            for c in curves for k, v in c["curve"].items()]


def fewshot_curve_figure(curves, *, title: Optional[str] = None) -> Figure:
    """The few-shot sample-efficiency curve: stages completed (0..4) against the few-shot
    trajectories per target, a line per method (mean over seeds) with the seeds' std
    shaded (the paper's Fig. 5a).

    Args:
      curves: a record :func:`fewshot_points` reads.
      title: default "Few-shot imitation, <domain> <level>".

    Raises:
      ValueError: a record :func:`fewshot_points` does not read, or no points.
    """
    pts = fewshot_points(curves)
    if not pts:
        raise ValueError("fewshot_curve_figure: no points to draw")
    names = list(dict.fromkeys(p["method"] for p in pts))
    fig = new_figure(5.2, 3.8)
    ax = fig.subplots()
    for name in names:
        mine = sorted((p for p in pts if p["method"] == name), key=lambda p: p["trajectories"])
        _band(ax, [p["trajectories"] for p in mine], [p["mean"] for p in mine],
              [p["std"] for p in mine], _method_color(name, names), name)
    shots = sorted({p["trajectories"] for p in pts})
    ax.set_xticks(shots)
    ax.set_xlim(min(shots) - 0.5, max(shots) + 0.5)
    ax.set_xlabel("few-shot trajectories per target")
    _stage_axis(ax)
    handles = ax.get_legend_handles_labels()[0] + [_spread_handle()]
    ax.legend(handles=handles, loc="lower right", fontsize="small")
    where = list(dict.fromkeys(" ".join(str(p[k]) for k in ("domain", "level") if p.get(k))
                               for p in pts))
    ax.set_title(title or ("Few-shot imitation" + (f", {'; '.join(w for w in where if w)}"
                                                   if any(where) else "")))
    return fig


# ---- embeddings ----------------------------------------------------------------------------

def embedding_points(xy_rho, xy_sigma, subtask, omega_class, domain=None,
                     decimals: int = 3) -> dict:
    """The embedding figure's points as JSON-able lists, for the embedding record's
    ``points`` (what :func:`embedding_figure` draws).

    Args:
      xy_rho, xy_sigma: (M, 2) projections of z_rho and z_sigma.
      subtask: (M,) int sub-task id (envs.tasks.SUBTASKS).
      omega_class: (M,) int class of probes.OMEGA_CLASSES (stored as the omega itself).
      domain: optional (M,) int domain type id (envs.tasks.DOMAINS).
      decimals: coordinates are rounded to this many decimals.

    Raises:
      ValueError: arrays whose shapes disagree.
    """
    xy_rho, xy_sigma = np.asarray(xy_rho, float), np.asarray(xy_sigma, float)
    subtask, omega_class = np.asarray(subtask, int), np.asarray(omega_class, int)
    m = xy_rho.shape[0]
    shapes = [xy_rho.shape, xy_sigma.shape, subtask.shape, omega_class.shape]
    if shapes[:2] != [(m, 2)] * 2 or shapes[2:] != [(m,)] * 2 or (
            domain is not None and np.shape(domain) != (m,)):
        raise ValueError(f"embedding_points: expected (M, 2), (M, 2), (M,), (M,) [, (M,)], got "
                         f"{shapes + ([np.shape(domain)] if domain is not None else [])}")
    out = {"xy_rho": np.round(xy_rho, decimals).tolist(),
           "xy_sigma": np.round(xy_sigma, decimals).tolist(),
           "subtask": subtask.tolist(),
           "omega": [OMEGA_CLASSES[i] for i in omega_class.tolist()]}
    if domain is not None:
        out["domain"] = np.asarray(domain, int).tolist()
    return out


def _scatter(ax, xy, labels, names, colors, axis_name: str, title: str) -> None:
    """One panel: points ``xy`` coloured by ``labels`` (index into names/colors), drawn in
    a fixed shuffled order so that no class always lies on top; the legend counts each."""
    xy, labels = np.asarray(xy, float).reshape(-1, 2), np.asarray(labels)
    order = np.random.default_rng(0).permutation(len(xy))
    size = 9 if len(xy) <= 1000 else 5
    ax.scatter(xy[order, 0], xy[order, 1], s=size, c=[colors[k] for k in labels[order]],
               alpha=0.7, linewidths=0, rasterized=len(xy) > 5000)
    handles = [Line2D([], [], linestyle="", marker="o", markersize=5, color=colors[k],
                      label=f"{names[k]} ({int(np.sum(labels == k))})")
               for k in range(len(names)) if np.any(labels == k)]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.13),
              ncols=min(len(handles), 4), fontsize="small", frameon=False,
              handletextpad=0.2, columnspacing=1.0)
    ax.set_xlabel(f"{axis_name} 1 (arbitrary units)")
    ax.set_ylabel(f"{axis_name} 2 (arbitrary units)")
    ax.set_title(title, fontsize="medium")
    ax.set_aspect("equal", adjustable="datalim")


def _score(v) -> str:
    return "n/a" if v is None else f"{v:.2f}"


def embedding_figure(report: dict, *, title: Optional[str] = None) -> Figure:
    """The paper's embedding figure (Fig. 4) from an embedding record
    (``embeddings.json`` of ``duskill-mjx embeddings`` or of Table 1's DuSkill pass):
    z_rho coloured by sub-task, z_sigma coloured by omega, and, where the windows hold
    several domain types, z_sigma coloured by domain type; each panel's title gives its
    linear-probe test accuracies.

    Args:
      report: a dict with ``points`` (:func:`embedding_points`) and optionally ``title``,
        ``projection`` ('tsne' or 'pca') and ``probes`` (the probe accuracies).
      title: the figure's title (default the record's, else "DuSkill embeddings").

    Raises:
      ValueError: a record without ``points`` (records written before the points were
        kept cannot be drawn again).
    """
    if "points" not in report:
        raise ValueError("embedding_figure: the record has no 'points' (the projected "
                         "embeddings); run the embedding report again to keep them")
    pts, probes = report["points"], report.get("probes", {})
    axis_name = "PC" if report.get("projection") == "pca" else "t-SNE"
    omega = np.asarray(pts["omega"], float)
    omega_idx = np.argmin(np.abs(omega[:, None] - np.asarray(OMEGA_CLASSES)), axis=1)
    cmap = colormaps[_OMEGA_CMAP]
    omega_colors = [cmap(i / (len(OMEGA_CLASSES) - 1)) for i in range(len(OMEGA_CLASSES))]
    panels = [
        (pts["xy_rho"], pts["subtask"], SUBTASKS, SUBTASK_COLORS,
         f"z_rho (domain-invariant) by sub-task\nprobe: sub-task "
         f"{_score(probes.get('subtask_from_z_rho'))}, omega "
         f"{_score(probes.get('omega_from_z_rho'))}"),
        (pts["xy_sigma"], omega_idx, [f"ω = {o:g}" for o in OMEGA_CLASSES], omega_colors,
         f"z_sigma (domain-variant) by omega\nprobe: sub-task "
         f"{_score(probes.get('subtask_from_z_sigma'))}, omega "
         f"{_score(probes.get('omega_from_z_sigma'))}")]
    domain = pts.get("domain")
    if domain is not None and len(set(domain)) >= 2:
        panels.append((pts["xy_sigma"], domain, DOMAINS, DOMAIN_COLORS,
                       f"z_sigma (domain-variant) by domain type\nprobe: domain "
                       f"{_score(probes.get('domain_from_z_sigma'))} (from z_rho "
                       f"{_score(probes.get('domain_from_z_rho'))})"))
    fig = new_figure(4.8 * len(panels), 5.6)
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (xy, labels, names, colors, panel_title) in zip(axes, panels):
        _scatter(ax, xy, labels, names, colors, axis_name, panel_title)
    fig.suptitle(title or report.get("title") or "DuSkill embeddings")
    return fig


# ---- the domain-shift matrix ---------------------------------------------------------------

def domain_matrices(record: dict, key: str = "stages_completed") -> dict:
    """``{domain: (5, 5) array}`` of a domain-matrix record: the benchmark's
    ``domain_matrix.json`` (``matrices[domain][key]``) or the results page's
    (``domains[domain]["matrix"][key]``); rows the expert's omega, columns the domain's.

    Raises:
      ValueError: a record of neither form, or no ``key`` in it.
    """
    if "matrices" in record:
        raw = {d: m for d, m in record["matrices"].items()}
    elif "domains" in record:
        raw = {d: v["matrix"] for d, v in record["domains"].items()}
    else:
        raise ValueError("domain_matrices: expected a domain_matrix.json record (with "
                         "'matrices' or 'domains')")
    try:
        return {d: np.asarray(m[key], float) for d, m in raw.items()}
    except KeyError:
        raise ValueError(f"domain_matrices: no {key!r} in the record") from None


def domain_matrix_figure(record: dict, *, domains: Optional[Sequence[str]] = None,
                         key: str = "stages_completed", note: Optional[str] = None) -> Figure:
    """Heat map of the domain-shift matrix: one panel per domain type, the expert made for
    omega i (rows) run in a domain of omega j (columns), each cell its mean stages
    completed (0..4) written in it, one colour scale for all panels.

    Args:
      record: a record :func:`domain_matrices` reads (its ``omegas`` name the rows and
        columns; default 0, 2, 4, 6, 8).
      domains: the domain types to draw, in order (default all in the record).
      key: 'stages_completed' or 'stages_reached'.
      note: a line under the panels (default the record's card, where it names one).

    Raises:
      ValueError: a record :func:`domain_matrices` does not read, or an unknown domain.
    """
    mats = domain_matrices(record, key)
    names = list(mats) if domains is None else list(domains)
    unknown = [d for d in names if d not in mats]
    if unknown or not names:
        raise ValueError(f"domain_matrix_figure: domains {unknown or names} not in the record "
                         f"(it has {list(mats)})")
    omegas = [float(o) for o in record.get("omegas", OMEGA_CLASSES)]
    labels = [f"{o:g}" for o in omegas]
    fig = new_figure(3.4 * len(names) + 0.9, 3.7)
    axes = fig.subplots(1, len(names), squeeze=False)[0]
    cmap = colormaps["viridis"]
    image = None
    for ax, d in zip(axes, names):
        m = mats[d]
        image = ax.imshow(m, cmap=cmap, vmin=0, vmax=STAGES, origin="upper")
        for i, j in np.ndindex(m.shape):
            ax.text(j, i, f"{m[i, j]:.2f}", ha="center", va="center", fontsize="small",
                    color="black" if m[i, j] > 0.6 * STAGES else "white")
        ax.set_xticks(range(len(labels)), labels)
        ax.set_yticks(range(len(labels)), labels)
        ax.set_xlabel("domain's omega (run in)")
        ax.set_ylabel("expert's omega (made for)")
        card = (record.get("domains", {}).get(d, {}) or {}).get("card")
        ax.set_title(d + (f"\n{card}" if card and note is None else ""), fontsize="medium")
    cbar = fig.colorbar(image, ax=list(axes), shrink=0.85)
    cbar.set_label(key.replace("_", " ") + " (of 4)")
    device = record.get("device")
    if note or device:
        fig.supxlabel(note or device, fontsize="small", color="0.4")
    return fig


# ---- generalization: the shift curve -------------------------------------------------------

def generalization_figure(record: dict, domain: str, *, title: str | None = None) -> Figure:
    """The shift curve of one domain: stages completed (0..4) against the swept stage's
    omega, a line per method (the mean over seeds of the mean over the swept stages, the
    targets and the episodes) with the seeds' std shaded, and the few-shot target's own
    omega (or omegas) of the swept stages marked.

    Args:
      record: ``generalization.json`` (``{"records": [...]}``) or a list of its
        (method, domain) records, each with ``method``, ``domain`` and ``shift``.
      domain: the domain to draw.
      title: default "<domain>: <level> targets, stage(s) <stages> swept".

    Raises:
      ValueError: no record of ``domain``.
    """
    records = record["records"] if isinstance(record, dict) else list(record)
    mine = [r for r in records if r.get("domain") == domain and r.get("shift")]
    if not mine:
        raise ValueError(f"generalization_figure: no record of domain {domain!r}")
    names = [r["method"] for r in mine]
    fig = new_figure(5.6, 3.8)
    ax = fig.subplots()
    for r in mine:
        sh = r["shift"]
        _band(ax, sh["omegas"], sh["curve"]["mean"], sh["curve"]["std"],
              _method_color(r["method"], names), r["method"])
    targets = sorted({w for r in mine for w in r["shift"]["target_omegas"]})
    for i, w in enumerate(targets):
        ax.axvline(w, color="0.25", linestyle="--", linewidth=1.1, zorder=1.5,
                   label="few-shot target's omega" if i == 0 else None)
    omegas = mine[0]["shift"]["omegas"]
    ax.set_xlim(min(omegas) - 0.2, max(omegas) + 0.2)
    ax.set_xlabel("omega of the swept stage")
    _stage_axis(ax)
    handles = ax.get_legend_handles_labels()[0] + [_spread_handle()]
    ax.legend(handles=handles, loc="best", fontsize="small")
    sh = mine[0]["shift"]
    stages = ", ".join(str(s) for s in sh["stages"])
    ax.set_title(title or (f"{domain}: {sh['level']} targets, stage {stages} swept"
                           if len(sh["stages"]) == 1 else
                           f"{domain}: {sh['level']} targets, stages {stages} each swept (mean)"))
    return fig


__all__ = ["METHOD_COLORS", "STAGES_LABEL", "curve_cells", "domain_matrices",
           "domain_matrix_figure", "embedding_figure", "embedding_points",
           "fewshot_curve_figure", "fewshot_points", "figure_bytes", "generalization_figure",
           "learning_curves_figure", "new_figure", "save_figure"]
