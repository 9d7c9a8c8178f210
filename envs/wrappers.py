"""brax training wrappers for a batch whose lanes each keep their own task.

``brax.envs.wrappers.training.wrap`` puts a ``VmapWrapper`` innermost, whose ``reset``
calls the env's ``reset(rng)``: every lane gets the env's default task.
:class:`LaneTaskWrapper` takes the ``VmapWrapper``'s place: it holds one
:class:`envs.EnvParams` per lane (sequence, domain, omega) and resets lane i with
``reset_with_params(rng[i], params[i])``. The params live in the lane's
``pipeline_state``, which brax's ``AutoResetWrapper`` saves at reset and puts back at
every auto-reset, so each lane keeps its task (and the layout drawn at its first reset)
episode after episode::

    from brax.envs.wrappers.training import AutoResetWrapper, EpisodeWrapper

    env = envs.make()
    tasks = [("puck-door-button-drawer", "wind", 8.0),
             ("door-drawer-button-puck", "energy", "0-2-4-6")]
    train_env = envs.wrap_lanes(env, tasks, episode_length=1000)
    # the same as
    # AutoResetWrapper(EpisodeWrapper(LaneTaskWrapper(env, tasks, outer_time_limit=True), 1000, 1))
    state = jax.jit(train_env.reset)(jax.random.split(key, len(tasks)))
    state = jax.jit(train_env.step)(state, actions)          # actions (2, 4)
    critic_input = train_env.privileged_state(state)          # (2, PRIVILEGED_SIZE)

Time limits. The env ends every episode at its own step limit (``EnvConfig.episode_length``,
3000) with ``done`` 1 and ``info['truncation']`` 1. brax's ``EpisodeWrapper`` replaces
``info['truncation']`` with its own, ``1 - done`` at its limit and 0 before it, so an
env time-out that falls on or before the wrapper's limit would read as a termination.
``outer_time_limit=True`` (what :func:`wrap_lanes` passes) leaves the time limit to the
outer ``EpisodeWrapper``: the env's own time-out then sets no ``done`` here, and the
wrapper, whose limit must be at most the env's (:func:`wrap_lanes` checks), reports it as
a truncation at its limit. Every true termination (all stages over, non-finite physics)
still sets ``done`` with ``truncation`` 0.
"""

from __future__ import annotations

from typing import Any, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State, Wrapper

from envs.tasks import EnvParams, check_params, make_params, stack_params

TaskLike = Union[EnvParams, tuple, dict]
"""One lane's task: EnvParams, a (sequence, domain, omega) tuple or make_params' kwargs."""


def lane_params(tasks: Union[EnvParams, Sequence[TaskLike]]) -> EnvParams:
    """Batched EnvParams (leading axis = lane) from a batch or a list of lane tasks.

    Raises:
      ValueError / TypeError: an empty list, a task make_params rejects, or EnvParams with
        no lane axis.
    """
    if isinstance(tasks, EnvParams):
        params = tasks
    else:
        if isinstance(tasks, (str, bytes, dict)) or not hasattr(tasks, "__len__"):
            raise TypeError(f"tasks must be batched EnvParams or a list of lane tasks "
                            f"((sequence, domain, omega) tuples, dicts or EnvParams), "
                            f"got {tasks!r}")
        if len(tasks) == 0:
            raise ValueError("tasks is empty: give one task per lane")
        lanes = []
        for i, t in enumerate(tasks):
            if isinstance(t, EnvParams):
                lanes.append(t)
            elif isinstance(t, dict):
                lanes.append(make_params(**t))
            elif isinstance(t, (tuple, list)):
                lanes.append(make_params(*t))
            else:
                raise TypeError(f"lane {i}'s task must be EnvParams, a (sequence, domain, omega) "
                                f"tuple or a dict of make_params' arguments, got {t!r}")
        if any(np.ndim(p.domain) != 0 for p in lanes):
            raise ValueError("a list of lane tasks takes single-lane EnvParams; pass a batch "
                             "of EnvParams as it is")
        params = stack_params(lanes)
    check_params(params)
    if np.ndim(params.domain) != 1:
        raise ValueError(f"LaneTaskWrapper needs EnvParams with one lane axis, got domain "
                         f"shape {np.shape(params.domain)}; stack single-lane params with "
                         "envs.stack_params")
    return jax.tree.map(jnp.asarray, params)


class LaneTaskWrapper(Wrapper):
    """Vectorizes a MultiStageEnv over lanes that keep their own tasks (module docstring).

    It takes ``VmapWrapper``'s place in brax's chain (do not wrap it in another
    ``VmapWrapper``); brax's ``EpisodeWrapper`` and ``AutoResetWrapper`` go around it.

    Args:
      env: a single-lane env with ``reset_with_params`` (a MultiStageEnv).
      tasks: batched EnvParams, or one task per lane (:func:`lane_params`).
      outer_time_limit: an outer ``EpisodeWrapper`` with a limit of at most the env's own
        ends the episodes: the env's time-out sets no ``done`` here (module docstring).
        Without such a wrapper the lanes would then run past the env's limit.
    """

    def __init__(self, env: Env, tasks: Union[EnvParams, Sequence[TaskLike]],
                 outer_time_limit: bool = False):
        from brax.envs.wrappers.training import DomainRandomizationVmapWrapper, VmapWrapper

        if isinstance(env, (VmapWrapper, DomainRandomizationVmapWrapper)):
            raise TypeError(f"LaneTaskWrapper vmaps the lanes itself: give it the single-lane "
                            f"env, not {type(env).__name__}(env)")
        if not hasattr(env, "reset_with_params"):
            raise TypeError(f"LaneTaskWrapper wraps an env with reset_with_params (a "
                            f"MultiStageEnv), got {type(env).__name__}")
        super().__init__(env)
        self.params = lane_params(tasks)
        self.num_lanes = int(np.shape(self.params.domain)[0])
        self.outer_time_limit = bool(outer_time_limit)

    def reset(self, rng: jax.Array) -> State:
        """Resets every lane with its task; ``rng`` is one key per lane, (num_lanes, 2)
        (``jax.random.split(key, num_lanes)``; brax's EpisodeWrapper reads the lane axis
        from it) or typed keys (num_lanes,)."""
        typed = jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key)
        lanes = rng.shape if typed else rng.shape[:-1]
        if lanes != (self.num_lanes,):
            raise ValueError(f"reset needs one PRNG key per lane, shape ({self.num_lanes}, 2) "
                             f"(jax.random.split(key, {self.num_lanes})), got {rng.shape}")
        return jax.vmap(self.env.reset_with_params)(rng, self.params)

    def step(self, state: State, action: jax.Array) -> State:
        if action.shape[:1] != (self.num_lanes,):
            raise ValueError(f"step needs actions of shape ({self.num_lanes}, "
                             f"{self.env.action_size}), one row per lane, got {action.shape}")
        state = jax.vmap(self.env.step)(state, action)
        if self.outer_time_limit:
            timed_out = state.info["truncation"]
            state = state.replace(done=state.done * (1 - timed_out),
                                  info={**state.info, "truncation": jnp.zeros_like(timed_out)})
        return state


def wrap_lanes(env: Env, tasks: Union[EnvParams, Sequence[TaskLike]],
               episode_length: Any = None, action_repeat: int = 1) -> Wrapper:
    """brax's training wrapper chain with a task per lane:
    ``AutoResetWrapper(EpisodeWrapper(LaneTaskWrapper(env, tasks, outer_time_limit=True),
    episode_length, action_repeat))``, the chain ``brax.envs.wrappers.training.wrap``
    builds with a VmapWrapper.

    Args:
      env: a MultiStageEnv.
      tasks: batched EnvParams, or one task per lane (:func:`lane_params`).
      episode_length: env steps per episode, at most the env's own limit; None: that limit.
      action_repeat: env steps per step of the chain.

    Raises:
      ValueError: an episode_length over the env's limit or below 1, an action_repeat
        below 1, or a task make_params rejects.
    """
    from brax.envs.wrappers.training import AutoResetWrapper, EpisodeWrapper

    limit = int(env.episode_length)
    if episode_length is None:
        episode_length = limit
    for name, value in (("episode_length", episode_length), ("action_repeat", action_repeat)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if episode_length > limit:
        raise ValueError(f"episode_length {episode_length} is over the env's own limit of "
                         f"{limit} steps (EnvConfig.episode_length), where every episode ends; "
                         f"give at most {limit}")
    lanes = LaneTaskWrapper(env, tasks, outer_time_limit=True)
    return AutoResetWrapper(EpisodeWrapper(lanes, int(episode_length), int(action_repeat)))
