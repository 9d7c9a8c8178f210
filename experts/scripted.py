"""Scripted multi-stage expert: Meta-World-style waypoint controllers, domain-aware.

Each sub-task has a waypoint controller (after Meta-World's scripted policies): the
xyz action is a P-controller ``p * (target - hand)`` towards a waypoint chosen from
the observation, with a lift towards a clearance height while the hand is far from
the contact point so that it never sweeps through another object. The multi-stage
expert runs the controller of the active stage's sub-task.

Domain awareness (the expert knows the lane's domain and omega, as the paper's
heuristic experts do):
* speed: the commanded speed stays at 90% of the stage's cap, so the measured hand
  speed never breaches it while the stage finishes well within its budget;
* energy: the speed is 90% of the energy budget's nominal speed and the action is
  rate-limited (|a_t - a_{t-1}| <= a_max / 8): a smooth profile whose squared action
  changes fit the capacity. A stage's first action is limited as if from rest (the
  env does not charge that hand-over), so each stage starts like the first;
* wind: the known admittance drift of the current gust is subtracted from the action.

What it reads: the observation (hand, objects, goals, active sub-task) and, from the
privileged task state, the domain, the active stage's omega, the episode step (for
the wind schedule) and the previous action.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from brax.envs.base import State

from envs import domains as dom
from envs.multistage import (
    DOOR_GAP_OFFSET,
    DOOR_HANDLE_LOCAL,
    NUM_STAGES,
    OBS_SLICES,
    EnvConfig,
    TaskState,
)


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    gain: float = 15.0  # P gain on the hand position error (action units per metre)
    speed_fraction: float = 0.9  # fraction of the cap / nominal speed the expert uses
    wind_max_action: float = 0.6  # norm of the nominal action in the wind domain
    jerk_steps: float = 8.0  # energy domain: steps to reach full speed from rest
    clear_z: float = 0.20  # clearance height while travelling between objects
    door_clear_z: float = 0.26  # clearance over the door handle


def _lift(target: jax.Array, hand: jax.Array, clear_z: float, near: float,
          ramp: float) -> jax.Array:
    """Raises the waypoint towards ``clear_z`` while the hand is far from it in xy."""
    e = jnp.linalg.norm(target[:2] - hand[:2])
    w = jnp.clip((e - near) / ramp, 0.0, 1.0)
    z = target[2] + w * jnp.maximum(clear_z - target[2], 0.0)
    return target.at[2].set(z)


def _push_along_y(hand: jax.Array, part: jax.Array, push_y: jax.Array, cfg: ExpertConfig, *,
                  dz: float, standoff: float, x_tol: float, y_clear: float) -> jax.Array:
    """Waypoint that lines the hand up ``standoff`` in front (-y) of ``part``, ``dz`` below
    it, then pushes along +y to ``push_y`` once aligned within ``x_tol`` (and 2 cm in z)."""
    z = part[2] + dz
    front = jnp.array([part[0], part[1] - standoff, z])
    aligned = ((jnp.abs(hand[0] - part[0]) < x_tol) & (jnp.abs(hand[2] - z) < 0.02)
               & (hand[1] < part[1] - y_clear))
    push = jnp.array([part[0], push_y, z])
    return jnp.where(aligned, push, _lift(front, hand, cfg.clear_z, 0.01, 0.05))


def _rot(theta: jax.Array, v) -> jax.Array:
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def waypoints(obs: jax.Array, cfg: ExpertConfig) -> jax.Array:
    """(4, 3) hand waypoint of each sub-task's controller for this observation."""
    hand = obs[OBS_SLICES["hand"]]

    # puck: line up behind the puck on the puck->goal line, descend, push through it.
    puck, goal = obs[OBS_SLICES["puck_pos"]], obs[OBS_SLICES["puck_goal"]]
    d = goal[:2] - puck[:2]
    d = d / jnp.maximum(jnp.linalg.norm(d), 1e-6)
    rel = puck[:2] - hand[:2]
    along = rel @ d
    lateral = jnp.abs(rel[0] * d[1] - rel[1] * d[0])
    pushing = (lateral < 0.02) & (along > 0.03) & (along < 0.08) & (hand[2] < 0.05)
    behind = jnp.concatenate([puck[:2] - 0.06 * d, jnp.array([0.02])])
    push = jnp.concatenate([puck[:2] - 0.02 * d, jnp.array([0.02])])
    w_puck = jnp.where(pushing, push, _lift(behind, hand, cfg.clear_z, 0.01, 0.05))

    # drawer: line up in front of the handle, push it in past its closed position. The
    # fingertips ride 2.5 cm below the handle's axis so that their straight part, not
    # their rounded end, meets it.
    handle, dgoal = obs[OBS_SLICES["drawer_handle_pos"]], obs[OBS_SLICES["drawer_goal"]]
    w_drawer = _push_along_y(hand, handle, dgoal[1] - 0.02, cfg, dz=-0.025, standoff=0.045,
                             x_tol=0.03, y_clear=0.015)

    # button: line up in front of the cap, press it to its goal.
    cap, bgoal = obs[OBS_SLICES["button_cap_pos"]], obs[OBS_SLICES["button_goal"]]
    w_button = _push_along_y(hand, cap, bgoal[1], cfg, dz=-0.02, standoff=0.05, x_tol=0.015,
                             y_clear=0.005)

    # door: come down into the gap behind the handle, then pull it round the hinge.
    dh, q = obs[OBS_SLICES["door_handle_pos"]], obs[OBS_SLICES["door_quat"]]
    theta = 2.0 * jnp.arctan2(q[3], q[0])
    base = dh[:2] - _rot(theta, DOOR_HANDLE_LOCAL)
    gap = dh[:2] + _rot(theta, (0.0, DOOR_GAP_OFFSET))
    e = jnp.linalg.norm(hand[:2] - gap)
    pulling = (hand[2] < 0.18) & (e < 0.03)
    r = gap - base
    ahead = base + _rot(-0.4, r)
    pull = jnp.concatenate([ahead, jnp.array([dh[2]])])
    approach = jnp.concatenate([gap, jnp.where(e > 0.012, cfg.door_clear_z, dh[2])[None]])
    w_door = jnp.where(pulling, pull, approach)

    return jnp.stack([w_puck, w_drawer, w_button, w_door])


def expert_action(obs: jax.Array, task: TaskState, env_config: EnvConfig,
                  cfg: ExpertConfig = ExpertConfig()) -> jax.Array:
    """(4,) expert action for one lane.

    Args:
      obs: (80,) observation.
      task: the lane's TaskState (domain, omega, stage, t and previous action).
    """
    dcfg = env_config.domain
    k = jnp.minimum(task.stage, NUM_STAGES - 1)
    sub = task.params.sequence[k]
    omega = task.params.omega[k]
    domain = task.params.domain
    hand = obs[OBS_SLICES["hand"]]
    target = waypoints(obs, cfg)[sub]

    to_action = env_config.dt / env_config.action_scale  # (m/s) -> action units
    speed = jnp.select(
        [domain == dom.SPEED, domain == dom.ENERGY],
        [dom.speed_cap(dcfg, omega), dom.nominal_speed(dcfg, domain, omega)],
        cfg.wind_max_action / to_action,
    )
    a_max = cfg.speed_fraction * speed * to_action
    a = cfg.gain * (target - hand)
    a = a * jnp.minimum(1.0, a_max / jnp.maximum(jnp.linalg.norm(a), 1e-9))

    f = dom.wind_force(dcfg, domain, omega, task.t)
    a = a - jnp.array([f * env_config.dt / (dcfg.wind_admittance * env_config.action_scale),
                       0.0, 0.0])

    handover = (task.stage_step == 0) & (task.stage > 0)  # uncharged: restart from rest
    prev = jnp.where(handover, 0.0, task.prev_action[:3])
    da = a - prev
    jerk = a_max / cfg.jerk_steps
    da = da * jnp.minimum(1.0, jerk / jnp.maximum(jnp.linalg.norm(da), 1e-9))
    a = jnp.where(domain == dom.ENERGY, prev + da, a)

    a = jnp.clip(a, -1.0, 1.0)
    return jnp.concatenate([a, jnp.ones(1)]).astype(jnp.float32)


def make_expert(env_config: EnvConfig, cfg: ExpertConfig = ExpertConfig()):
    """A policy ``state -> action`` for one lane (vmap it for a batch)."""

    def policy(state: State) -> jax.Array:
        return expert_action(state.obs, state.pipeline_state.task, env_config, cfg)

    return policy
