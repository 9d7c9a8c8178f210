"""Embedding report of a pretrained DuSkill: the paper's embedding figure and probe numbers.

:func:`embedding_report` draws windows of a dataset without replacement, encodes them
with the posterior means of q_rho and q_sigma, projects each embedding to 2-D (exact
t-SNE by default, or PCA), draws ``embeddings.png`` (z_rho coloured by sub-task, z_sigma
by omega) and scores linear probes (:mod:`duskill_mjx.probes`) that predict sub-task and
omega from each embedding, with whole trajectories held out. It writes
``embeddings.png``, ``embeddings.json`` and ``embeddings.md`` atomically into
``out_dir`` and refuses to replace them unless asked.

:func:`load_pretrained` restores one seed's parameters from a ``duskill-mjx pretrain``
checkpoint; :func:`add_embeddings_parser` registers ``duskill-mjx embeddings``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from functools import partial
from typing import Any, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from duskill_base.files import write_bytes, write_text
from duskill_mjx import probes
from duskill_mjx.config import DuSkillConfig, is_positive_int
from duskill_mjx.data import DeviceDataset, window_counts
from duskill_mjx.duskill import make_duskill
from envs.tasks import SUBTASKS

OUTPUT_FILES = ("embeddings.png", "embeddings.json", "embeddings.md")
PROJECTIONS = ("tsne", "pca")
SUBTASK_NAMES = SUBTASKS  # ids 0..3
SUBTASK_COLORS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40))
OMEGA_COLORS = ((68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (222, 196, 16))
DOMAIN_NAMES = ("speed", "energy", "wind")  # envs.tasks.DOMAINS, ids 0..2


# ----------------------------------------------------------------------------- windows


def sample_windows(dataset: DeviceDataset, horizon: int, count: int, key: jax.Array):
    """``count`` distinct h-step windows drawn uniformly without replacement (all if fewer).

    Without replacement so that no window lands in both the probe's training and test
    sides (data.make_window_sampler draws with replacement, which suits training).

    Returns:
      (traj (M,) int, start (M,) int, obs (M, h, S), actions (M, h, A), omega (M, h),
      subtask (M, h)) with M = min(count, number of windows), ordered by (traj, start).

    Raises:
      ValueError: count < 1, or no trajectory has ``horizon`` valid steps.
    """
    if not is_positive_int(count):
        raise ValueError(f"sample_windows: count must be an int >= 1, got {count!r}")
    counts = window_counts(np.asarray(dataset.lengths), horizon)
    total = int(counts.sum())
    if total == 0:
        raise ValueError(f"sample_windows: no trajectory has horizon={horizon} valid steps")
    m = min(count, total)
    flat = np.sort(probes.host_rng(key).choice(total, m, replace=False))
    ends = np.cumsum(counts)
    traj = np.searchsorted(ends, flat, side="right")
    start = flat - (ends[traj] - counts[traj])
    return (traj, start) + _gather(dataset, jnp.asarray(traj, jnp.int32),
                                   jnp.asarray(start, jnp.int32), horizon)


@partial(jax.jit, static_argnums=3)
def _gather(dataset: DeviceDataset, traj, start, horizon: int):
    """(obs, actions, omega, subtask) of windows (traj, start), each (M, h, ...)."""
    rows, steps = traj[:, None], start[:, None] + jnp.arange(horizon)
    return (dataset.observations[rows, steps], dataset.actions[rows, steps],
            dataset.omega[rows, steps], dataset.subtask[rows, steps])


# ----------------------------------------------------------------------------- figure


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one bitmap size
        return ImageFont.load_default()


def _panel(xy: np.ndarray, labels: np.ndarray, names: Sequence[str],
           colors: Sequence[tuple], caption: str, size: int = 460):
    """One scatter panel: (size + margins) RGB PIL image of points ``xy`` coloured by label."""
    from PIL import Image, ImageDraw

    pad, cap_h, row_h = 12, 50, 20
    font = _font(13)
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    # Legend entries wrap onto as many rows as the panel's width needs.
    entries, rows, x = [], 0, pad
    for k, name in enumerate(names):
        n_k = int(np.sum(labels == k))
        if n_k == 0:
            continue
        text = f"{name} ({n_k})"
        width = 16 + int(measure.textlength(text, font=font)) + 16
        if x + width > size + pad and x > pad:
            rows, x = rows + 1, pad
        entries.append((k, text, x, rows))
        x += width
    legend_h = 10 + (rows + 1) * row_h
    img = Image.new("RGBA", (size + 2 * pad, cap_h + size + legend_h + pad), "white")
    draw = ImageDraw.Draw(img)
    draw.multiline_text((pad, 6), caption, fill=(0, 0, 0), font=_font(15), spacing=4)
    x0, y0 = pad, cap_h
    draw.rectangle([x0, y0, x0 + size, y0 + size], outline=(90, 90, 90))
    lo, hi = xy.min(0), xy.max(0)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    uv = 6 + (xy - lo) / span * (size - 12)  # 6 px inset keeps dots inside the frame
    layer = Image.new("RGBA", img.size, (0, 0, 0, 0))
    dots = ImageDraw.Draw(layer)
    r = 3 if len(xy) <= 1000 else 2
    # A fixed shuffle, so no class is always drawn on top of the others.
    for i in np.random.default_rng(0).permutation(len(xy)):
        u, v = x0 + uv[i, 0], y0 + size - uv[i, 1]
        dots.ellipse([u - r, v - r, u + r, v + r], fill=colors[labels[i]] + (170,))
    img = Image.alpha_composite(img, layer)
    draw = ImageDraw.Draw(img)
    for k, text, x, row in entries:
        y = y0 + size + 10 + row * row_h
        draw.rectangle([x, y + 2, x + 11, y + 13], fill=colors[k])
        draw.text((x + 16, y), text, fill=(0, 0, 0), font=font)
    return img.convert("RGB")


def draw_embedding_figure(xy_rho: np.ndarray, subtask: np.ndarray, xy_sigma: np.ndarray,
                          omega_class: np.ndarray, title: str, captions: Sequence[str] = ("", "")
                          ) -> np.ndarray:
    """Two panels side by side, z_rho by sub-task and z_sigma by omega, under a title.

    Args:
      xy_rho, xy_sigma: (M, 2) projected embeddings.
      subtask: (M,) int in [0, 4); omega_class: (M,) int in [0, 5) (probes.OMEGA_CLASSES).
      title: top line; captions: one extra line per panel (e.g. probe accuracies).

    Returns:
      (H, W, 3) uint8 image.
    """
    from PIL import Image, ImageDraw

    left = _panel(np.asarray(xy_rho), np.asarray(subtask), SUBTASK_NAMES, SUBTASK_COLORS,
                  "z_rho (domain-invariant), by sub-task" + (f"\n{captions[0]}" if captions[0]
                                                              else ""))
    right = _panel(np.asarray(xy_sigma), np.asarray(omega_class),
                   [f"omega {o:g}" for o in probes.OMEGA_CLASSES], OMEGA_COLORS,
                   "z_sigma (domain-variant), by omega" + (f"\n{captions[1]}" if captions[1]
                                                           else ""))
    top = 36
    img = Image.new("RGB", (left.width + right.width, top + max(left.height, right.height)),
                    "white")
    img.paste(left, (0, top))
    img.paste(right, (left.width, top))
    ImageDraw.Draw(img).text((12, 8), title, fill=(0, 0, 0), font=_font(18))
    return np.asarray(img)


# ----------------------------------------------------------------------------- report


def _atomic_write_png(path: str, image: np.ndarray) -> None:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    write_bytes(path, buf.getvalue())


def _fmt(v: Optional[float]) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def _project(z: np.ndarray, projection: str) -> np.ndarray:
    if projection == "pca" or z.shape[0] < 4:
        return probes.pca_2d(z)
    perplexity = min(30.0, (z.shape[0] - 1) / 3)
    return probes.tsne_2d(z, perplexity=max(perplexity, 1.0))


def _markdown(report: dict) -> str:
    p = report["probes"]
    rows = [
        f"# Embeddings: {report['title']}" if report["title"] else "# Embeddings",
        "",
        f"{report['windows']} windows of h = {report['horizon']} steps "
        f"({report['windows_drawn']} drawn without replacement, {report['dropped']} dropped "
        "for having no active sub-task or crossing a stage boundary), encoded with the "
        "posterior means of q_rho and q_sigma. Linear probe: multinomial logistic "
        f"regression (L2 {report['probe_config']['l2']:g}, standardized inputs, "
        f"{report['probe_config']['steps']} full-batch Adam steps) on "
        f"{p['details']['subtask_from_z_rho']['n_train']} training windows, scored on "
        f"{p['details']['subtask_from_z_rho']['n_test']} windows of held-out trajectories "
        f"({report['probe_config']['test_fraction']:.0%} of the trajectories). Chance is "
        "the test rate of the training split's most frequent class; n/a marks a label with a "
        "single class in the data.",
        "",
        "| label | from z_rho | from z_sigma | chance |",
        "|---|---:|---:|---:|",
        f"| sub-task (4 classes) | {_fmt(p['subtask_from_z_rho'])} | "
        f"{_fmt(p['subtask_from_z_sigma'])} | {_fmt(p['chance_subtask'])} |",
        f"| omega (5 classes) | {_fmt(p['omega_from_z_rho'])} | "
        f"{_fmt(p['omega_from_z_sigma'])} | {_fmt(p['chance_omega'])} |",
    ]
    if "domain_from_z_rho" in p:
        rows.append(f"| domain type | {_fmt(p['domain_from_z_rho'])} | "
                    f"{_fmt(p['domain_from_z_sigma'])} | {_fmt(p['chance_domain'])} |")
    rows += [
        "",
        "z_sigma is computed from z_rho and the window's omegas, so omega from z_sigma is "
        "expected to be high; sub-task from z_rho high and omega from z_rho near chance "
        "is what disentanglement predicts.",
        "",
        f"Figure `embeddings.png`: {report['projection_name']} of each embedding; left "
        "z_rho coloured by sub-task, right z_sigma coloured by omega.",
        "",
    ]
    return "\n".join(rows)


def embedding_report(model_config: DuSkillConfig, params: Any, dataset: DeviceDataset,
                     out_dir: str, *, key: jax.Array, windows: int = 2000, title: str = "",
                     projection: str = "tsne", overwrite: bool = False,
                     probe_config: probes.ProbeConfig = probes.ProbeConfig(),
                     traj_domain: Optional[np.ndarray] = None,
                     extra: Optional[dict] = None) -> dict:
    """Figure and probe numbers of one model's embeddings on ``dataset``.

    Args:
      model_config: the model's DuSkillConfig.
      params: one seed's params (the dict of the six modules, no seed axis).
      dataset: DeviceDataset (N trajectories); several domains may be concatenated
        (experts.dataset_format.concat_trajectories), then pass ``traj_domain``.
      out_dir: folder of embeddings.png / .json / .md (created).
      key: PRNG key (window draw, encoder noise is not used: posterior means).
      windows: windows to draw (without replacement; fewer if the data hold fewer).
      title: figure title and report heading.
      projection: 'tsne' (exact, <= probes.TSNE_MAX_POINTS windows) or 'pca'.
      overwrite: replace existing output files.
      probe_config: probes.ProbeConfig.
      traj_domain: optional (N,) domain id per trajectory; with >= 2 domains the report
        adds probes of the domain type.
      extra: optional JSON-able dict stored under "source" (checkpoint, step, data, ...).

    Returns:
      The report dict written to embeddings.json (probe accuracies under "probes").

    Raises:
      FileExistsError: an output file exists and ``overwrite`` is False (checked first).
      ValueError: unknown projection, windows < 1 or too many for t-SNE, fewer than 2
        usable windows, params that do not fit ``model_config``.
    """
    if projection not in PROJECTIONS:
        raise ValueError(f"embedding_report: projection must be one of {PROJECTIONS}, got "
                         f"{projection!r}")
    if not is_positive_int(windows):
        raise ValueError(f"embedding_report: windows must be an int >= 1, got {windows!r}")
    if projection == "tsne" and windows > probes.TSNE_MAX_POINTS:
        raise ValueError(f"embedding_report: windows={windows} is above t-SNE's limit "
                         f"{probes.TSNE_MAX_POINTS}; draw fewer or use projection='pca'")
    paths = {name: os.path.join(out_dir, name) for name in OUTPUT_FILES}
    existing = [p for p in paths.values() if os.path.exists(p)]
    if existing and not overwrite:
        raise FileExistsError(f"{existing[0]} exists; pass overwrite=True (CLI: --overwrite) "
                              "to replace it")
    obs_size, act_size = dataset.observations.shape[-1], dataset.actions.shape[-1]
    if (obs_size, act_size) != (model_config.obs_size, model_config.action_size):
        raise ValueError(f"embedding_report: dataset sizes (obs {obs_size}, action {act_size}) "
                         f"do not match the model ({model_config.obs_size}, "
                         f"{model_config.action_size})")

    model = make_duskill(model_config)
    want = jax.tree.map(lambda l: tuple(l.shape),
                        jax.eval_shape(model.init, jax.random.PRNGKey(0)))
    try:
        got = jax.tree.map(lambda l: tuple(np.shape(l)), params)
    except Exception:  # not a pytree of arrays at all
        got = None
    if got != want:
        raise ValueError("embedding_report: params do not fit model_config (pass one seed's "
                         "params, e.g. jax.tree.map(lambda x: x[i], state.params))")
    k_draw, k_probe, k_enc = jax.random.split(key, 3)
    h = model_config.horizon
    traj, start, obs, actions, omega, subtask = sample_windows(dataset, h, windows, k_draw)
    enc = jax.jit(model.encode)(params, obs, actions, omega, k_enc)
    z_rho, z_sigma = np.asarray(enc.q_rho.mean), np.asarray(enc.q_sigma.mean)
    if not (np.all(np.isfinite(z_rho)) and np.all(np.isfinite(z_sigma))):
        raise ValueError("embedding_report: the encoder gave non-finite embeddings")

    sub_label, om_label, keep = probes.window_labels(np.asarray(subtask), np.asarray(omega))
    result = probes.probe_embeddings(z_rho, z_sigma, np.asarray(subtask), np.asarray(omega),
                                     k_probe, groups=traj, config=probe_config)
    if traj_domain is not None:
        dom = np.asarray(traj_domain)
        if dom.shape != (dataset.lengths.shape[0],):
            raise ValueError(f"embedding_report: traj_domain must be "
                             f"({dataset.lengths.shape[0]},), got {dom.shape}")
        if np.unique(dom).size >= 2:
            labels = dom[traj][keep].astype(np.int32)
            for z_name, z in (("z_rho", z_rho), ("z_sigma", z_sigma)):
                d = probes.probe_accuracy(z[keep], labels, k_probe, num_classes=len(DOMAIN_NAMES),
                                          groups=traj[keep], config=probe_config)
                result["details"][f"domain_from_{z_name}"] = d
                result[f"domain_from_{z_name}"] = d["test_accuracy"]
            result["chance_domain"] = result["details"]["domain_from_z_rho"]["chance"]

    zr, zs = z_rho[keep], z_sigma[keep]
    xy_rho, xy_sigma = _project(zr, projection), _project(zs, projection)
    if projection == "tsne" and zr.shape[0] >= 4:
        projection_name = (f"exact t-SNE (perplexity {max(min(30.0, (zr.shape[0] - 1) / 3), 1.0):g}"
                           ", PCA init)")
    else:
        projection_name = "PCA (first two components)"
    captions = (f"probe: sub-task {_fmt(result['subtask_from_z_rho'])}, omega "
                f"{_fmt(result['omega_from_z_rho'])}",
                f"probe: sub-task {_fmt(result['subtask_from_z_sigma'])}, omega "
                f"{_fmt(result['omega_from_z_sigma'])}")
    image = draw_embedding_figure(xy_rho, sub_label[keep], xy_sigma, om_label[keep],
                                  title or "DuSkill embeddings", captions)

    report = {
        "title": title,
        "projection": projection,
        "projection_name": projection_name,
        "horizon": h,
        "windows_requested": windows,
        "windows_drawn": int(traj.size),
        "windows": result["windows"],
        "dropped": result["dropped"],
        "trajectories": int(np.unique(traj).size),
        "subtask_counts": {n: int(np.sum(sub_label[keep] == i))
                           for i, n in enumerate(SUBTASK_NAMES)},
        "omega_counts": {f"{o:g}": int(np.sum(om_label[keep] == i))
                         for i, o in enumerate(probes.OMEGA_CLASSES)},
        "probes": result,
        "probe_config": dataclasses.asdict(probe_config),
        "model": dataclasses.asdict(model_config),
        "source": dict(extra or {}),
    }
    os.makedirs(out_dir, exist_ok=True)
    _atomic_write_png(paths["embeddings.png"], image)
    write_text(paths["embeddings.json"], json.dumps(report, indent=1, default=str) + "\n")
    write_text(paths["embeddings.md"], _markdown(report))
    return report


# ----------------------------------------------------------------------------- checkpoints


def load_pretrained(checkpoint_dir: str, *, step: Optional[int] = None,
                    seed_index: int = 0) -> tuple[DuSkillConfig, Any, dict]:
    """One run's DuSkill params from a train.pretrain checkpoint (see
    :func:`train.pretrain.load_pretrained`, which restores it).

    ``seed_index`` indexes the params' leading axis: the run's seeds (seed, seed + 1, ...)
    and, for a checkpoint of several datasets, dataset-major (run r = dataset
    r // seeds, seed + r % seeds).

    Returns:
      (model_config, params (no leading axis), info: {"checkpoint", "step", "seed_index",
      "seed", "dataset_index", "runs", "method"}).

    Raises:
      FileNotFoundError: no checkpoint in the folder or no such step.
      ValueError: a method other than DuSkill, or seed_index outside [0, runs).
    """
    from train.pretrain import load_pretrained as load_run

    method, all_params, meta = load_run(checkpoint_dir, step)
    folder = meta["checkpoint"]
    if not isinstance(method.config, DuSkillConfig) or method.name != "DuSkill":
        raise ValueError(f"checkpoint in {folder} is of method {method.name!r}; the embedding "
                         "report needs a DuSkill checkpoint")
    runs = int(jax.tree.leaves(all_params)[0].shape[0])
    if isinstance(seed_index, bool) or not isinstance(seed_index, int) or not (
            0 <= seed_index < runs):
        raise ValueError(f"seed_index must be in [0, {runs}) for this checkpoint of {runs} "
                         f"run(s), got {seed_index!r}")
    params = jax.tree.map(lambda x: x[seed_index], all_params)
    seeds = int(meta["pretrain"].get("seeds", runs))
    info = {"checkpoint": folder, "step": int(meta["checkpoint_step"]),
            "seed_index": int(seed_index),
            "seed": int(meta["pretrain"].get("seed", 0)) + int(seed_index) % seeds,
            "dataset_index": int(seed_index) // seeds, "runs": runs, "method": method.name}
    return method.config, params, info


# ----------------------------------------------------------------------------- CLI


def cmd_embeddings(args) -> int:
    """``duskill-mjx embeddings``: see :func:`add_embeddings_parser`."""
    for name in OUTPUT_FILES:
        path = os.path.join(args.out, name)
        if os.path.exists(path) and not args.overwrite:
            raise SystemExit(f"error: {path} exists; pass --overwrite to replace it")
    if args.windows < 1:
        raise SystemExit(f"error: --windows must be >= 1, got {args.windows}")
    from duskill_base.xla import enable_compilation_cache

    enable_compilation_cache()
    from duskill_mjx.data import to_device
    from experts.dataset_format import concat_trajectories
    from experts.manifest import load_dataset

    try:
        parts = [load_dataset(args.data, d, args.level, "train") for d in args.domain]
        traj = concat_trajectories(parts)
        dataset = to_device(traj)
        model_config, params, info = load_pretrained(args.checkpoint, step=args.step,
                                                     seed_index=args.seed_index)
        title = (f"DuSkill, {'+'.join(args.domain)} / {args.level}, seed {info['seed']}, "
                 f"step {info['step']}")
        print(f"{traj.num_trajectories} trajectories of {'+'.join(args.domain)}/{args.level}; "
              f"checkpoint {info['checkpoint']} step {info['step']} seed index "
              f"{info['seed_index']}; {args.windows} windows, {args.projection}", flush=True)
        report = embedding_report(
            model_config, params, dataset, args.out, key=jax.random.PRNGKey(args.seed),
            windows=args.windows, title=title, projection=args.projection,
            overwrite=args.overwrite, traj_domain=np.asarray(traj.domain),
            extra={**info, "data": os.path.abspath(args.data), "domains": list(args.domain),
                   "level": args.level, "split": "train", "seed": args.seed})
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        raise SystemExit(f"error: {e}") from None
    p = report["probes"]
    print(f"linear probe test accuracy (chance): sub-task from z_rho "
          f"{_fmt(p['subtask_from_z_rho'])}, from z_sigma {_fmt(p['subtask_from_z_sigma'])} "
          f"({_fmt(p['chance_subtask'])}); omega from z_rho {_fmt(p['omega_from_z_rho'])}, "
          f"from z_sigma {_fmt(p['omega_from_z_sigma'])} ({_fmt(p['chance_omega'])})")
    print(f"wrote {', '.join(os.path.join(args.out, n) for n in OUTPUT_FILES)}")
    return 0


def add_embeddings_parser(subparsers) -> argparse.ArgumentParser:
    """Registers ``embeddings`` on an argparse ``subparsers`` object; returns its parser."""
    from envs.tasks import DOMAINS
    from experts.suite import LEVELS

    e = subparsers.add_parser(
        "embeddings", help="embedding figure and linear probes of a pretrained DuSkill",
        description="Encodes windows of DATA/{domain}/{level}/train.npz with a pretrained "
        "DuSkill (posterior means), draws OUT/embeddings.png (z_rho by sub-task, z_sigma by "
        "omega; exact t-SNE or PCA) and writes linear-probe accuracies of sub-task and omega "
        "from each embedding to OUT/embeddings.json and OUT/embeddings.md. Several --domain "
        "values are concatenated and add a domain-type probe.")
    e.add_argument("--checkpoint", required=True,
                   help="a `duskill-mjx pretrain` run folder (or its checkpoints folder)")
    e.add_argument("--data", required=True, help="dataset folder (from `duskill-mjx datasets`)")
    e.add_argument("--domain", nargs="+", default=["speed"], choices=list(DOMAINS),
                   help="domain(s) of the windows (default %(default)s)")
    e.add_argument("--level", default="source", choices=list(LEVELS))
    e.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    e.add_argument("--seed-index", type=int, default=0,
                   help="which of the run's vmapped seeds (default %(default)s)")
    e.add_argument("--windows", type=int, default=2000, help="windows drawn (default 2000)")
    e.add_argument("--projection", default="tsne", choices=list(PROJECTIONS),
                   help="2-D projection of the figure (default %(default)s)")
    e.add_argument("--seed", type=int, default=0, help="PRNG seed of the window draw and split")
    e.add_argument("--out", default="out/embeddings", help="output folder (default %(default)s)")
    e.add_argument("--overwrite", action="store_true", help="replace existing output files")
    e.set_defaults(func=cmd_embeddings)
    return e


__all__ = ["OUTPUT_FILES", "PROJECTIONS", "add_embeddings_parser", "cmd_embeddings",
           "draw_embedding_figure", "embedding_report", "load_pretrained", "sample_windows"]
