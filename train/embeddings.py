"""Embedding report of a pretrained DuSkill: the paper's embedding figure and probe numbers.

:func:`embedding_report` draws windows of a dataset without replacement, encodes them
with the posterior means of q_rho and q_sigma, projects each embedding to 2-D
(scikit-learn's t-SNE by default, or PCA), draws ``embeddings.png`` and ``.pdf`` (z_rho
coloured by sub-task, z_sigma by omega; :func:`train.plots.embedding_figure`, from the
points kept in the record) and scores linear probes
(:mod:`duskill_mjx.probes`) that predict sub-task and omega from each embedding, with
whole trajectories held out. It writes ``embeddings.png``, ``.pdf``, ``.json`` and
``.md`` atomically into ``out_dir`` and refuses to replace them unless asked.

:func:`load_pretrained` restores one seed's parameters from a ``duskill-mjx pretrain``
checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import os
from functools import partial
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from duskill_base.distributed import on_main
from duskill_base.files import write_text
from duskill_mjx import probes
from duskill_mjx.config import DuSkillConfig, is_positive_int
from duskill_mjx.data import DeviceDataset, window_counts
from duskill_mjx.duskill import make_duskill
from envs.tasks import SUBTASKS
from train.plots import embedding_figure, embedding_points, save_figure
from train.pretrain import load_pretrained as load_checkpoint

OUTPUT_FILES = ("embeddings.png", "embeddings.pdf", "embeddings.json", "embeddings.md")
PROJECTIONS = ("tsne", "pca")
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


# ----------------------------------------------------------------------------- report


def fmt_score(v: Optional[float]) -> str:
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
        f"regression (scikit-learn, L-BFGS; L2 {report['probe_config']['l2']:g} on the mean "
        "cross-entropy, standardized inputs) on "
        f"{p['details']['subtask_from_z_rho']['n_train']} training windows, scored on "
        f"{p['details']['subtask_from_z_rho']['n_test']} windows of held-out trajectories "
        f"({report['probe_config']['test_fraction']:.0%} of the trajectories). Chance is "
        "the test rate of the training split's most frequent class; n/a marks a label with a "
        "single class in the data.",
        "",
        "| label | from z_rho | from z_sigma | chance |",
        "|---|---:|---:|---:|",
        f"| sub-task (4 classes) | {fmt_score(p['subtask_from_z_rho'])} | "
        f"{fmt_score(p['subtask_from_z_sigma'])} | {fmt_score(p['chance_subtask'])} |",
        f"| omega (5 classes) | {fmt_score(p['omega_from_z_rho'])} | "
        f"{fmt_score(p['omega_from_z_sigma'])} | {fmt_score(p['chance_omega'])} |",
    ]
    if "domain_from_z_rho" in p:
        rows.append(f"| domain type | {fmt_score(p['domain_from_z_rho'])} | "
                    f"{fmt_score(p['domain_from_z_sigma'])} | {fmt_score(p['chance_domain'])} |")
    rows += [
        "",
        "z_sigma is computed from z_rho and the window's omegas, so omega from z_sigma is "
        "expected to be high; sub-task from z_rho high and omega from z_rho near chance "
        "is what disentanglement predicts.",
        "",
        f"Figure `embeddings.png` (`.pdf`): {report['projection_name']} of each embedding; left "
        "z_rho coloured by sub-task, right z_sigma coloured by omega.",
        "",
    ]
    return "\n".join(rows)


def embedding_report(model_config: DuSkillConfig, params: Any, dataset: DeviceDataset,
                     out_dir: str, *, key: jax.Array, windows: int = 2000, title: str = "",
                     projection: str = "tsne", overwrite: bool = False,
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
      projection: 'tsne' (<= probes.TSNE_MAX_POINTS windows) or 'pca'.
      overwrite: replace existing output files.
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
    probe_config = probes.ProbeConfig()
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
        projection_name = (f"t-SNE (perplexity {max(min(30.0, (zr.shape[0] - 1) / 3), 1.0):g}"
                           ", PCA init, scikit-learn)")
    else:
        projection_name = "PCA (first two components)"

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
                           for i, n in enumerate(SUBTASKS)},
        "omega_counts": {f"{o:g}": int(np.sum(om_label[keep] == i))
                         for i, o in enumerate(probes.OMEGA_CLASSES)},
        "probes": result,
        "probe_config": dataclasses.asdict(probe_config),
        "model": dataclasses.asdict(model_config),
        "source": dict(extra or {}),
        "points": embedding_points(xy_rho, xy_sigma, sub_label[keep], om_label[keep],
                                   None if traj_domain is None
                                   else np.asarray(traj_domain)[traj][keep]),
    }
    def write():  # process 0 alone writes (every process computed the same report)
        os.makedirs(out_dir, exist_ok=True)
        save_figure(embedding_figure(report), paths["embeddings.png"])
        write_text(paths["embeddings.json"], json.dumps(report, indent=1, default=str) + "\n")
        write_text(paths["embeddings.md"], _markdown(report))

    on_main(f"embeddings {out_dir}", write)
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
    method, all_params, meta = load_checkpoint(checkpoint_dir, step)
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


__all__ = ["OUTPUT_FILES", "PROJECTIONS", "embedding_report", "fmt_score", "load_pretrained",
           "sample_windows"]
