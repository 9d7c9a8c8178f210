"""Multi-stage Meta-World on MJX: a Sawyer arm doing four sub-tasks in order.

The environment follows brax's ``Env`` API (pure ``reset``/``step`` on a ``State``),
so brax's wrappers work on it. All per-lane variation -- task sequence, domain type,
omega per stage, object layout -- lives in jax arrays inside the state, so ``jax.vmap``
over lanes with different tasks never recompiles. The layout's object bases reach MJX
as the model's ``body_pos``, filled from the state in every step (:meth:`lane_model`).

``State.pipeline_state`` is a :class:`SimState` holding both the MJX data and the
task book-keeping, so brax's ``AutoResetWrapper`` (which swaps ``pipeline_state`` and
``obs`` for the ones saved at reset) resets the stage machine along with the physics.

Observation (80 floats), see README "Observation":
  [0:3]   hand (tool centre point) xyz
  [3]     gripper opening, clip(|x_right - x_left| / 0.1, 0, 1)
  [4:11]  puck position, quaternion
  [11:18] drawer handle position, drawer quaternion
  [18:25] button cap front position, button quaternion
  [25:32] door handle position, door quaternion
  [32:64] the previous step's [0:32]
  [64:76] goals: puck goal, drawer handle closed, button cap pressed, door handle open
  [76:80] one-hot of the active stage's sub-task (zeros once all stages are over)
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from flax import struct
from mujoco import mjx

from envs import domains as dom
from envs.tasks import NUM_STAGES, EnvParams, check_params, make_params

ASSET_PATH = os.path.join(os.path.dirname(__file__), "assets", "multistage.xml")
ENV_VERSION = "multistage-v5"  # v5: the drawer, button and door move with their randomized
#   bases (v1-v4 drew the bases as mocap bodies, whose children MJX 3.17 leaves at the
#   file's positions: those objects never moved, and the door goal was drawn around a
#   base the door was not on); v4: energy on low-passed commands; v3: energy hand-over not
#   charged; v2: speed grace 10 (v1: 5)
"""Bumped whenever scene, dynamics, domains or observation change (datasets record it)."""

PUCK, DRAWER, BUTTON, DOOR = range(4)
FRAME_SIZE = 32
OBS_SLICES: dict[str, slice] = {
    "hand": slice(0, 3), "gripper": slice(3, 4),
    "puck_pos": slice(4, 7), "puck_quat": slice(7, 11),
    "drawer_handle_pos": slice(11, 14), "drawer_quat": slice(14, 18),
    "button_cap_pos": slice(18, 21), "button_quat": slice(21, 25),
    "door_handle_pos": slice(25, 28), "door_quat": slice(28, 32),
    "prev_frame": slice(32, 64),
    "puck_goal": slice(64, 67), "drawer_goal": slice(67, 70),
    "button_goal": slice(70, 73), "door_goal": slice(73, 76),
    "active_subtask": slice(76, 80),
}
"""Named parts of the observation (the one place that defines its layout)."""
OBS_SIZE = 2 * FRAME_SIZE + 12 + NUM_STAGES
ACTION_SIZE = 4


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static configuration of the environment (changing it recompiles).

    Physics: one env step is ``n_substeps`` MJX steps of ``timestep`` seconds; the
    default 2 x 0.00625 s keeps Meta-World's 12.5 ms control period (0.0025 s x 5)
    with fewer solver calls. The weld's time constant (0.02 s) stays >= 2 timesteps.
    """

    timestep: float = 0.00625
    n_substeps: int = 2
    solver_iterations: int = 4
    ls_iterations: int = 8
    episode_length: int = 3000  # env steps (37.5 s): the slowest domain (speed, omega 0) fits
    action_scale: float = 0.01  # metres of mocap motion per unit action per step
    hand_low: tuple[float, float, float] = (-0.5, 0.40, 0.02)
    hand_high: tuple[float, float, float] = (0.5, 0.95, 0.35)
    hand_init: tuple[float, float, float] = (0.0, 0.6, 0.2)
    drawer_open: float = 0.15  # metres the drawer starts pulled out
    success_puck: float = 0.07  # Meta-World plate-slide: puck-goal distance
    success_drawer: float = 0.065  # Meta-World drawer-close: handle-goal distance
    success_button: float = 0.02  # Meta-World button-press: |dy| to the pressed position
    success_door: float = 0.08  # Meta-World door-open: |dx| of the handle to its goal
    button_travel: float = 0.05  # cap travel to its fully pressed position
    door_goal_angle: float = -1.2  # rad; the door's goal is its handle at this angle
    speed_tolerance: float = 0.15  # fraction over the cap tolerated before a breach
    speed_grace_steps: int = 10  # first steps of a stage not checked: the hand needs them
    # to slow down from the previous stage's speed (the arm lags its mocap target with a
    # ~45 ms time constant: 0.54 m/s at omega 8 decays to below omega 0's 0.115 m/s cap in
    # 6 steps, measured) and the previous stage's objects may still push it (a swinging door)
    domain: dom.DomainConfig = dom.DomainConfig()

    def __post_init__(self):
        if self.timestep <= 0 or self.n_substeps < 1:
            raise ValueError(f"EnvConfig needs timestep > 0 and n_substeps >= 1, got "
                             f"{self.timestep!r}, {self.n_substeps!r}")
        if self.solver_iterations < 1 or self.ls_iterations < 1:
            raise ValueError("EnvConfig.solver_iterations and ls_iterations must be >= 1")
        if self.episode_length < 1:
            raise ValueError(f"EnvConfig.episode_length must be >= 1, got {self.episode_length}")
        if any(lo >= hi for lo, hi in zip(self.hand_low, self.hand_high)):
            raise ValueError(f"EnvConfig.hand_low {self.hand_low} must be below hand_high {self.hand_high}")

    @property
    def dt(self) -> float:
        """Control period: seconds per env step."""
        return self.timestep * self.n_substeps


def default_config() -> EnvConfig:
    return EnvConfig()


@struct.dataclass
class Layout:
    """Per-lane object placement drawn at reset (world frame, metres).

    Attributes:
      puck_goal: (3,) centre of the puck's goal region.
      drawer_base, button_base, door_base: (3,) positions of the object bases (the
        ``body_pos`` of the bodies named so, see :meth:`MultiStageEnv.lane_model`).
    """

    puck_goal: jax.Array
    drawer_base: jax.Array
    button_base: jax.Array
    door_base: jax.Array


@struct.dataclass
class TaskState:
    """The stage machine of one lane.

    Attributes:
      params: the lane's EnvParams.
      layout: the lane's Layout.
      t: () int32, env steps since reset.
      stage: () int32, active stage 0..3, or 4 once every stage has ended.
      stage_step: () int32, steps spent in the active stage.
      stage_budget: () int32, time budget of the active stage (steps).
      stage_energy: () float32, energy spent in the active stage.
      speed_breach: () bool, the hand exceeded the active stage's speed cap.
      potential: () float32, shaping potential of the active stage at this state.
      success: (4,) bool per stage: its sub-task reached its goal while active.
      completed: (4,) bool per stage: succeeded within budget and constraint.
      steps: (4,) int32 per stage: steps it took (until success or timeout).
      budgets: (4,) int32 per stage: its time budget, fixed when it began.
      energy: (4,) float32 per stage: energy it used.
      prev_action: (4,) float32, the last clipped action.
      drive: (3,) float32, the low-passed xyz command the energy is measured on (restarted
        at each stage's first action; see ``envs.domains``).
      prev_frame: (32,) float32, the last observation frame (obs[0:32]).
      nonfinite: () bool, the physics went non-finite and the lane was ended.
    """

    params: EnvParams
    layout: Layout
    t: jax.Array
    stage: jax.Array
    stage_step: jax.Array
    stage_budget: jax.Array
    stage_energy: jax.Array
    speed_breach: jax.Array
    potential: jax.Array
    success: jax.Array
    completed: jax.Array
    steps: jax.Array
    budgets: jax.Array
    energy: jax.Array
    prev_action: jax.Array
    drive: jax.Array
    prev_frame: jax.Array
    nonfinite: jax.Array


@struct.dataclass
class SimState:
    """``brax State.pipeline_state`` of this env: physics plus stage machine."""

    data: mjx.Data
    task: TaskState


def load_mj_model(config: EnvConfig) -> mujoco.MjModel:
    """The C MuJoCo model with the config's physics options applied."""
    model = mujoco.MjModel.from_xml_path(ASSET_PATH)
    model.opt.timestep = config.timestep
    model.opt.iterations = config.solver_iterations
    model.opt.ls_iterations = config.ls_iterations
    return model


class MultiStageEnv(Env):
    """Multi-stage Meta-World with speed / energy / wind domains (brax Env)."""

    def __init__(self, params: Optional[EnvParams] = None, config: Optional[EnvConfig] = None):
        self.config = config or default_config()
        self.default_params = params if params is not None else make_params()
        check_params(self.default_params)
        if np.asarray(self.default_params.domain).ndim != 0:
            raise ValueError("MultiStageEnv takes single-lane params; vmap reset_with_params for a batch")
        cfg = self.config
        self.mj_model = load_mj_model(cfg)
        self.mjx_model = mjx.put_model(self.mj_model)
        m = self.mj_model
        self._ids = _ModelIds(m)
        self._qpos0 = jnp.asarray(_settled_qpos(m, self._ids, np.asarray(cfg.hand_init)),
                                  jnp.float32)
        self._data0 = mjx.make_data(self.mjx_model)
        self._hand_low = jnp.asarray(cfg.hand_low, jnp.float32)
        self._hand_high = jnp.asarray(cfg.hand_high, jnp.float32)

    # -- brax Env API ---------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return OBS_SIZE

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
        keys = jax.random.split(rng, 6)
        u = lambda k, lo, hi: jax.random.uniform(k, (len(lo),), minval=jnp.asarray(lo),
                                                 maxval=jnp.asarray(hi))
        xy0 = lambda k, r: jnp.concatenate([u(k, *r), jnp.zeros(1)])
        puck_xy = u(keys[0], *LAYOUT_RANGES["puck"])
        goal_xy = jnp.stack([puck_xy[0], 0.0]) + u(keys[1], *LAYOUT_RANGES["puck_goal"])
        layout = Layout(
            puck_goal=jnp.concatenate([goal_xy, jnp.zeros(1)]),
            drawer_base=xy0(keys[2], LAYOUT_RANGES["drawer_base"]),
            button_base=xy0(keys[3], LAYOUT_RANGES["button_base"]),
            door_base=xy0(keys[4], LAYOUT_RANGES["door_base"]),
        )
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

        frame = self._frame(data)
        geo = self._geometry(data, layout)
        stage0 = jnp.int32(0)
        budget0 = self._budget(params, stage0, geo)
        task = TaskState(
            params=params,
            layout=layout,
            t=jnp.int32(0),
            stage=stage0,
            stage_step=jnp.int32(0),
            stage_budget=budget0,
            stage_energy=jnp.float32(0),
            speed_breach=jnp.bool_(False),
            potential=self._potential(geo, params.sequence[0]),
            success=jnp.zeros(NUM_STAGES, bool),
            completed=jnp.zeros(NUM_STAGES, bool),
            steps=jnp.zeros(NUM_STAGES, jnp.int32),
            budgets=jnp.zeros(NUM_STAGES, jnp.int32).at[0].set(budget0),
            energy=jnp.zeros(NUM_STAGES, jnp.float32),
            prev_action=jnp.zeros(ACTION_SIZE, jnp.float32),
            drive=jnp.zeros(3, jnp.float32),
            prev_frame=frame,
            nonfinite=jnp.bool_(False),
        )
        obs = self._obs(frame, frame, geo, task)
        metrics = self._metrics(task, jnp.float32(0), jnp.float32(0), jnp.float32(0),
                                jnp.float32(0))
        return State(pipeline_state=SimState(data, task), obs=obs, reward=jnp.float32(0),
                     done=jnp.float32(0), metrics=metrics, info={})

    def step(self, state: State, action: jax.Array) -> State:
        """One env step (``n_substeps`` physics steps) of one lane.

        Args:
          state: the lane's State.
          action: (4,) in [-1, 1]: xyz mocap motion (x 1 cm) and gripper (+1 closes).
            Values are clipped; a non-finite action is treated as zero.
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
        active = task.stage < NUM_STAGES
        omega_k = params.omega[k]
        sub_k = params.sequence[k]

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

        frame = self._frame(new)
        geo = self._geometry(new, task.layout)
        hand_speed = jnp.linalg.norm(frame[0:3] - task.prev_frame[0:3]) / cfg.dt

        # Stage machine.
        reached = geo["reached"][sub_k] & active
        stage_step = task.stage_step + active.astype(jnp.int32)
        # Energy is charged on the drive, the low-passed command (envs.domains): step-to-step
        # noise in the actions, which any learned policy has, would otherwise dominate it
        # (v3 charged raw command changes; i.i.d. noise of 0.01 action units alone exceeded
        # the capacity at omega <= 4: benchmarks/jitter_tolerance.py). The hand-over (a
        # stage's first action) restarts the drive at that action and is not charged: a
        # stage after a fast one would otherwise pay for braking it, which at omega 0 after
        # omega 8 alone exceeds the capacity (energy's analogue of the speed grace).
        first = task.stage_step == 0
        drive = jnp.where(first, a[:3],
                          task.drive + (a[:3] - task.drive) / dcfg.energy_filter_steps)
        charged = active & ~first
        energy = task.stage_energy + jnp.sum(jnp.square(drive - task.drive)) * charged
        cap = dom.speed_cap(dcfg, omega_k) * (1.0 + cfg.speed_tolerance)
        speed_breach = task.speed_breach | (active & (params.domain == dom.SPEED)
                                            & (stage_step > cfg.speed_grace_steps)
                                            & (hand_speed > cap))
        within = ~(((params.domain == dom.SPEED) & speed_breach)
                   | ((params.domain == dom.ENERGY)
                      & (energy > dom.energy_capacity(dcfg, omega_k))))
        timeout = stage_step >= task.stage_budget
        ended = active & (reached | timeout)
        completed_now = ended & reached & within
        onehot = (jnp.arange(NUM_STAGES) == k) & ended
        success = task.success | (onehot & reached)
        completed = task.completed | (onehot & completed_now)
        steps = jnp.where(onehot, stage_step, task.steps)
        energies = jnp.where(onehot, energy, task.energy)

        # Shaping: potential difference within the active stage, +1 per completed stage.
        potential = self._potential(geo, sub_k)
        r_dense = jnp.where(active, potential - task.potential, 0.0)
        r_stage = completed_now.astype(jnp.float32)

        stage = task.stage + ended.astype(jnp.int32)
        next_k = jnp.minimum(stage, NUM_STAGES - 1)
        stage_budget = jnp.where(ended, self._budget(params, next_k, geo), task.stage_budget)
        starts = ended & (stage < NUM_STAGES) & (jnp.arange(NUM_STAGES) == stage)
        budgets = jnp.where(starts, stage_budget, task.budgets)
        next_potential = jnp.where(ended, self._potential(geo, params.sequence[next_k]), potential)
        t = task.t + 1
        nonfinite = task.nonfinite | bad

        task = TaskState(
            params=params, layout=task.layout, t=t, stage=stage,
            stage_step=jnp.where(ended, 0, stage_step),
            stage_budget=stage_budget,
            stage_energy=jnp.where(ended, 0.0, energy),
            speed_breach=jnp.where(ended, False, speed_breach),
            potential=next_potential,
            success=success, completed=completed, steps=steps, budgets=budgets,
            energy=energies,
            prev_action=a, drive=jnp.where(active, drive, task.drive), prev_frame=frame,
            nonfinite=nonfinite,
        )
        obs = self._obs(frame, prev_frame, geo, task)
        # the metrics' parts are those of the reward given (a lane that blew up gets none)
        r_dense = jnp.where(bad, 0.0, r_dense)
        r_stage = jnp.where(bad, 0.0, r_stage)
        reward = r_dense + r_stage
        done = (stage >= NUM_STAGES) | nonfinite | (t >= cfg.episode_length)
        metrics = self._metrics(task, r_dense, r_stage, hand_speed, f_wind)
        return state.replace(pipeline_state=SimState(new, task), obs=obs, reward=reward,
                             done=done.astype(jnp.float32), metrics=metrics)

    def lane_model(self, layout: Layout) -> mjx.Model:
        """``mjx_model`` with the drawer, button and door bases at ``layout``'s positions.

        Under ``vmap`` over lanes the model's ``body_pos`` becomes per lane (a (3, 3)
        update of a (nbody, 3) array per step); every other field stays shared. C MuJoCo
        pictures of a lane set the same rows (:func:`envs.render.render_frames`).
        """
        return self.mjx_model.replace(
            body_pos=self.mjx_model.body_pos.at[self._ids.base_bodies].set(base_positions(layout)))

    # -- helpers (all per lane) -----------------------------------------------------
    def _frame(self, data: mjx.Data) -> jax.Array:
        """(32,) current observation frame (layout in the module docstring)."""
        ids = self._ids
        opening = jnp.abs(data.xpos[ids.right_finger, 0] - data.xpos[ids.left_finger, 0])
        return jnp.concatenate([
            data.site_xpos[ids.tcp_site],
            jnp.clip(opening / 0.1, 0.0, 1.0)[None],
            data.site_xpos[ids.puck_site], data.xquat[ids.puck_body],
            data.site_xpos[ids.drawer_site], data.xquat[ids.drawer_body],
            data.site_xpos[ids.button_site], data.xquat[ids.button_body],
            data.site_xpos[ids.door_site], data.xquat[ids.door_body],
        ]).astype(jnp.float32)

    def _geometry(self, data: mjx.Data, layout: Layout) -> dict[str, jax.Array]:
        """Positions, joint states, goals and contact points the stage logic needs."""
        cfg, ids = self.config, self._ids
        hand = data.site_xpos[ids.tcp_site]
        puck = data.site_xpos[ids.puck_site]
        handle = data.site_xpos[ids.drawer_site]
        cap = data.site_xpos[ids.button_site]
        door_handle = data.site_xpos[ids.door_site]
        q_drawer = data.qpos[ids.drawer_qadr]
        q_button = data.qpos[ids.button_qadr]
        q_door = data.qpos[ids.door_qadr]
        c, s = jnp.cos(cfg.door_goal_angle), jnp.sin(cfg.door_goal_angle)
        hx, hy = DOOR_HANDLE_LOCAL
        door_goal = layout.door_base + jnp.array([hx * c - hy * s, hx * s + hy * c, DOOR_HANDLE_Z])
        cd, sd = jnp.cos(q_door), jnp.sin(q_door)
        gap = DOOR_GAP_OFFSET  # from the handle towards the panel, in the door frame
        goals = jnp.stack([
            layout.puck_goal.at[2].set(puck[2]),
            handle + jnp.array([0.0, q_drawer, 0.0]),
            cap + jnp.array([0.0, cfg.button_travel - q_button, 0.0]),
            door_goal,
        ])
        contacts = jnp.stack([
            puck - jnp.array([0.0, 0.05, 0.0]),
            handle - jnp.array([0.0, 0.03, 0.025]),
            cap - jnp.array([0.0, 0.02, 0.02]),
            door_handle + jnp.array([-gap * sd, gap * cd, 0.0]),
        ])
        button_needed = cfg.button_travel - cfg.success_button
        progress = jnp.stack([
            1.0 - jnp.clip(jnp.linalg.norm(goals[0, :2] - puck[:2]) / 0.25, 0.0, 1.0),
            1.0 - jnp.clip(q_drawer / cfg.drawer_open, 0.0, 1.0),
            jnp.clip(q_button / button_needed, 0.0, 1.0),
            jnp.clip(q_door / cfg.door_goal_angle, 0.0, 1.0),
        ])
        strokes = jnp.stack([
            jnp.linalg.norm(goals[0, :2] - puck[:2]),
            q_drawer,
            jnp.maximum(button_needed - q_button, 0.0),
            jnp.abs(DOOR_HANDLE_RADIUS * (cfg.door_goal_angle - q_door)),
        ])
        reached = jnp.stack([
            jnp.linalg.norm(goals[0, :2] - puck[:2]) <= cfg.success_puck,
            jnp.linalg.norm(goals[1] - handle) <= cfg.success_drawer,
            jnp.abs(goals[2, 1] - cap[1]) <= cfg.success_button,
            jnp.abs(goals[3, 0] - door_handle[0]) <= cfg.success_door,
        ])
        return dict(hand=hand, goals=goals, contacts=contacts, progress=progress,
                    strokes=strokes, reached=reached)

    def _potential(self, geo: dict[str, jax.Array], sub: jax.Array) -> jax.Array:
        """Shaping potential of sub-task ``sub`` in [0, 1]: 0.5 reach + 0.5 progress."""
        dist = jnp.linalg.norm(geo["contacts"][sub] - geo["hand"])
        reach = 1.0 - jnp.tanh(dist / 0.1)
        return (0.5 * reach + 0.5 * geo["progress"][sub]).astype(jnp.float32)

    def _budget(self, params: EnvParams, k: jax.Array, geo: dict[str, jax.Array]) -> jax.Array:
        """Time budget (steps) of stage k, from the path the hand has ahead of it now."""
        sub = params.sequence[k]
        path = jnp.linalg.norm(geo["contacts"][sub] - geo["hand"]) + geo["strokes"][sub]
        return dom.time_budget(self.config.domain, params.domain, params.omega[k], path,
                               self.config.dt)

    def _obs(self, frame, prev_frame, geo, task: TaskState) -> jax.Array:
        k = jnp.minimum(task.stage, NUM_STAGES - 1)
        onehot = jax.nn.one_hot(task.params.sequence[k], NUM_STAGES) * (task.stage < NUM_STAGES)
        return jnp.concatenate([frame, prev_frame, geo["goals"].reshape(-1), onehot]).astype(
            jnp.float32)

    def _metrics(self, task: TaskState, r_dense, r_stage, hand_speed, f_wind) -> dict[str, Any]:
        m = {
            "stages_completed": jnp.sum(task.completed).astype(jnp.float32),
            # stages whose goal was reached, within the domain's constraint or not (so
            # stages_reached - stages_completed is what the constraint cost)
            "stages_reached": jnp.sum(task.success).astype(jnp.float32),
            "stage": task.stage.astype(jnp.float32),
            "reward_dense": jnp.asarray(r_dense, jnp.float32),
            "reward_stage": jnp.asarray(r_stage, jnp.float32),
            "hand_speed": jnp.asarray(hand_speed, jnp.float32),
            "wind_force": jnp.asarray(f_wind, jnp.float32),
            "nonfinite": task.nonfinite.astype(jnp.float32),
        }
        for i in range(NUM_STAGES):
            m[f"stage{i}_success"] = task.success[i].astype(jnp.float32)
            m[f"stage{i}_completed"] = task.completed[i].astype(jnp.float32)
            m[f"stage{i}_steps"] = task.steps[i].astype(jnp.float32)
            m[f"stage{i}_energy"] = task.energy[i]
            m[f"stage{i}_budget"] = task.budgets[i].astype(jnp.float32)
        return m


# Layout randomization at reset: uniform (x, y) between the two corners, world frame;
# the puck goal's x is relative to the puck's, its y absolute.
LAYOUT_RANGES = {
    "puck": ((0.31, 0.54), (0.39, 0.60)),
    "puck_goal": ((-0.03, 0.80), (0.03, 0.84)),
    "drawer_base": ((0.08, 0.88), (0.16, 0.92)),
    "button_base": ((-0.11, 0.91), (-0.03, 0.95)),
    "door_base": ((-0.48, 0.88), (-0.42, 0.92)),
}

# Door geometry in the door body's frame (must match assets/multistage.xml).
DOOR_HANDLE_LOCAL = (0.22, -0.05)
DOOR_HANDLE_Z = 0.15
DOOR_HANDLE_RADIUS = float(np.hypot(*DOOR_HANDLE_LOCAL))
DOOR_GAP_OFFSET = 0.035


BASE_BODIES = ("drawer_base", "button_base", "door_base")
"""The bodies whose ``body_pos`` comes from the lane's :class:`Layout`, in this order."""


def base_positions(layout: Layout) -> jax.Array:
    """(..., 3, 3) positions of :data:`BASE_BODIES` in ``layout`` (any leading axes)."""
    return jnp.stack([layout.drawer_base, layout.button_base, layout.door_base], axis=-2)


class _ModelIds:
    """MuJoCo ids and qpos addresses, looked up once."""

    def __init__(self, m: mujoco.MjModel):
        body = lambda n: m.body(n).id
        site = lambda n: m.site(n).id
        qadr = lambda n: int(m.joint(n).qposadr[0])
        mocap = lambda n: int(m.body(n).mocapid[0])
        self.hand_body = body("hand")
        self.right_finger, self.left_finger = body("right_finger"), body("left_finger")
        self.puck_body, self.drawer_body = body("puck"), body("drawer")
        self.button_body, self.door_body = body("button"), body("door")
        self.tcp_site, self.puck_site = site("tcp"), site("puck")
        self.drawer_site, self.button_site = site("drawer_handle"), site("button_cap")
        self.door_site = site("door_handle")
        self.arm_qadr = np.array([qadr(f"right_j{i}") for i in range(7)])
        self.puck_qadr = np.array([qadr("puck_x"), qadr("puck_y")])
        self.drawer_qadr = qadr("drawer_slide")
        self.button_qadr = qadr("button_slide")
        self.door_qadr = qadr("door_hinge")
        self.mocap_hand, self.mocap_goal = mocap("mocap"), mocap("puck_goal")
        self.base_bodies = np.array([body(n) for n in BASE_BODIES])  # base_positions' rows


# A Sawyer posture near the start pose; the settle below refines it.
_ARM_GUESS = np.array([0.591, -1.264, 1.11, 1.925, -0.309, 1.096, 2.0])


def _settled_qpos(m: mujoco.MjModel, ids: _ModelIds, hand_init: np.ndarray) -> np.ndarray:
    """Arm posture with the hand at ``hand_init``, settled once in C MuJoCo.

    Meta-World settles the arm for 50 frame skips at every reset; doing it once here and
    starting every lane from the result saves that work in every reset on the device.
    """
    d = mujoco.MjData(m)
    d.qpos[ids.arm_qadr] = _ARM_GUESS
    d.ctrl[:] = [-1.0, 1.0]
    mujoco.mj_forward(m, d)
    start = d.site_xpos[ids.tcp_site].copy()
    n = int(round(3.0 / m.opt.timestep))
    for i in range(n):
        alpha = min(1.0, i / (0.5 * n))
        d.mocap_pos[ids.mocap_hand] = (1 - alpha) * start + alpha * hand_init
        mujoco.mj_step(m, d)
    err = np.linalg.norm(d.site_xpos[ids.tcp_site] - hand_init)
    if err > 1e-3:
        raise RuntimeError(f"arm failed to settle at hand_init {hand_init} (error {err:.4f} m)")
    qpos = d.qpos.copy()
    qpos[ids.puck_qadr] = 0.0
    return qpos


def make(sequence="puck-drawer-button-door", domain="speed", omega=4.0,
         config: Optional[EnvConfig] = None) -> MultiStageEnv:
    """A brax Env for one task and domain.

    Args:
      sequence: e.g. ``'puck-door-button-drawer'`` (any order of the four sub-tasks).
      domain: ``'speed'``, ``'energy'`` or ``'wind'``.
      omega: one float in [0, 8] for all stages, four floats, or ``'2-6-2-6'``.
      config: EnvConfig; ``default_config()`` if None.

    Raises:
      ValueError: unknown or repeated sub-task, unknown domain, omega out of range or
        of the wrong length.
    """
    return MultiStageEnv(make_params(sequence, domain, omega), config)
