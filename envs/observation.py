"""What the env shows: the policy's 80-float observation and the critics' privileged state.

Observation (``OBS_SIZE`` = 80 floats, named parts in :data:`OBS_SLICES`):
  [0:3]   hand (tool centre point) xyz
  [3]     gripper opening, clip(|x_right - x_left| / 0.1, 0, 1)
  [4:11]  puck position, quaternion
  [11:18] drawer handle position, drawer quaternion
  [18:25] button cap front position, button quaternion
  [25:32] door handle position, door quaternion
  [32:64] the previous step's [0:32]
  [64:76] goals: puck goal, drawer handle closed, button cap pressed, door handle open
  [76:80] one-hot of the active stage's sub-task (zeros once all stages are over)

Privileged state (``PRIVILEGED_SIZE`` floats, named parts in :data:`PRIVILEGED_SLICES`):
the stage machine's book-keeping that the reward depends on and the observation does not
show, so that (observation, privileged state) is Markov for the reward. It is for
critics (asymmetric actor-critic); policies and datasets see the observation only. It is
a pure function of ``State.pipeline_state`` (:meth:`envs.MultiStageEnv.privileged_state`),
so it stays right across brax's ``AutoResetWrapper``, which swaps ``pipeline_state`` and
``obs`` but no ``info`` entry. Of the active stage k (stage 3's values once all four are
over, where the time fields are 0):
  stage_time_used (1)  steps spent in stage k over its time budget, in [0, 1)
  stage_time_left (1)  seconds left of stage k's budget: (budget - steps) * dt
  speed_breach (1)     1 once the hand broke stage k's speed cap (latched for the stage;
                       set in the speed domain only)
  speed_checked (1)    1 once stage k's grace is over: the next step's hand speed is
                       checked against the cap (in the speed domain)
  speed_limit (1)      m/s: the speed cap of stage k's omega times 1 + speed_tolerance,
                       above which a checked step breaches (in the speed domain)
  energy_used (1)      energy spent in stage k over the capacity of its omega (counts in
                       the energy domain; above 1 the stage cannot complete)
  drive (3)            the low-passed xyz command the next step's energy is charged on
  stage_omega (1)      stage k's omega / 8
  wind_force (1)       the wind force the next step applies, over DomainConfig.wind_force
                       (0 outside the wind domain)
  episode_time (1)     env steps since reset over EnvConfig.episode_length (the gusts'
                       schedule and the episode's time limit run on it)
  stage (5)            one-hot of the active stage 0..3, or 4 once all are over
  domain (3)           one-hot of the domain (speed, energy, wind)
  sequence (16)        one-hot of each stage's sub-task: [4 * stage + sub-task id]
  omega (4)            each stage's omega / 8
  completed (4)        1 for each stage completed so far
  hand_target_offset (3)  the mocap target minus the hand (metres): how far the weld
                       pulls the hand, which lags its target
  nonfinite (1)        1 once the physics went non-finite (the episode has ended)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx

from envs import domains as dom
from envs.scene import EnvConfig, ModelIds
from envs.tasks import DOMAINS, NUM_STAGES, OMEGA_MAX, SUBTASKS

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

_PRIVILEGED_FIELDS = (
    ("stage_time_used", 1), ("stage_time_left", 1), ("speed_breach", 1),
    ("speed_checked", 1), ("speed_limit", 1), ("energy_used", 1), ("drive", 3),
    ("stage_omega", 1), ("wind_force", 1), ("episode_time", 1), ("stage", NUM_STAGES + 1),
    ("domain", len(DOMAINS)), ("sequence", NUM_STAGES * len(SUBTASKS)), ("omega", NUM_STAGES),
    ("completed", NUM_STAGES), ("hand_target_offset", 3), ("nonfinite", 1),
)


def _slices(fields) -> dict[str, slice]:
    out, start = {}, 0
    for name, size in fields:
        out[name] = slice(start, start + size)
        start += size
    return out


PRIVILEGED_SLICES: dict[str, slice] = _slices(_PRIVILEGED_FIELDS)
"""Named parts of the privileged state (module docstring)."""
PRIVILEGED_SIZE = sum(size for _, size in _PRIVILEGED_FIELDS)


def frame(ids: ModelIds, data: mjx.Data) -> jax.Array:
    """(32,) current observation frame (layout in the module docstring)."""
    opening = jnp.abs(data.xpos[ids.right_finger, 0] - data.xpos[ids.left_finger, 0])
    return jnp.concatenate([
        data.site_xpos[ids.tcp_site],
        jnp.clip(opening / 0.1, 0.0, 1.0)[None],
        data.site_xpos[ids.puck_site], data.xquat[ids.puck_body],
        data.site_xpos[ids.drawer_site], data.xquat[ids.drawer_body],
        data.site_xpos[ids.button_site], data.xquat[ids.button_body],
        data.site_xpos[ids.door_site], data.xquat[ids.door_body],
    ]).astype(jnp.float32)


def observation(frame_now: jax.Array, prev_frame: jax.Array, geo: dict[str, jax.Array],
                task) -> jax.Array:
    """(80,) observation from the frames, the goals of ``envs.stages.geometry`` and the
    stage machine (whose active sub-task is one-hot)."""
    k = jnp.minimum(task.stage, NUM_STAGES - 1)
    onehot = jax.nn.one_hot(task.params.sequence[k], NUM_STAGES) * (task.stage < NUM_STAGES)
    return jnp.concatenate([frame_now, prev_frame, geo["goals"].reshape(-1), onehot]).astype(
        jnp.float32)


def privileged_state(cfg: EnvConfig, ids: ModelIds, data: mjx.Data, task) -> jax.Array:
    """(PRIVILEGED_SIZE,) float32 privileged state of one lane (module docstring)."""
    dcfg, params = cfg.domain, task.params
    active = task.stage < NUM_STAGES
    k = jnp.minimum(task.stage, NUM_STAGES - 1)
    omega_k = params.omega[k]
    budget = jnp.maximum(task.stage_budget, 1).astype(jnp.float32)
    wind_scale = dcfg.wind_force if dcfg.wind_force != 0 else 1.0
    parts = {
        "stage_time_used": jnp.where(active, task.stage_step / budget, 0.0),
        "stage_time_left": jnp.where(active, (task.stage_budget - task.stage_step) * cfg.dt, 0.0),
        "speed_breach": task.speed_breach,
        "speed_checked": active & (task.stage_step >= cfg.speed_grace_steps),
        "speed_limit": dom.speed_cap(dcfg, omega_k) * (1.0 + cfg.speed_tolerance),
        "energy_used": task.stage_energy / dom.energy_capacity(dcfg, omega_k),
        "drive": task.drive,
        "stage_omega": omega_k / OMEGA_MAX,
        "wind_force": dom.wind_force(dcfg, params.domain, omega_k, task.t) / wind_scale,
        "episode_time": task.t / cfg.episode_length,
        "stage": jax.nn.one_hot(task.stage, NUM_STAGES + 1),
        "domain": jax.nn.one_hot(params.domain, len(DOMAINS)),
        "sequence": jax.nn.one_hot(params.sequence, len(SUBTASKS)).reshape(-1),
        "omega": params.omega / OMEGA_MAX,
        "completed": task.completed,
        "hand_target_offset": data.mocap_pos[ids.mocap_hand] - data.site_xpos[ids.tcp_site],
        "nonfinite": task.nonfinite,
    }
    out = [jnp.reshape(jnp.asarray(parts[name], jnp.float32), (size,))
           for name, size in _PRIVILEGED_FIELDS]
    return jnp.concatenate(out)
