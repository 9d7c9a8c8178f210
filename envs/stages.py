"""The stage machine of the multi-stage env: what each sub-task needs, when a stage ends,
whether it counts, and the reward (all per lane, pure jnp).

A lane works through the four stages of its sequence in order. Stage ``k`` ends when its
sub-task reaches its goal or its time budget (fixed when it begins, from the path the
hand has ahead of it) runs out. It *completes*, earning +1, when it reached its goal
within the budget and within the domain's constraint: in the speed domain no latched
breach of the hand-speed cap (after ``EnvConfig.speed_grace_steps``), in the energy
domain the stage's energy within the capacity (``envs.domains``). Between those events
the reward is the difference of a shaping potential of the active sub-task.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from envs import domains as dom
from envs.scene import DOOR_GAP_OFFSET, DOOR_HANDLE_LOCAL, DOOR_HANDLE_RADIUS, DOOR_HANDLE_Z
from envs.scene import EnvConfig, Layout, ModelIds
from envs.tasks import NUM_STAGES, EnvParams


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


def geometry(cfg: EnvConfig, ids: ModelIds, data: mjx.Data, layout: Layout) -> dict[str, jax.Array]:
    """Positions, joint states, goals and contact points the stage logic needs."""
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


def potential(geo: dict[str, jax.Array], sub: jax.Array) -> jax.Array:
    """Shaping potential of sub-task ``sub`` in [0, 1]: 0.5 reach + 0.5 progress."""
    dist = jnp.linalg.norm(geo["contacts"][sub] - geo["hand"])
    reach = 1.0 - jnp.tanh(dist / 0.1)
    return (0.5 * reach + 0.5 * geo["progress"][sub]).astype(jnp.float32)


def budget(cfg: EnvConfig, params: EnvParams, k: jax.Array, geo: dict[str, jax.Array]) -> jax.Array:
    """Time budget (steps) of stage k, from the path the hand has ahead of it now."""
    sub = params.sequence[k]
    path = jnp.linalg.norm(geo["contacts"][sub] - geo["hand"]) + geo["strokes"][sub]
    return dom.time_budget(cfg.domain, params.domain, params.omega[k], path, cfg.dt)


def initial_task(cfg: EnvConfig, params: EnvParams, layout: Layout, frame: jax.Array,
                 geo: dict[str, jax.Array], action_size: int) -> TaskState:
    """The stage machine at reset: stage 0 begins with its budget from ``geo``."""
    stage0 = jnp.int32(0)
    budget0 = budget(cfg, params, stage0, geo)
    return TaskState(
        params=params,
        layout=layout,
        t=jnp.int32(0),
        stage=stage0,
        stage_step=jnp.int32(0),
        stage_budget=budget0,
        stage_energy=jnp.float32(0),
        speed_breach=jnp.bool_(False),
        potential=potential(geo, params.sequence[0]),
        success=jnp.zeros(NUM_STAGES, bool),
        completed=jnp.zeros(NUM_STAGES, bool),
        steps=jnp.zeros(NUM_STAGES, jnp.int32),
        budgets=jnp.zeros(NUM_STAGES, jnp.int32).at[0].set(budget0),
        energy=jnp.zeros(NUM_STAGES, jnp.float32),
        prev_action=jnp.zeros(action_size, jnp.float32),
        drive=jnp.zeros(3, jnp.float32),
        prev_frame=frame,
        nonfinite=jnp.bool_(False),
    )


def advance(cfg: EnvConfig, task: TaskState, a: jax.Array, geo: dict[str, jax.Array],
            frame: jax.Array, hand_speed: jax.Array, bad: jax.Array):
    """One step of the stage machine after the physics step.

    Args:
      task: the stage machine before the step.
      a: (4,) the clipped action of the step.
      geo: :func:`geometry` of the state after the step.
      frame: (32,) observation frame after the step.
      hand_speed: () the hand's speed over the step (m/s).
      bad: () the physics went non-finite in this step.

    Returns:
      (the stage machine after the step, the dense shaping reward, the stage reward (1 for
      a stage completed in this step)); both rewards are before the non-finite mask.
    """
    dcfg, params = cfg.domain, task.params
    k = jnp.minimum(task.stage, NUM_STAGES - 1)
    active = task.stage < NUM_STAGES
    omega_k = params.omega[k]
    sub_k = params.sequence[k]
    reached = geo["reached"][sub_k] & active
    stage_step = task.stage_step + active.astype(jnp.int32)
    # Energy is charged on the drive, the low-passed command (envs.domains): step-to-step
    # noise in the actions, which any learned policy has, would otherwise dominate it
    # (i.i.d. noise of 0.01 action units on raw command changes alone exceeds the capacity
    # at omega <= 4). The hand-over (a stage's first action) restarts the drive at that
    # action and is not charged: a stage after a fast one would otherwise pay for braking
    # it, which at omega 0 after omega 8 alone exceeds the capacity (energy's analogue of
    # the speed grace).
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
    pot = potential(geo, sub_k)
    r_dense = jnp.where(active, pot - task.potential, 0.0)
    r_stage = completed_now.astype(jnp.float32)

    stage = task.stage + ended.astype(jnp.int32)
    next_k = jnp.minimum(stage, NUM_STAGES - 1)
    stage_budget = jnp.where(ended, budget(cfg, params, next_k, geo), task.stage_budget)
    starts = ended & (stage < NUM_STAGES) & (jnp.arange(NUM_STAGES) == stage)
    budgets = jnp.where(starts, stage_budget, task.budgets)
    next_potential = jnp.where(ended, potential(geo, params.sequence[next_k]), pot)
    task = TaskState(
        params=params, layout=task.layout, t=task.t + 1, stage=stage,
        stage_step=jnp.where(ended, 0, stage_step),
        stage_budget=stage_budget,
        stage_energy=jnp.where(ended, 0.0, energy),
        speed_breach=jnp.where(ended, False, speed_breach),
        potential=next_potential,
        success=success, completed=completed, steps=steps, budgets=budgets,
        energy=energies,
        prev_action=a, drive=jnp.where(active, drive, task.drive), prev_frame=frame,
        nonfinite=task.nonfinite | bad,
    )
    return task, r_dense, r_stage


def terminated(task: TaskState) -> jax.Array:
    """() bool: the episode ended by itself (every stage over, or the physics blew up)."""
    return (task.stage >= NUM_STAGES) | task.nonfinite


def metrics(task: TaskState, r_dense, r_stage, hand_speed, f_wind) -> dict[str, Any]:
    """``State.metrics`` of a lane (floats; the rewards are the parts of the reward given)."""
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
