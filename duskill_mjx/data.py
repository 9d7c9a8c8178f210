"""Expert datasets on the device and a jittable sampler of skill windows.

A *skill window* is h consecutive steps of one episode: states s_t..s_{t+h-1} with
the actions, omegas and sub-tasks of those steps. Windows never cross an episode's
end, and every valid window of the dataset is equally likely.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from experts.dataset_format import Trajectories

# States of a window's own episode drawn with it (Window.episode_obs): FIST's distance
# model takes them as hard negatives. Methods that do not read them pay nothing (jit drops
# unused gathers).
EPISODE_STATES = 8


@struct.dataclass
class DeviceDataset:
    """Padded trajectories as jax arrays (N trajectories, T padded steps).

    Attributes:
      observations: (N, T+1, 80) float32, obs_0..obs_T.
      actions: (N, T, 4) float32.
      valid: (N, T) bool, prefix mask of the episode's steps.
      omega: (N, T) float32, omega of the active stage.
      subtask: (N, T) int32, sub-task id of the active stage, -1 when none.
      stage: (N, T) int32, active stage 0..3, 4 once all are done.
      lengths: (N,) int32, valid steps per trajectory.
    """

    observations: jax.Array
    actions: jax.Array
    valid: jax.Array
    omega: jax.Array
    subtask: jax.Array
    stage: jax.Array
    lengths: jax.Array


@struct.dataclass
class Window:
    """A batch of B skill windows of h steps.

    Attributes:
      obs: (B, h, 80) float32, states s_t..s_{t+h-1}.
      actions: (B, h, 4) float32, actions a_t..a_{t+h-1}.
      omega: (B, h) float32, omega of the active stage at each step.
      subtask: (B, h) int32, sub-task id of the active stage (-1 when none).
      next_obs: (B, 80) float32, the state s_{t+h} after the window (FIST's target state;
        obs_T exists for every episode, so it is always valid).
      traj: (B,) int32, trajectory index into the dataset.
      start: (B,) int32, first step t of the window.
      episode_obs: (B, EPISODE_STATES, 80) float32, states of the window's own episode at
        steps ``episode_step``, drawn uniformly in [0, length] independently of the window
        (so some fall inside it); None in hand-built windows.
      episode_step: (B, EPISODE_STATES) int32, their steps.
    """

    obs: jax.Array
    actions: jax.Array
    omega: jax.Array
    subtask: jax.Array
    next_obs: jax.Array
    traj: jax.Array
    start: jax.Array
    episode_obs: jax.Array = None
    episode_step: jax.Array = None


# DeviceDataset's fields and their device dtypes: to_device and device_dataset_spec both
# read this, so that a spec always matches what to_device gives.
_DEVICE_DTYPES = dict(observations=jnp.float32, actions=jnp.float32, valid=jnp.bool_,
                      omega=jnp.float32, subtask=jnp.int32, stage=jnp.int32,
                      lengths=jnp.int32)


def to_device(traj: Trajectories) -> DeviceDataset:
    """Validates ``traj`` and puts the fields the models use on the default device.

    Sub-task and stage ids are widened from int8 to int32.
    """
    traj.validate()
    return DeviceDataset(**{f: jnp.asarray(getattr(traj, f), dtype)
                            for f, dtype in _DEVICE_DTYPES.items()})


def device_dataset_spec(traj: Trajectories) -> DeviceDataset:
    """The shapes and dtypes of ``to_device(traj)`` as ``jax.ShapeDtypeStruct`` leaves,
    without copying anything (for ``jax.eval_shape`` of what reads the dataset)."""
    return DeviceDataset(**{f: jax.ShapeDtypeStruct(np.shape(getattr(traj, f)), dtype)
                            for f, dtype in _DEVICE_DTYPES.items()})


def window_counts(lengths: np.ndarray, horizon: int) -> np.ndarray:
    """(N,) int64 number of h-step windows inside each episode: max(length - h + 1, 0)."""
    return np.maximum(np.asarray(lengths, np.int64) - horizon + 1, 0)


def make_window_sampler(dataset: DeviceDataset, horizon: int, batch_size: int
                        ) -> Callable[[jax.Array], Window]:
    """A pure, jittable ``sample(key) -> Window`` of ``batch_size`` windows of ``horizon`` steps.

    Every window of the dataset is equally likely (trajectory i, with max(lengths_i - h + 1,
    0) windows, is drawn in proportion to that count, its start uniformly in
    [0, lengths_i - h]) and none crosses an episode's end.

    Raises:
      ValueError: horizon < 1, batch_size < 1, or no trajectory has at least ``horizon``
        valid steps.
    """
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ValueError(f"make_window_sampler: horizon must be an int >= 1, got {horizon!r}")
    if (isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer))
            or batch_size < 1):
        raise ValueError(f"make_window_sampler: batch_size must be an int >= 1, got "
                         f"{batch_size!r}")
    horizon, batch_size = int(horizon), int(batch_size)
    lengths = np.asarray(dataset.lengths)
    counts = window_counts(lengths, horizon)
    if counts.sum() == 0:
        longest = int(lengths.max()) if lengths.size else 0
        raise ValueError(f"make_window_sampler: no trajectory has at least horizon={horizon} "
                         f"valid steps (N={lengths.size}, longest episode {longest} steps)")
    offsets = _window_offsets(counts)

    def sample(key: jax.Array) -> Window:
        return _gather_windows(dataset, offsets, key, horizon, batch_size)

    return sample


def _window_offsets(counts: np.ndarray) -> jax.Array:
    """(..., N + 1) int32: the index of each trajectory's first window among all the
    dataset's windows (an exclusive cumulative sum of ``counts`` (..., N) along its last
    axis), then the total."""
    total = np.cumsum(counts, axis=-1)
    if total.size and total.max() >= 2 ** 31:
        raise ValueError(f"a dataset has {int(total.max())} windows, more than int32 indexes")
    zero = np.zeros(counts.shape[:-1] + (1,), total.dtype)
    return jnp.asarray(np.concatenate([zero, total], axis=-1), jnp.int32)


def _gather_windows(dataset: DeviceDataset, offsets, key, horizon: int, batch_size: int,
                    index=None) -> Window:
    """``batch_size`` uniform windows of one dataset (``offsets``: (N + 1,), see
    :func:`_window_offsets`).

    Each window is one uniform draw among all the dataset's windows, then located in its
    trajectory. Trajectories without windows (short ones, and the padding of a
    :class:`DatasetStack`) take no draws, so a dataset gives the same windows for a key
    whatever it is stacked with: a vmapped run trains as it would alone.

    With ``index``, ``dataset``'s leaves carry a leading dataset axis and the windows come
    from dataset ``index``; indexing all axes at once keeps a vmapped sampler from copying
    whole datasets per run.
    """
    # The episode states draw from their own key, so the other fields are what they were
    # for a key before those states existed.
    flat = jax.random.randint(key, (batch_size,), 0, offsets[-1], dtype=jnp.int32)
    # the trajectory holding window ``flat``: the last whose first window is <= it (one
    # (B, N + 1) comparison, no sequential search)
    traj = jnp.searchsorted(offsets, flat, side="right", method="compare_all").astype(
        jnp.int32) - 1
    start = flat - offsets[traj]
    rows = traj[:, None]  # (B, 1)
    steps = start[:, None] + jnp.arange(horizon, dtype=jnp.int32)  # (B, h)
    pre = () if index is None else (index,)
    lengths = dataset.lengths[pre + (traj,)]  # (B,)
    episode_step = jnp.floor(jax.random.uniform(
        jax.random.fold_in(key, 1), (batch_size, EPISODE_STATES))
        * (lengths[:, None] + 1).astype(jnp.float32)).astype(jnp.int32)
    episode_step = jnp.minimum(episode_step, lengths[:, None])  # float rounding at the top
    return Window(
        obs=dataset.observations[pre + (rows, steps)],
        actions=dataset.actions[pre + (rows, steps)],
        omega=dataset.omega[pre + (rows, steps)],
        subtask=dataset.subtask[pre + (rows, steps)],
        next_obs=dataset.observations[pre + (traj, start + horizon)],
        traj=traj,
        start=start,
        episode_obs=dataset.observations[pre + (rows, episode_step)],
        episode_step=episode_step,
    )


@struct.dataclass
class DatasetStack:
    """D datasets padded to one shape, so that vmapped runs can each sample their own.

    Attributes:
      data: a DeviceDataset whose leaves have a leading D axis: (D, N, T+1, 80), ...;
        padding trajectories have length 0 and no windows.
      offsets: (D, N + 1) int32, the index of each trajectory's first window among its
        dataset's windows, then the dataset's total (padding trajectories: no windows).
      horizon: the window length the tables were built for (static).
    """

    data: DeviceDataset
    offsets: jax.Array
    horizon: int = struct.field(pytree_node=False)

    @property
    def num_datasets(self) -> int:
        return int(self.offsets.shape[0])

    def sample(self, index: jax.Array, key: jax.Array, batch_size: int) -> Window:
        """``batch_size`` windows of dataset ``index`` (an int32 scalar; vmappable), the
        same for a key as the dataset alone would give."""
        return _gather_windows(self.data, self.offsets[index], key, self.horizon, batch_size,
                               index=index)


def stack_datasets(parts, horizon: int) -> DatasetStack:
    """Stacks Trajectories (or DeviceDatasets) into a :class:`DatasetStack`.

    Each part is padded to the largest N and T (padding: zeros, valid False, length 0,
    sub-task -1). The stack is built on the host, each field allocated once at its final
    (P, N, T(+1), ...) shape in its device dtype and copied to the device once: a Table-1
    pass's 12 training sets (1.86 GiB) stack in 0.93 s on an H100 this way, against 3.39 s
    when each set went to the device and back first.

    Raises:
      ValueError: no parts, or a part with no window of ``horizon`` steps.
    """
    if not parts:
        raise ValueError("stack_datasets needs at least one dataset")
    host = []
    for i, p in enumerate(parts):
        if not isinstance(p, DeviceDataset):
            p.validate()  # as to_device does
        d = {f: np.asarray(getattr(p, f)) for f in _DEVICE_DTYPES}
        if window_counts(d["lengths"], horizon).sum() == 0:
            raise ValueError(f"stack_datasets: dataset {i} has no window of horizon={horizon} "
                             f"steps (longest episode {int(d['lengths'].max(initial=0))})")
        host.append(d)
    n = max(d["lengths"].shape[0] for d in host)
    t = max(d["actions"].shape[1] for d in host)
    stacked = {}
    for name, dtype in _DEVICE_DTYPES.items():
        shape = list(host[0][name].shape)
        shape[0] = n
        if len(shape) >= 2:  # time axis: T + 1 for observations, T otherwise
            shape[1] = t + (1 if name == "observations" else 0)
        out = np.full([len(host)] + shape, -1 if name == "subtask" else 0, np.dtype(dtype))
        for i, d in enumerate(host):
            out[(i,) + tuple(slice(0, k) for k in d[name].shape)] = d[name]
        stacked[name] = out
    counts = window_counts(stacked["lengths"], horizon)  # (P, N); padding rows have none
    return DatasetStack(data=DeviceDataset(**{k: jnp.asarray(x) for k, x in stacked.items()}),
                        offsets=_window_offsets(counts), horizon=horizon)


__all__ = ["DatasetStack", "DeviceDataset", "Window", "device_dataset_spec", "make_window_sampler",
           "stack_datasets", "to_device", "window_counts"]
