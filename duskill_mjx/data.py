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
    """

    obs: jax.Array
    actions: jax.Array
    omega: jax.Array
    subtask: jax.Array
    next_obs: jax.Array
    traj: jax.Array
    start: jax.Array


def to_device(traj: Trajectories) -> DeviceDataset:
    """Validates ``traj`` and puts the fields the models use on the default device.

    Sub-task and stage ids are widened from int8 to int32.
    """
    traj.validate()
    return DeviceDataset(
        observations=jnp.asarray(traj.observations, jnp.float32),
        actions=jnp.asarray(traj.actions, jnp.float32),
        valid=jnp.asarray(traj.valid, jnp.bool_),
        omega=jnp.asarray(traj.omega, jnp.float32),
        subtask=jnp.asarray(traj.subtask, jnp.int32),
        stage=jnp.asarray(traj.stage, jnp.int32),
        lengths=jnp.asarray(traj.lengths, jnp.int32),
    )


def window_counts(lengths: np.ndarray, horizon: int) -> np.ndarray:
    """(N,) int64 number of h-step windows inside each episode: max(length - h + 1, 0)."""
    return np.maximum(np.asarray(lengths, np.int64) - horizon + 1, 0)


def make_window_sampler(dataset: DeviceDataset, horizon: int, batch_size: int
                        ) -> Callable[[jax.Array], Window]:
    """A pure, jittable ``sample(key) -> Window`` of ``batch_size`` windows of ``horizon`` steps.

    Trajectory i is drawn with probability proportional to its number of windows
    max(lengths_i - h + 1, 0) and the start uniformly in [0, lengths_i - h], so every
    window of the dataset is equally likely and none crosses an episode's end.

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
    logits = jnp.asarray(np.where(counts > 0, np.log(np.maximum(counts, 1)), -np.inf),
                         jnp.float32)
    num_windows = jnp.asarray(counts, jnp.int32)
    offsets = jnp.arange(horizon, dtype=jnp.int32)

    def sample(key: jax.Array) -> Window:
        k_traj, k_start = jax.random.split(key)
        traj = jax.random.categorical(k_traj, logits, shape=(batch_size,)).astype(jnp.int32)
        start = jax.random.randint(k_start, (batch_size,), 0, num_windows[traj], dtype=jnp.int32)
        rows = traj[:, None]  # (B, 1)
        steps = start[:, None] + offsets  # (B, h)
        return Window(
            obs=dataset.observations[rows, steps],
            actions=dataset.actions[rows, steps],
            omega=dataset.omega[rows, steps],
            subtask=dataset.subtask[rows, steps],
            next_obs=dataset.observations[traj, start + horizon],
            traj=traj,
            start=start,
        )

    return sample


__all__ = ["DeviceDataset", "Window", "make_window_sampler", "to_device", "window_counts"]
