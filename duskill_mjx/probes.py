"""Linear probes and 2-D projections of skill embeddings (the paper's embedding figure).

The paper (Analysis, "Embedding Visualization") shows that domain-invariant embeddings
z_rho group by sub-task and domain-variant embeddings z_sigma group by domain. The
numbers behind such a picture here are linear-probe accuracies: a multinomial logistic
regression (full batch, L2, inputs standardized with the training split's statistics)
(Adam) predicts a window's sub-task and its omega class from z_rho and from z_sigma, and is
scored on held-out windows against the majority-class rate.

Labels of a window (:func:`window_labels`): the sub-task and omega of its *first*
step. A window is dropped when any of its steps has no active sub-task (-1: the episode's
stages are all over) or when its sub-task or omega changes inside it, i.e. it crosses a
stage boundary. The four stages of a task are distinct sub-tasks, so a change of
sub-task is exactly a change of stage; such a window's encoding mixes two skills and has
no single label.

Projections: :func:`pca_2d` (linear, exact) and :func:`tsne_2d` (exact-gradient t-SNE,
O(N^2) memory and time per step, jitted; for up to a few thousand points).
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from duskill_mjx.config import is_positive_int

OMEGA_CLASSES: tuple[float, ...] = (0.0, 2.0, 4.0, 6.0, 8.0)
"""The omegas of the paper's configurations (appendix tables); class i is OMEGA_CLASSES[i]."""
NUM_SUBTASKS = 4  # envs.tasks.SUBTASKS: puck, drawer, button, door
TSNE_MAX_POINTS = 5000  # (N, N) float32 matrices: 5000^2 * 4 B = 100 MB each
_PAD_ROWS = 128  # probe inputs are padded to a multiple of this (zero weight), so probes of
#   similar sizes share one compiled program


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
    outside (0, 1), l2 < 0, lr <= 0, or steps < 1.
    """

    test_fraction: float = 0.3  # ours: share of the groups (trajectories) held out
    l2: float = 1e-3  # ours: weight of 0.5 * ||W||^2 (biases unpenalized) on the mean CE
    # ours: full-batch Adam on the convex loss. It compiles in about a second where
    # optax's L-BFGS with its zoom line search takes several, and reaches the same loss
    # on standardized inputs.
    lr: float = 0.05
    steps: int = 1000

    def __post_init__(self):
        if not (isinstance(self.test_fraction, (int, float)) and 0.0 < self.test_fraction < 1.0):
            raise ValueError(f"ProbeConfig.test_fraction must be in (0, 1), got "
                             f"{self.test_fraction!r}")
        if not (isinstance(self.l2, (int, float)) and math.isfinite(self.l2) and self.l2 >= 0):
            raise ValueError(f"ProbeConfig.l2 must be a finite number >= 0, got {self.l2!r}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"ProbeConfig.lr must be a finite number > 0, got {self.lr!r}")
        if not is_positive_int(self.steps):
            raise ValueError(f"ProbeConfig.steps must be an int >= 1, got {self.steps!r}")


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
    """Random train/test split of n items; with ``groups``, whole groups go to one side.

    Overlapping windows of one trajectory are near copies of each other, so splitting by
    trajectory (groups = trajectory index) keeps the test set from holding neighbours of
    training windows.

    Args:
      key: PRNG key.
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
        units = np.arange(n)
    else:
        groups = np.asarray(groups)
        if groups.shape != (n,):
            raise ValueError(f"split_indices: groups must be ({n},), got {groups.shape}")
        units = np.unique(groups)
        if units.size < 2:
            raise ValueError(f"split_indices: need at least 2 groups, got {units.size}")
    perm = host_rng(key).permutation(units.size)
    n_test = int(min(max(round(test_fraction * units.size), 1), units.size - 1))
    test_units = units[perm[:n_test]]
    member = np.isin(np.arange(n) if groups is None else groups, test_units)
    return np.flatnonzero(~member), np.flatnonzero(member)


@partial(jax.jit, static_argnames=("num_classes", "steps"))
def fit_logistic(x: jax.Array, y: jax.Array, weight: jax.Array, *, num_classes: int,
                 l2: float, lr: float, steps: int) -> tuple[jax.Array, jax.Array]:
    """Multinomial logistic regression by full-batch Adam from zero weights, its matmuls in
    full float32 on every backend.

    Minimises sum_i w_i CE(softmax(x_i W + b), y_i) / sum_i w_i + 0.5 * l2 * ||W||^2
    (weights let callers pad rows with w = 0 to a common shape; a strongly convex
    problem for l2 > 0). Inputs should be standardized (see :func:`probe_accuracy`).

    Args:
      x: (N, D) float32 features.
      y: (N,) int32 labels in [0, num_classes).
      weight: (N,) float32 row weights (1 for data, 0 for padding).
      num_classes: C (static).
      l2: L2 weight on W.
      lr: Adam learning rate.
      steps: Adam steps (static).

    Returns:
      (W (D, C), b (C,)).
    """
    x = x.astype(jnp.float32)
    onehot = jax.nn.one_hot(y, num_classes)

    def loss(p):
        # full float32 (_dot), so that a GPU's TF32 does not move the probe off a CPU's fit
        logits = _dot(x, p["w"]) + p["b"]
        ce = -jnp.sum(weight * jnp.sum(onehot * jax.nn.log_softmax(logits), axis=-1))
        ce = ce / jnp.maximum(jnp.sum(weight), 1.0)
        return ce + 0.5 * l2 * jnp.sum(p["w"] ** 2)

    params = {"w": jnp.zeros((x.shape[1], num_classes)), "b": jnp.zeros((num_classes,))}
    opt = optax.adam(lr)

    def body(carry, _):
        p, state = carry
        updates, state = opt.update(jax.grad(loss)(p), state, p)
        return (optax.apply_updates(p, updates), state), None

    (params, _), _ = jax.lax.scan(body, (params, opt.init(params)), None, length=steps)
    return params["w"], params["b"]


def probe_accuracy(x, y, key: jax.Array, *, num_classes: Optional[int] = None,
                   groups: Optional[np.ndarray] = None,
                   config: ProbeConfig = ProbeConfig()) -> dict:
    """Train/test accuracy of a linear probe predicting ``y`` from ``x``.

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
      single class, where a probe says nothing), n_train, n_test, classes_present.

    Raises:
      ValueError: x not (N, D) with N >= 2, y not (N,), labels outside [0, C), or
        non-finite features.
    """
    x = np.asarray(x, np.float32)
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
    train, test = split_indices(key, x.shape[0], config.test_fraction, groups)
    present = int(np.unique(y).size)
    out = {"n_train": int(train.size), "n_test": int(test.size), "classes_present": present,
           "test_accuracy": None, "train_accuracy": None, "chance": None}
    if present < 2:
        return out
    mean = x[train].mean(0)
    std = x[train].std(0)
    z = (x - mean) / np.where(std < 1e-6, np.inf, std)  # constant dims -> 0
    rows = -(-train.size // _PAD_ROWS) * _PAD_ROWS
    pad = rows - train.size
    w, b = fit_logistic(np.pad(z[train], ((0, pad), (0, 0))),
                        np.pad(y[train].astype(np.int32), (0, pad)),
                        np.pad(np.ones(train.size, np.float32), (0, pad)),
                        num_classes=c, l2=float(config.l2), lr=float(config.lr),
                        steps=config.steps)
    pred = np.argmax(z @ np.asarray(w) + np.asarray(b), axis=-1)
    majority = np.bincount(y[train], minlength=c).argmax()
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
    """First two principal components of centred ``x``: (N, D) -> (N, 2) float32 (numpy,
    on the host: an SVD of a few thousand small rows needs no device).

    Sign fixed so each component's largest-magnitude loading is positive (deterministic
    across runs). D = 1 gives a zero second column.
    """
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"pca_2d: x must be (N, D) with N >= 2, got {x.shape}")
    xc = x - x.mean(0)
    _, _, vt = np.linalg.svd(xc, full_matrices=False)
    vt = vt[:2]
    sign = np.sign(vt[np.arange(vt.shape[0]), np.argmax(np.abs(vt), axis=1)])
    y = xc @ (vt * np.where(sign == 0, 1.0, sign)[:, None]).T
    return np.pad(y, ((0, 0), (0, 2 - y.shape[1]))).astype(np.float32)


def _conditional_p(d2: jax.Array, perplexity: float) -> jax.Array:
    """Row-wise Gaussian affinities p_{j|i} of perplexity ``perplexity`` by bisection.

    d2: (N, N) squared distances. Bisection on log(beta) over [-30, 30] for 64 steps;
    each row is shifted by its smallest off-diagonal distance (p is shift invariant),
    which keeps exp() in range.
    """
    n = d2.shape[0]
    off = ~jnp.eye(n, dtype=bool)
    d = d2 - jnp.min(jnp.where(off, d2, jnp.inf), axis=1, keepdims=True)
    d = jnp.where(off, d, 0.0)
    target = jnp.log(perplexity)

    def probs(log_beta):
        w = jnp.where(off, jnp.exp(-jnp.exp(log_beta)[:, None] * d), 0.0)
        s = jnp.sum(w, axis=1, keepdims=True)
        p = w / s
        entropy = jnp.log(s[:, 0]) + jnp.exp(log_beta) * jnp.sum(p * d, axis=1)
        return p, entropy

    def body(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        _, h = probs(mid)
        too_flat = h > target  # entropy falls as beta grows
        return jnp.where(too_flat, mid, lo), jnp.where(too_flat, hi, mid)

    lo, hi = jax.lax.fori_loop(0, 64, body, (jnp.full(n, -30.0), jnp.full(n, 30.0)))
    return probs(0.5 * (lo + hi))[0]


def _dot(a: jax.Array, b: jax.Array) -> jax.Array:
    """a @ b in full float32: a GPU runs a default-precision float32 matmul in TF32 (a
    10-bit mantissa), which moves t-SNE's layout away from a CPU's."""
    return jnp.dot(a, b, precision=jax.lax.Precision.HIGHEST)


def _sq_dists(a: jax.Array) -> jax.Array:
    """(N, D) -> (N, N) squared Euclidean distances, clamped at 0: |a|^2 + |b|^2 - 2 a.b
    cancels, and the map's distances used to go unclamped, so under TF32 some fell below
    -1 and the kernel 1 / (1 + d) blew up (points flung thousands of units out, or NaN, in
    every GPU figure before; benchmarks/results/cpu_checks/tsne_tf32/). Centred first,
    which leaves the distances as they are and shrinks the terms that cancel."""
    a = a - jnp.mean(a, axis=0)
    sq = jnp.sum(a ** 2, axis=1)
    return jnp.maximum(sq[:, None] + sq[None, :] - 2.0 * _dot(a, a.T), 0.0)


@partial(jax.jit, static_argnames=("steps", "exaggeration_steps"))
def _tsne(x, y0, perplexity, steps, exaggeration, exaggeration_steps, learning_rate):
    n = x.shape[0]
    p = _conditional_p(_sq_dists(x), perplexity)
    p = jnp.maximum((p + p.T) / (2.0 * n), 1e-12)
    off = ~jnp.eye(n, dtype=bool)

    def step(carry, t):
        y, update, gains = carry
        num = jnp.where(off, 1.0 / (1.0 + _sq_dists(y)), 0.0)
        q = jnp.maximum(num / jnp.sum(num), 1e-12)
        pe = jnp.where(t < exaggeration_steps, exaggeration, 1.0) * p
        w = (pe - q) * num
        grad = 4.0 * (jnp.sum(w, axis=1, keepdims=True) * y - _dot(w, y))  # exact KL gradient
        # Delta-bar-delta gains and momentum as in van der Maaten's reference code.
        same = jnp.sign(grad) == jnp.sign(update)
        gains = jnp.maximum(jnp.where(same, gains * 0.8, gains + 0.2), 0.01)
        momentum = jnp.where(t < exaggeration_steps, 0.5, 0.8)
        update = momentum * update - learning_rate * gains * grad
        y = y + update
        return (y - y.mean(0), update, gains), None

    (y, _, _), _ = jax.lax.scan(step, (y0, jnp.zeros_like(y0), jnp.ones_like(y0)),
                                jnp.arange(steps))
    return y


def tsne_2d(x, *, perplexity: float = 30.0, steps: int = 1000, exaggeration: float = 12.0,
            exaggeration_steps: int = 250, learning_rate: Optional[float] = None) -> np.ndarray:
    """Exact t-SNE (van der Maaten & Hinton 2008) to 2-D: (N, D) -> (N, 2) numpy, jitted.

    Exact affinities and gradient (no Barnes-Hut), so O(N^2) memory; N <= TSNE_MAX_POINTS.
    Deterministic: initialised from PCA scaled to std 1e-4 in its first component (as
    scikit-learn's init='pca'); early exaggeration for the first ``exaggeration_steps``
    steps; learning rate by default max(N / exaggeration / 4, 50) (scikit-learn's 'auto').
    Inputs are used as given (standardize them first if their scales differ).

    Raises:
      ValueError: x not (N, D) with 4 <= N <= TSNE_MAX_POINTS, non-finite x, perplexity
        not in [1, (N - 1) / 3], or steps < 1.
    """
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
    if not is_positive_int(steps):
        raise ValueError(f"tsne_2d: steps must be an int >= 1, got {steps!r}")
    y0 = pca_2d(x)
    y0 = y0 / max(float(np.std(y0[:, 0])), 1e-12) * 1e-4
    lr = max(n / exaggeration / 4.0, 50.0) if learning_rate is None else float(learning_rate)
    return np.asarray(_tsne(x, y0, float(perplexity), steps, float(exaggeration),
                            int(exaggeration_steps), lr))


__all__ = ["NUM_SUBTASKS", "OMEGA_CLASSES", "ProbeConfig", "TSNE_MAX_POINTS", "fit_logistic",
           "host_rng",
           "omega_class", "pca_2d", "probe_accuracy", "probe_embeddings", "split_indices",
           "tsne_2d", "window_labels"]
