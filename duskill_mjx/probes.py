"""Linear probes and 2-D projections of skill embeddings (the paper's embedding figure),
through scikit-learn.

The paper (Analysis, "Embedding Visualization") shows that domain-invariant embeddings
z_rho group by sub-task and domain-variant embeddings z_sigma group by domain. The
numbers behind such a picture here are linear-probe accuracies: a multinomial logistic
regression (scikit-learn's ``LogisticRegression``, L-BFGS, L2, inputs standardized with
the training split's statistics) predicts a window's sub-task and its omega class from
z_rho and from z_sigma, and is scored on held-out windows (whole trajectories held out,
``GroupShuffleSplit``) against the majority-class rate.

Labels of a window (:func:`window_labels`): the sub-task and omega of its *first*
step. A window is dropped when any of its steps has no active sub-task (-1: the episode's
stages are all over) or when its sub-task or omega changes inside it, i.e. it crosses a
stage boundary. The four stages of a task are distinct sub-tasks, so a change of
sub-task is exactly a change of stage; such a window's encoding mixes two skills and has
no single label.

Projections: :func:`pca_2d` (``sklearn.decomposition.PCA``) and :func:`tsne_2d`
(``sklearn.manifold.TSNE``, Barnes-Hut, PCA init). Everything runs on the host CPU.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from duskill_mjx.config import is_positive_int

# scikit-learn is imported where it is used: its import takes about half a second, which
# every `duskill-mjx` command would otherwise pay at its start.

OMEGA_CLASSES: tuple[float, ...] = (0.0, 2.0, 4.0, 6.0, 8.0)
"""The omegas of the paper's configurations (appendix tables); class i is OMEGA_CLASSES[i]."""
NUM_SUBTASKS = 4  # envs.tasks.SUBTASKS: puck, drawer, button, door
TSNE_MAX_POINTS = 5000  # Barnes-Hut t-SNE of 5000 points takes a minute or two on 2 cores
TSNE_MIN_ITER = 250  # scikit-learn's least max_iter
# Below this many points t-SNE runs on one OpenMP thread: its threads' synchronisation then
# costs more than they share (150 points: 0.4 s on one thread, 1.5 to 3.3 s on two of a
# 2-core CPU); from 1,400 points on, 16 threads take 3 to 4.5 s where one takes 15 s.
TSNE_PARALLEL_POINTS = 1000


def host_rng(key: jax.Array) -> np.random.Generator:
    """A numpy Generator seeded by a JAX key (raw uint32 or typed): host-side draws of
    index sets cost no XLA compile."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return np.random.default_rng(np.asarray(key, np.uint32).ravel().tolist())


@dataclasses.dataclass(frozen=True)
class ProbeConfig:
    """Settings of the linear probes.

    Raises (from ``__post_init__``): ValueError naming the field, for test_fraction
    outside (0, 1), l2 < 0, or max_iter < 1.
    """

    test_fraction: float = 0.3  # ours: share of the groups (trajectories) held out
    # ours: weight of 0.5 * ||W||^2 (biases unpenalized) on the mean cross-entropy, i.e.
    # scikit-learn's C = 1 / (l2 * n_train); 0: no penalty
    l2: float = 1e-3
    max_iter: int = 1000  # L-BFGS iterations at most (it stops earlier once converged)

    def __post_init__(self):
        if not (isinstance(self.test_fraction, (int, float)) and 0.0 < self.test_fraction < 1.0):
            raise ValueError(f"ProbeConfig.test_fraction must be in (0, 1), got "
                             f"{self.test_fraction!r}")
        if not (isinstance(self.l2, (int, float)) and math.isfinite(self.l2) and self.l2 >= 0):
            raise ValueError(f"ProbeConfig.l2 must be a finite number >= 0, got {self.l2!r}")
        if not is_positive_int(self.max_iter):
            raise ValueError(f"ProbeConfig.max_iter must be an int >= 1, got {self.max_iter!r}")


# ----------------------------------------------------------------------------- labels


def omega_class(omega) -> np.ndarray:
    """Class index of each omega in :data:`OMEGA_CLASSES`: (...) float -> (...) int32.

    Raises:
      ValueError: an omega that is not (within 1e-4) one of 0, 2, 4, 6, 8.
    """
    om = np.asarray(omega, np.float64)
    levels = np.asarray(OMEGA_CLASSES)
    dist = np.abs(om[..., None] - levels)
    idx = np.argmin(dist, axis=-1)
    bad = np.min(dist, axis=-1) > 1e-4
    if np.any(bad):
        raise ValueError(f"omega_class: omega {float(om[bad].flat[0])!r} is not one of "
                         f"{OMEGA_CLASSES}")
    return idx.astype(np.int32)


def window_labels(subtask, omega) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-window labels of the first step and the windows that keep them.

    Args:
      subtask: (B, h) int, sub-task id of each step (-1: none active).
      omega: (B, h) float, omega of each step's active stage.

    Returns:
      (subtask_label (B,) int32, omega_label (B,) int32 class of OMEGA_CLASSES, keep (B,)
      bool). ``keep`` is False for a window with a step whose sub-task is -1 or whose
      sub-task or omega differs from the first step's (it crosses a stage boundary);
      labels of dropped windows are -1.

    Raises:
      ValueError: shapes that are not equal (B, h), or a kept window's omega not in
        OMEGA_CLASSES.
    """
    st = np.asarray(subtask)
    om = np.asarray(omega, np.float64)
    if st.ndim != 2 or st.shape != om.shape:
        raise ValueError(f"window_labels: subtask and omega must both be (B, h), got "
                         f"{st.shape} and {om.shape}")
    keep = (np.all(st >= 0, axis=1) & np.all(st == st[:, :1], axis=1)
            & np.all(om == om[:, :1], axis=1))
    sub_label = np.where(keep, st[:, 0], -1).astype(np.int32)
    om_label = np.full(st.shape[0], -1, np.int32)
    if np.any(keep):
        om_label[keep] = omega_class(om[keep, 0])
    return sub_label, om_label, keep


# ----------------------------------------------------------------------------- probes


def split_indices(key: jax.Array, n: int, test_fraction: float,
                  groups: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
    """Random train/test split of n items (scikit-learn's ``ShuffleSplit``); with
    ``groups``, whole groups go to one side (``GroupShuffleSplit``).

    Overlapping windows of one trajectory are near copies of each other, so splitting by
    trajectory (groups = trajectory index) keeps the test set from holding neighbours of
    training windows.

    Args:
      key: PRNG key (seeds the splitter).
      n: number of items (>= 2).
      test_fraction: in (0, 1); round(test_fraction * units) units (items or groups) go to
        the test side, at least 1 and at most units - 1.
      groups: optional (n,) int group id per item; needs >= 2 distinct groups.

    Returns:
      (train_idx, test_idx): sorted int64 index arrays partitioning range(n).
    """
    if n < 2:
        raise ValueError(f"split_indices: need at least 2 items, got n={n}")
    if groups is None:
        units = n
    else:
        groups = np.asarray(groups)
        if groups.shape != (n,):
            raise ValueError(f"split_indices: groups must be ({n},), got {groups.shape}")
        units = int(np.unique(groups).size)
        if units < 2:
            raise ValueError(f"split_indices: need at least 2 groups, got {units}")
    from sklearn.model_selection import GroupShuffleSplit, ShuffleSplit

    n_test = int(min(max(round(test_fraction * units), 1), units - 1))
    seed = int(host_rng(key).integers(2 ** 31))
    splitter = (ShuffleSplit if groups is None else GroupShuffleSplit)(
        n_splits=1, test_size=n_test, random_state=seed)
    train, test = next(splitter.split(np.zeros((n, 1)), groups=groups))
    return np.sort(train).astype(np.int64), np.sort(test).astype(np.int64)


def probe_accuracy(x, y, key: jax.Array, *, num_classes: Optional[int] = None,
                   groups: Optional[np.ndarray] = None,
                   config: ProbeConfig = ProbeConfig()) -> dict:
    """Train/test accuracy of a linear probe (multinomial ``LogisticRegression``)
    predicting ``y`` from ``x``.

    Features are standardized with the training split's mean and std (dims with std
    < 1e-6 become 0). ``chance`` is the test accuracy of always predicting the training
    split's most frequent class.

    Args:
      x: (N, D) features.
      y: (N,) int labels in [0, num_classes).
      key: PRNG key of the split.
      num_classes: C; default max(y) + 1.
      groups: optional (N,) group per item for a grouped split (see :func:`split_indices`).
      config: ProbeConfig.

    Returns:
      dict: test_accuracy, train_accuracy, chance (floats; None when the data hold a
      single class, where a probe says nothing), n_train, n_test, classes_present,
      iterations (L-BFGS iterations; None without a fit).

    Raises:
      ValueError: x not (N, D) with N >= 2, y not (N,), labels outside [0, C), or
        non-finite features.
    """
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.linear_model import LogisticRegression

    x = np.asarray(x, np.float64)
    y = np.asarray(y)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"probe_accuracy: x must be (N, D) with N >= 2, got {x.shape}")
    if y.shape != (x.shape[0],):
        raise ValueError(f"probe_accuracy: y must be ({x.shape[0]},), got {y.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("probe_accuracy: x has non-finite values")
    c = int(y.max()) + 1 if num_classes is None else int(num_classes)
    if y.min() < 0 or y.max() >= c:
        raise ValueError(f"probe_accuracy: labels must be in [0, {c}), got min {y.min()} "
                         f"max {y.max()}")
    y = y.astype(np.int64)
    train, test = split_indices(key, x.shape[0], config.test_fraction, groups)
    present = int(np.unique(y).size)
    out = {"n_train": int(train.size), "n_test": int(test.size), "classes_present": present,
           "test_accuracy": None, "train_accuracy": None, "chance": None, "iterations": None}
    if present < 2:
        return out
    majority = np.bincount(y[train], minlength=c).argmax()
    mean = x[train].mean(0)
    std = x[train].std(0)
    z = (x - mean) / np.where(std < 1e-6, np.inf, std)  # constant dims -> 0
    if np.unique(y[train]).size < 2:  # nothing to fit: the one class seen
        pred = np.full(y.shape, majority)
    else:
        model = LogisticRegression(C=1.0 / (config.l2 * train.size) if config.l2 > 0 else np.inf,
                                   max_iter=config.max_iter)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)  # reported as iterations
            model.fit(z[train], y[train])
        pred = model.predict(z)
        out["iterations"] = int(np.max(model.n_iter_))
    out.update(test_accuracy=float(np.mean(pred[test] == y[test])),
               train_accuracy=float(np.mean(pred[train] == y[train])),
               chance=float(np.mean(y[test] == majority)))
    return out


def probe_embeddings(z_rho, z_sigma, subtask, omega, key: jax.Array, *,
                     groups: Optional[np.ndarray] = None,
                     config: ProbeConfig = ProbeConfig()) -> dict:
    """Linear-probe accuracies of sub-task and omega from z_rho and from z_sigma.

    Args:
      z_rho: (B, Lr) embeddings (posterior means).
      z_sigma: (B, Ls) embeddings.
      subtask: (B, h) per-step sub-task ids of the windows, or (B,) window labels in
        [0, 4).
      omega: (B, h) per-step omegas, or (B,) window omegas, each one of OMEGA_CLASSES.
      key: PRNG key; both labels and both embeddings use the same split.
      groups: optional (B,) group id (trajectory) per window for a grouped split.
      config: ProbeConfig.

    With (B, h) inputs, windows are labelled and filtered by :func:`window_labels`.

    Returns:
      dict with ``subtask_from_z_rho``, ``subtask_from_z_sigma``, ``omega_from_z_rho``,
      ``omega_from_z_sigma`` (test accuracies; None for a single-class label),
      ``chance_subtask``, ``chance_omega`` (majority-class rates on the test split),
      ``windows`` (kept), ``dropped``, and ``details``: each probe's full
      :func:`probe_accuracy` dict.

    Raises:
      ValueError: mismatched shapes, sub-task labels outside [0, 4), omegas outside
        OMEGA_CLASSES, or fewer than 2 windows left.
    """
    z_rho, z_sigma = np.asarray(z_rho), np.asarray(z_sigma)
    subtask, omega = np.asarray(subtask), np.asarray(omega)
    b = z_rho.shape[0]
    if z_rho.ndim != 2 or z_sigma.ndim != 2 or z_sigma.shape[0] != b:
        raise ValueError(f"probe_embeddings: z_rho and z_sigma must be (B, L) with one B, got "
                         f"{z_rho.shape} and {z_sigma.shape}")
    if subtask.shape != omega.shape or subtask.shape[:1] != (b,) or subtask.ndim not in (1, 2):
        raise ValueError(f"probe_embeddings: subtask and omega must both be ({b},) or ({b}, h), "
                         f"got {subtask.shape} and {omega.shape}")
    if subtask.ndim == 2:
        sub_label, om_label, keep = window_labels(subtask, omega)
    else:
        if subtask.min() < 0 or subtask.max() >= NUM_SUBTASKS:
            raise ValueError(f"probe_embeddings: sub-task labels must be in [0, {NUM_SUBTASKS}),"
                             f" got min {subtask.min()} max {subtask.max()}")
        sub_label, om_label, keep = subtask.astype(np.int32), omega_class(omega), np.ones(b, bool)
    if keep.sum() < 2:
        raise ValueError(f"probe_embeddings: {int(keep.sum())} of {b} windows have a single "
                         "sub-task and omega; need at least 2")
    g = None if groups is None else np.asarray(groups)[keep]
    details = {}
    for label_name, labels, c in (("subtask", sub_label, NUM_SUBTASKS),
                                  ("omega", om_label, len(OMEGA_CLASSES))):
        for z_name, z in (("z_rho", z_rho), ("z_sigma", z_sigma)):
            details[f"{label_name}_from_{z_name}"] = probe_accuracy(
                z[keep], labels[keep], key, num_classes=c, groups=g, config=config)
    out = {name: d["test_accuracy"] for name, d in details.items()}
    out["chance_subtask"] = details["subtask_from_z_rho"]["chance"]
    out["chance_omega"] = details["omega_from_z_rho"]["chance"]
    out.update(windows=int(keep.sum()), dropped=int(b - keep.sum()), details=details)
    return out


# ----------------------------------------------------------------------------- projections


def pca_2d(x) -> np.ndarray:
    """First two principal components of ``x`` (``sklearn.decomposition.PCA``, exact
    SVD): (N, D) -> (N, 2) float32. Deterministic (scikit-learn fixes the signs); D = 1
    gives a zero second column.
    """
    from sklearn.decomposition import PCA

    x = np.asarray(x, np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"pca_2d: x must be (N, D) with N >= 2, got {x.shape}")
    y = PCA(n_components=min(2, x.shape[1]), svd_solver="full").fit_transform(x)
    return np.pad(y, ((0, 0), (0, 2 - y.shape[1]))).astype(np.float32)


def tsne_2d(x, *, perplexity: float = 30.0, max_iter: int = 1000,
            random_state: int = 0) -> np.ndarray:
    """t-SNE (van der Maaten & Hinton 2008) to 2-D with ``sklearn.manifold.TSNE``:
    (N, D) -> (N, 2) float32.

    Barnes-Hut gradient, initialised from PCA (std 1e-4), early exaggeration 12 for the
    first 250 iterations, learning rate max(N / 12 / 4, 50) ('auto'); deterministic for a
    given ``random_state``. Inputs are used as given (standardize them first if their
    scales differ). On every core from TSNE_PARALLEL_POINTS points, on one below.

    Raises:
      ValueError: x not (N, D) with 4 <= N <= TSNE_MAX_POINTS, non-finite x, perplexity
        not in [1, (N - 1) / 3], or max_iter < TSNE_MIN_ITER.
    """
    from sklearn.manifold import TSNE
    from threadpoolctl import threadpool_limits

    x = np.asarray(x, np.float32)
    if x.ndim != 2 or not 4 <= x.shape[0] <= TSNE_MAX_POINTS:
        raise ValueError(f"tsne_2d: x must be (N, D) with 4 <= N <= {TSNE_MAX_POINTS}, got "
                         f"{x.shape}")
    n = x.shape[0]
    if not np.all(np.isfinite(x)):
        raise ValueError("tsne_2d: x has non-finite values")
    if not 1.0 <= perplexity <= (n - 1) / 3:
        raise ValueError(f"tsne_2d: perplexity must be in [1, (N - 1) / 3 = {(n - 1) / 3:.1f}], "
                         f"got {perplexity!r}")
    if not (is_positive_int(max_iter) and max_iter >= TSNE_MIN_ITER):
        raise ValueError(f"tsne_2d: max_iter must be an int >= {TSNE_MIN_ITER}, got "
                         f"{max_iter!r}")
    tsne = TSNE(n_components=2, perplexity=float(perplexity), max_iter=max_iter, init="pca",
                learning_rate="auto", random_state=random_state)
    with threadpool_limits(limits=1 if n < TSNE_PARALLEL_POINTS else None, user_api="openmp"):
        return tsne.fit_transform(x).astype(np.float32)


__all__ = ["NUM_SUBTASKS", "OMEGA_CLASSES", "ProbeConfig", "TSNE_MAX_POINTS", "TSNE_MIN_ITER",
           "TSNE_PARALLEL_POINTS",
           "host_rng", "omega_class", "pca_2d", "probe_accuracy", "probe_embeddings",
           "split_indices", "tsne_2d", "window_labels"]
