"""Multi-stage Meta-World on MJX: a Sawyer arm doing four sub-tasks in order.

The environment follows brax's ``Env`` API (pure ``reset``/``step`` on a ``State``),
so brax's wrappers work on it. All per-lane variation -- task sequence, domain type,
omega per stage, object layout -- lives in jax arrays inside the state, so ``jax.vmap``
over lanes with different tasks never recompiles. The layout's object bases reach MJX
as the model's ``body_pos``, filled from the state in every step (:meth:`lane_model`).
For a batch whose lanes keep their own tasks under brax's training wrappers, see
:mod:`envs.wrappers`.

``State.pipeline_state`` is a :class:`SimState` holding both the MJX data and the
task book-keeping, so brax's ``AutoResetWrapper`` (which swaps ``pipeline_state`` and
``obs`` for the ones saved at reset) resets the stage machine along with the physics.

``State.obs`` is the policy's 80-float observation and
:meth:`MultiStageEnv.privileged_state` the critics' privileged state beside it; both
layouts are in :mod:`envs.observation` (``OBS_SLICES``, ``PRIVILEGED_SLICES``). The stage
machine and the reward are in :mod:`envs.stages`, the scene and the layout in
:mod:`envs.scene`.

Episode end, brax's way: ``done`` is 1 when the episode ends for any reason, and
``info['truncation']`` is 1 when it ended only because the env's own step limit
(``EnvConfig.episode_length``) ran out: a time-out, after which a learner should still
bootstrap. The true terminations -- every stage over, or the physics went non-finite --
set ``done`` with ``truncation`` 0, also when they fall on the limit's step. Under brax's
``EpisodeWrapper`` its own limit and ``truncation`` replace these (``envs.wrappers``
says how to keep the env's time-out a truncation there).
"""

from __future__ import annotations

from typing import Optional, Union

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from flax import struct
from mujoco import mjx

from envs import domains as dom
from envs import stages
from envs.observation import (
    ACTION_SIZE,
    FRAME_SIZE,
    OBS_SIZE,
    OBS_SLICES,
    PRIVILEGED_SIZE,
    PRIVILEGED_SLICES,
    frame as _frame,
    observation as _observation,
    privileged_state as _privileged_state,
)
from envs.scene import (
    ASSET_PATH,
    BASE_BODIES,
    DOOR_GAP_OFFSET,
    DOOR_HANDLE_LOCAL,
    DOOR_HANDLE_RADIUS,
    DOOR_HANDLE_Z,
    LAYOUT_RANGES,
    EnvConfig,
    Layout,
    ModelIds,
    base_positions,
    default_config,
    draw_layout,
    load_mj_model,
    settled_qpos,
)
from envs.stages import TaskState
from envs.tasks import NUM_STAGES, EnvParams, check_params, make_params

ENV_VERSION = "multistage-v5"
"""Bumped whenever scene, dynamics, domains or observation change (datasets record it).
v5: the drawer, button and door sit on their randomized bases (fixed bodies whose
body_pos each lane sets; mocap bases, which MJX's kinematics does not move children
with, left them at the file's positions); v4: energy charged on the low-passed command;
v3: a stage's hand-over action not charged; v2: speed grace 10 steps (v1: 5)."""

__all__ = [
    "ACTION_SIZE", "ASSET_PATH", "BASE_BODIES", "DOOR_GAP_OFFSET", "DOOR_HANDLE_LOCAL",
    "DOOR_HANDLE_RADIUS", "DOOR_HANDLE_Z", "ENV_VERSION", "FRAME_SIZE", "LAYOUT_RANGES",
    "NUM_STAGES", "OBS_SIZE", "OBS_SLICES", "PRIVILEGED_SIZE", "PRIVILEGED_SLICES",
    "EnvConfig", "Layout", "MultiStageEnv", "SimState", "TaskState", "base_positions",
    "default_config", "load_mj_model", "make",
]


@struct.dataclass
class SimState:
    """``brax State.pipeline_state`` of this env: physics plus stage machine."""

    data: mjx.Data
    task: TaskState


class MultiStageEnv(Env):
    """Multi-stage Meta-World with speed / energy / wind domains (brax Env).

    ``reset`` / ``step`` act on one lane (vmap them, e.g. with brax's ``VmapWrapper`` or
    :class:`envs.wrappers.LaneTaskWrapper`); ``State.obs`` is the (80,) policy
    observation, :meth:`privileged_state` the critics' (PRIVILEGED_SIZE,) privileged state,
    ``State.info['truncation']`` marks a time-out (module docstring).
    """

    def __init__(self, params: Optional[EnvParams] = None, config: Optional[EnvConfig] = None):
        if config is not None and not isinstance(config, EnvConfig):
            raise TypeError(f"config must be an envs.EnvConfig (or None for the default), "
                            f"got {config!r}")
        if params is not None and not isinstance(params, EnvParams):
            raise TypeError(f"params must be an envs.EnvParams (envs.make_params) or None, "
                            f"got {params!r}")
        self.config = config if config is not None else default_config()
        self.default_params = params if params is not None else make_params()
        check_params(self.default_params)
        if np.asarray(self.default_params.domain).ndim != 0:
            raise ValueError("MultiStageEnv takes single-lane params; vmap reset_with_params for a batch")
        cfg = self.config
        self.mj_model = load_mj_model(cfg)
        # this process's own first device: unnamed, MJX takes jax.devices()[0], which in a
        # run of several processes (duskill_base.distributed) belongs to process 0
        device = jax.local_devices()[0]
        self.mjx_model = mjx.put_model(self.mj_model, device=device)
        m = self.mj_model
        self._ids = ModelIds(m)
        self._qpos0 = jnp.asarray(settled_qpos(m, self._ids, np.asarray(cfg.hand_init)),
                                  jnp.float32)
        self._data0 = mjx.make_data(self.mjx_model, device=device)
        self._hand_low = jnp.asarray(cfg.hand_low, jnp.float32)
        self._hand_high = jnp.asarray(cfg.hand_high, jnp.float32)

    # -- brax Env API ---------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return OBS_SIZE

    @property
    def privileged_size(self) -> int:
        """Length of :meth:`privileged_state`."""
        return PRIVILEGED_SIZE

    @property
    def action_size(self) -> int:
        return ACTION_SIZE

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self.config.dt

    @property
    def episode_length(self) -> int:
        return self.config.episode_length

    def reset(self, rng: jax.Array) -> State:
        """Resets with the env's own params (from ``envs.make``)."""
        return self.reset_with_params(rng, self.default_params)

    def reset_with_params(self, rng: jax.Array, params: EnvParams) -> State:
        """Resets one lane with explicit params; vmap it to mix tasks in a batch.

        Args:
          rng: PRNG key; draws the object layout.
          params: single-lane EnvParams (validate host-side with ``check_params``).
        """
        cfg, ids = self.config, self._ids
        layout, puck_xy = draw_layout(rng)
        qpos = self._qpos0.at[ids.puck_qadr].set(puck_xy)
        qpos = qpos.at[ids.drawer_qadr].set(cfg.drawer_open)
        mocap_pos = self._data0.mocap_pos
        mocap_pos = mocap_pos.at[ids.mocap_hand].set(jnp.asarray(cfg.hand_init, jnp.float32))
        mocap_pos = mocap_pos.at[ids.mocap_goal].set(layout.puck_goal)
        mocap_quat = self._data0.mocap_quat.at[:].set(jnp.array([1.0, 0, 0, 0]))
        data = self._data0.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat,
                                   ctrl=jnp.asarray([-1.0, 1.0]))
        # Kinematics only: the observation reads positions and orientations alone, and
        # mjx.step recomputes everything else from the state (qpos, qvel, controls, mocap,
        # the layout's bases, warm start), so the episode is bit-identical to one reset
        # with a full forward, while every program that resets (the SAC chunk loop, the
        # dataset queue's refills, the evaluations) compiles no second copy of collision
        # detection and the solver.
        data = mjx.kinematics(self.lane_model(layout), data)

        frame = _frame(ids, data)
        geo = stages.geometry(cfg, ids, data, layout)
        task = stages.initial_task(cfg, params, layout, frame, geo, ACTION_SIZE)
        obs = _observation(frame, frame, geo, task)
        metrics = stages.metrics(task, jnp.float32(0), jnp.float32(0), jnp.float32(0),
                                 jnp.float32(0))
        return State(pipeline_state=SimState(data, task), obs=obs, reward=jnp.float32(0),
                     done=jnp.float32(0), metrics=metrics,
                     info={"truncation": jnp.float32(0)})

    def step(self, state: State, action: jax.Array) -> State:
        """One env step (``n_substeps`` physics steps) of one lane.

        Args:
          state: the lane's State.
          action: (4,) in [-1, 1]: xyz mocap motion (x 1 cm) and gripper (+1 closes).
            Values are clipped; a non-finite action is treated as zero.

        Returns:
          The next State; ``info['truncation']`` is 1 where the env's step limit ended the
          episode and nothing else did (then ``done`` is 1 too).
        """
        action = jnp.asarray(action)
        if action.shape != (ACTION_SIZE,):
            raise ValueError(
                f"action must have shape ({ACTION_SIZE},) per lane, got {action.shape}; "
                "vmap the env (e.g. brax VmapWrapper) for a batch"
            )
        cfg, ids = self.config, self._ids
        dcfg = cfg.domain
        data, task = state.pipeline_state.data, state.pipeline_state.task
        params, prev_frame = task.params, task.prev_frame
        a = jnp.where(jnp.isfinite(action), jnp.clip(action, -1.0, 1.0), 0.0).astype(jnp.float32)
        k = jnp.minimum(task.stage, NUM_STAGES - 1)
        omega_k = params.omega[k]

        # Control: Meta-World mocap motion, plus the wind (force on the hand and the
        # admittance drift of the Cartesian target).
        f_wind = dom.wind_force(dcfg, params.domain, omega_k, task.t)
        drift = jnp.array([f_wind / dcfg.wind_admittance * cfg.dt, 0.0, 0.0])
        mocap_hand = data.mocap_pos[ids.mocap_hand] + a[:3] * cfg.action_scale + drift
        mocap_hand = jnp.clip(mocap_hand, self._hand_low, self._hand_high)
        xfrc = data.xfrc_applied.at[ids.hand_body, 0].set(f_wind)
        new = data.replace(mocap_pos=data.mocap_pos.at[ids.mocap_hand].set(mocap_hand),
                           ctrl=jnp.stack([a[3], -a[3]]), xfrc_applied=xfrc)

        model = self.lane_model(task.layout)

        def substep(d, _):
            return mjx.step(model, d), None

        new, _ = jax.lax.scan(substep, new, None, length=cfg.n_substeps)
        bad = ~(jnp.all(jnp.isfinite(new.qpos)) & jnp.all(jnp.isfinite(new.qvel)))
        # A lane whose physics blew up keeps its last finite state and ends.
        new = jax.tree.map(lambda x, y: jnp.where(bad, x, y), data, new)

        frame = _frame(ids, new)
        geo = stages.geometry(cfg, ids, new, task.layout)
        hand_speed = jnp.linalg.norm(frame[0:3] - task.prev_frame[0:3]) / cfg.dt
        task, r_dense, r_stage = stages.advance(cfg, task, a, geo, frame, hand_speed, bad)
        obs = _observation(frame, prev_frame, geo, task)
        # the metrics' parts are those of the reward given (a lane that blew up gets none)
        r_dense = jnp.where(bad, 0.0, r_dense)
        r_stage = jnp.where(bad, 0.0, r_stage)
        reward = r_dense + r_stage
        terminated = stages.terminated(task)
        timed_out = task.t >= cfg.episode_length
        done = terminated | timed_out
        info = {**state.info, "truncation": (timed_out & ~terminated).astype(jnp.float32)}
        metrics = stages.metrics(task, r_dense, r_stage, hand_speed, f_wind)
        return state.replace(pipeline_state=SimState(new, task), obs=obs, reward=reward,
                             done=done.astype(jnp.float32), metrics=metrics, info=info)

    def privileged_state(self, state: Union[State, SimState]) -> jax.Array:
        """The critics' privileged state, (..., PRIVILEGED_SIZE) float32.

        A pure function of the pipeline state (fields and layout:
        :data:`PRIVILEGED_SLICES`, documented in :mod:`envs.observation`), so it is right
        after brax's auto-resets too. Takes a ``State`` or its ``pipeline_state``, of one
        lane or with any leading batch axes.
        """
        sim = state.pipeline_state if isinstance(state, State) else state
        if not isinstance(sim, SimState):
            raise TypeError(f"privileged_state takes a State of this env or its SimState, "
                            f"got {type(state).__name__}")
        fn = lambda d, t: _privileged_state(self.config, self._ids, d, t)
        for _ in range(jnp.ndim(sim.task.t)):
            fn = jax.vmap(fn)
        return fn(sim.data, sim.task)

    def lane_model(self, layout: Layout) -> mjx.Model:
        """``mjx_model`` with the drawer, button and door bases at ``layout``'s positions.

        Under ``vmap`` over lanes the model's ``body_pos`` becomes per lane (a (3, 3)
        update of a (nbody, 3) array per step); every other field stays shared. C MuJoCo
        pictures of a lane set the same rows (:func:`envs.render.render_frames`).
        """
        return self.mjx_model.replace(
            body_pos=self.mjx_model.body_pos.at[self._ids.base_bodies].set(base_positions(layout)))


def make(sequence="puck-drawer-button-door", domain="speed", omega=4.0,
         config: Optional[EnvConfig] = None) -> MultiStageEnv:
    """A brax Env for one task and domain.

    Args:
      sequence: e.g. ``'puck-door-button-drawer'`` (any order of the four sub-tasks).
      domain: ``'speed'``, ``'energy'`` or ``'wind'``.
      omega: one number in [0, 8] for all stages, four numbers, or ``'2-6-2-6'``.
      config: EnvConfig; ``default_config()`` if None.

    Raises:
      ValueError: unknown or repeated sub-task, unknown domain, omega out of range or
        of the wrong length.
      TypeError: a sequence that is no string or list, an omega that is no number (a bool
        included), a config that is no EnvConfig.
    """
    if config is not None and not isinstance(config, EnvConfig):
        raise TypeError(f"config must be an envs.EnvConfig (or None for the default), "
                        f"got {config!r}")
    return MultiStageEnv(make_params(sequence, domain, omega), config)
