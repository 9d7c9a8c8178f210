"""On-device generation of expert trajectories: many lanes in one jitted program.

:func:`make_collector` returns ``collect(keys, params, expert_omega) -> Rollout``: every
lane resets with its own params, the scripted expert acts, and the per-step record
(observations, actions, rewards, stage, ...) is written into fixed-size device buffers.
The episode loop is a ``lax.while_loop`` over chunks of ``lax.scan`` that stops once every
lane is done, so a batch whose slowest lane needs 1,500 steps does not run 3,000.

Lanes are split over every device of the run (:mod:`duskill_base.lanes`, ``jax.shard_map``;
every process's, in a run of several) and each device maps its share with ``jax.lax.map(..., batch_size=lanes_per_call)``: all its
lanes in one ``vmap`` on a GPU; one lane at a time on a CPU, where MJX under ``vmap`` is
about 20 times slower per lane than a single lane.

``collect(..., slots=W)`` schedules a device's lanes as a queue instead: W episodes at a
time, a free slot taking the next lane every ``refill_chunk`` steps, so that finished
lanes stop costing a lane-step each (lockstep simulates about twice the steps the
episodes need when their lengths spread as the dataset suite's do). :func:`fetch_rollout`
copies a record to the host without the steps after each episode's end.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from duskill_base import xla
from duskill_base.lanes import map_lanes, select_lanes, shard_map_local, to_host
from envs import MultiStageEnv
from envs.tasks import EnvParams
from experts.scripted import ExpertConfig, expert_action


@struct.dataclass
class Rollout:
    """Device record of a batch of expert episodes (B lanes, T = max_steps).

    Attributes:
      observations: (B, T + 1, 80) float32, obs_0 .. obs_T.
      actions: (B, T, 4) float32.
      rewards: (B, T) float32.
      valid: (B, T) bool, the step belongs to the episode (a prefix).
      stage: (B, T) int8, active stage before the step (4 = all stages over).
      subtask: (B, T) int8, sub-task id of that stage, -1 when none.
      omega: (B, T) float32, omega of that stage.
      lengths: (B,) int32, valid steps.
      stages_completed: (B,) int8, the episode's achieved reward (0..4).
      nonfinite: (B,) bool, the physics went non-finite.
    """

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    valid: jax.Array
    stage: jax.Array
    subtask: jax.Array
    omega: jax.Array
    lengths: jax.Array
    stages_completed: jax.Array
    nonfinite: jax.Array


@dataclasses.dataclass(frozen=True)
class HostRollout:
    """A :class:`Rollout` on the host holding only each lane's own steps, back to back.

    Lane k's steps are rows ``[step_start[k], step_start[k] + lengths[k])`` of the per-step
    arrays and its observations rows ``[obs_start[k], obs_start[k] + lengths[k] + 1)``
    (obs_0 .. obs_len); :meth:`lane` returns them as views. Everything after an episode's
    end (``valid`` is False there) is left out, so the copy from the device moves about
    half the bytes of the padded (B, T, ...) record.

    Attributes:
      observations: (sum(lengths + 1), 80) float32.
      actions: (sum(lengths), 4) float32.
      rewards, omega: (sum(lengths),) float32.
      stage, subtask: (sum(lengths),) int8.
      lengths: (B,) int32; stages_completed: (B,) int8; nonfinite: (B,) bool.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    stage: np.ndarray
    subtask: np.ndarray
    omega: np.ndarray
    lengths: np.ndarray
    stages_completed: np.ndarray
    nonfinite: np.ndarray

    @functools.cached_property  # lane() is called once per lane: not O(B) each time
    def step_start(self) -> np.ndarray:
        return np.cumsum(self.lengths) - self.lengths

    @functools.cached_property
    def obs_start(self) -> np.ndarray:
        return np.cumsum(self.lengths + 1) - (self.lengths + 1)

    def lane(self, k: int) -> dict:
        """Lane k's per-step arrays (views): observations (len + 1, 80), the rest (len, ...)."""
        n = int(self.lengths[k])
        s, o = int(self.step_start[k]), int(self.obs_start[k])
        steps = {name: getattr(self, name)[s:s + n]
                 for name in ("actions", "rewards", "stage", "subtask", "omega")}
        return dict(observations=self.observations[o:o + n + 1], **steps)


PACK_CHUNKS = 64
"""Pieces of each packed buffer: only the pieces that hold steps are copied to the host
(at most 1/64 of the padded size in excess), with no compile per call (the pieces have
fixed shapes, so a new episode length does not trace a new slice)."""


@jax.jit
def _pack(out: Rollout):
    """Every lane's valid rows, back to back, each buffer split into PACK_CHUNKS pieces:
    (observations, floats = [actions, reward, omega] (6), ints = [stage, subtask] (2))."""
    n = out.lengths

    def packed(x, extra):  # x: (B, T', ...) -> PACK_CHUNKS pieces of its first sum(n + extra) rows
        b, t = x.shape[:2]
        rows = n + extra
        start = jnp.cumsum(rows) - rows
        size = -(-b * t // PACK_CHUNKS) * PACK_CHUNKS
        keep = jnp.arange(t)[None] < rows[:, None]
        dest = jnp.where(keep, start[:, None] + jnp.arange(t)[None], size)  # size: dropped
        flat = jnp.zeros((size,) + x.shape[2:], x.dtype).at[dest.reshape(-1)].set(
            x.reshape((b * t,) + x.shape[2:]), mode="drop")
        return tuple(jnp.split(flat, PACK_CHUNKS))

    floats = jnp.concatenate([out.actions, out.rewards[..., None], out.omega[..., None]], -1)
    ints = jnp.stack([out.stage, out.subtask], -1)
    return packed(out.observations, 1), packed(floats, 0), packed(ints, 0)


def fetch_rollout(out: Rollout) -> HostRollout:
    """Copies a device :class:`Rollout` to the host without its padding (see
    :class:`HostRollout`): the per-lane scalars first, then only the pieces of the packed
    buffers that hold steps. In a run of several processes every process gets every lane
    (:func:`duskill_base.lanes.to_host`), so call it on all of them."""
    lengths, stages, nonfinite = to_host((out.lengths, out.stages_completed, out.nonfinite))
    lengths = np.asarray(lengths, np.int32)
    obs, floats, ints = _pack(out)

    def get(pieces, total):
        per = pieces[0].shape[0]
        need = pieces[:max(1, -(-total // per))]
        return np.concatenate(to_host(list(need)), axis=0)[:total]

    steps = int(lengths.sum())
    obs = get(obs, steps + len(lengths))
    floats, ints = get(floats, steps), get(ints, steps)
    return HostRollout(observations=obs, actions=floats[:, :4], rewards=floats[:, 4],
                       omega=floats[:, 5], stage=ints[:, 0], subtask=ints[:, 1],
                       lengths=lengths, stages_completed=np.asarray(stages),
                       nonfinite=np.asarray(nonfinite))


@dataclasses.dataclass(frozen=True)
class CollectorConfig:
    max_steps: Optional[int] = None  # None: the env's episode length
    chunk: int = 100  # env steps per scan chunk between "all done?" checks
    lanes_per_call: Optional[int] = None  # lax.map batch per device; None: all (GPU) or 1 (CPU)
    refill_chunk: int = 20  # queue schedule: env steps between refills of the free slots

    def __post_init__(self):
        if self.chunk < 1 or self.refill_chunk < 1:
            raise ValueError(f"CollectorConfig.chunk and refill_chunk must be >= 1, got "
                             f"{self.chunk} and {self.refill_chunk}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"CollectorConfig.max_steps must be >= 1, got {self.max_steps}")


def run_until_done(step, carry, max_steps: int, chunk: int, state_of=lambda c: c):
    """Runs ``step`` ((carry, None) -> (carry, None)) in ``lax.scan`` chunks of ``chunk``
    steps inside a ``lax.while_loop`` until the episode of ``state_of(carry)`` (a brax
    State of the multi-stage env) is done or has run ``max_steps`` steps; returns the carry.
    The loop shared by every per-lane episode of this project (the episode runner, the
    method evaluator, the benchmarks)."""

    def cond(c):
        s = state_of(c)
        return (s.done == 0) & (s.pipeline_state.task.t < max_steps)

    def body(c):
        return jax.lax.scan(step, c, None, length=chunk)[0]

    return jax.lax.while_loop(cond, body, carry)


def step_unless_done(env: MultiStageEnv, state, action):
    """``env.step``, except that a lane whose episode is over keeps its final state."""
    return select_lanes(state.done == 0, env.step(state, action), state)


def expert_step(env: MultiStageEnv, state, expert_omega: jax.Array,
                expert_cfg: ExpertConfig = ExpertConfig()):
    """One step of the expert believing in ``expert_omega`` (4,); returns (state, action)."""
    task = state.pipeline_state.task
    belief = task.replace(params=task.params.replace(omega=expert_omega))
    action = expert_action(state.obs, belief, env.config, expert_cfg)
    return step_unless_done(env, state, action), action


def make_collector(env: MultiStageEnv, cfg: CollectorConfig = CollectorConfig(),
                   expert_cfg: ExpertConfig = ExpertConfig()):
    """Returns a jitted ``collect(keys (B, 2), params (B lanes), expert_omega (B, 4))``.

    ``expert_omega`` is the omega the expert believes in (equal to ``params.omega`` for
    the matched expert; anything else for the domain-shift matrix).
    """
    max_steps = cfg.max_steps or env.episode_length
    chunk = min(cfg.chunk, max_steps)
    n_chunks = -(-max_steps // chunk)
    horizon = n_chunks * chunk

    def one_lane(key, params, expert_omega):
        s0 = env.reset_with_params(key, params)
        obs_buf = jnp.zeros((horizon + 1, s0.obs.shape[-1]), jnp.float32).at[0].set(s0.obs)
        act_buf = jnp.zeros((horizon, 4), jnp.float32)
        rew_buf = jnp.zeros((horizon,), jnp.float32)
        valid_buf = jnp.zeros((horizon,), bool)
        stage_buf = jnp.zeros((horizon,), jnp.int8)
        sub_buf = jnp.full((horizon,), -1, jnp.int8)
        om_buf = jnp.zeros((horizon,), jnp.float32)

        def step(s, _):
            task = s.pipeline_state.task
            k = jnp.minimum(task.stage, 3)
            s2, a = expert_step(env, s, expert_omega, expert_cfg)
            rec = (s2.obs, a, s2.reward, s.done == 0, task.stage.astype(jnp.int8),
                   jnp.where(task.stage < 4, task.params.sequence[k], -1).astype(jnp.int8),
                   task.params.omega[k])
            return s2, rec

        def chunk_body(carry):
            i, s, bufs = carry
            s, rec = jax.lax.scan(step, s, None, length=chunk)
            obs_b, act_b, rew_b, val_b, st_b, sub_b, om_b = bufs
            start = i * chunk
            bufs = (jax.lax.dynamic_update_slice_in_dim(obs_b, rec[0], start + 1, 0),
                    jax.lax.dynamic_update_slice_in_dim(act_b, rec[1], start, 0),
                    jax.lax.dynamic_update_slice_in_dim(rew_b, rec[2], start, 0),
                    jax.lax.dynamic_update_slice_in_dim(val_b, rec[3], start, 0),
                    jax.lax.dynamic_update_slice_in_dim(st_b, rec[4], start, 0),
                    jax.lax.dynamic_update_slice_in_dim(sub_b, rec[5], start, 0),
                    jax.lax.dynamic_update_slice_in_dim(om_b, rec[6], start, 0))
            return i + 1, s, bufs

        def cond(carry):
            i, s, _ = carry
            return (i < n_chunks) & (s.done == 0)

        bufs = (obs_buf, act_buf, rew_buf, valid_buf, stage_buf, sub_buf, om_buf)
        _, s, bufs = jax.lax.while_loop(cond, chunk_body, (0, s0, bufs))
        obs_b, act_b, rew_b, val_b, st_b, sub_b, om_b = bufs
        val_b = val_b & (jnp.arange(horizon) < max_steps)
        # Zero the rows after the episode so that padding is deterministic.
        length = jnp.sum(val_b).astype(jnp.int32)
        obs_b = jnp.where((jnp.arange(horizon + 1) <= length)[:, None], obs_b, 0.0)
        return Rollout(
            observations=obs_b[:max_steps + 1], actions=act_b[:max_steps],
            rewards=rew_b[:max_steps], valid=val_b[:max_steps], stage=st_b[:max_steps],
            subtask=sub_b[:max_steps], omega=om_b[:max_steps], lengths=length,
            stages_completed=s.metrics["stages_completed"].astype(jnp.int8),
            nonfinite=s.pipeline_state.task.nonfinite)

    refill = min(cfg.refill_chunk, max_steps)
    reset = jax.vmap(env.reset_with_params)

    def queue_local(keys, params, expert_omega, slots: int) -> Rollout:
        """This device's lanes through ``slots`` episodes at a time (see ``collect``)."""
        n = keys.shape[0]
        w = min(slots, n)
        first = jnp.arange(w)

        def queue_step(carry, _):
            """One env step of every slot; a step at or past max_steps, of an idle slot
            (ep = n) or of a finished episode leaves the state as it is and writes nothing."""
            s, ep, eo = carry
            task = s.pipeline_state.task
            k = jnp.minimum(task.stage, 3)[:, None]
            live = (s.done == 0) & (task.t < max_steps) & (ep < n)
            s2, a = jax.vmap(lambda st, o: expert_step(env, st, o, expert_cfg))(s, eo)
            s2 = select_lanes(live, s2, s)
            seq = jnp.take_along_axis(task.params.sequence, k, 1)[:, 0]
            rec = (jnp.where(live, ep, n), task.t, s2.obs, a, s2.reward,
                   task.stage.astype(jnp.int8),
                   jnp.where(task.stage < 4, seq, -1).astype(jnp.int8),
                   jnp.take_along_axis(task.params.omega, k, 1)[:, 0])
            return (s2, ep, eo), rec

        s = reset(keys[:w], _take(params, first))
        obs_size = s.obs.shape[-1]
        bufs = (jnp.zeros((n, max_steps + 1, obs_size), jnp.float32).at[first, 0].set(s.obs),
                jnp.zeros((n, max_steps, 4), jnp.float32), jnp.zeros((n, max_steps), jnp.float32),
                jnp.zeros((n, max_steps), jnp.int8), jnp.full((n, max_steps), -1, jnp.int8),
                jnp.zeros((n, max_steps), jnp.float32))
        finals = (jnp.zeros(n, jnp.int32), jnp.zeros(n, jnp.int8), jnp.zeros(n, bool))

        def body(c):
            s, ep, eo, nxt, bufs, finals = c
            (s, _, _), rec = jax.lax.scan(queue_step, (s, ep, eo), None, length=refill)
            row, t, ob, a, r, st, sb, om = rec  # (refill, w, ...); row n: nothing to write
            obs_b, act_b, rew_b, st_b, sub_b, om_b = bufs
            put = lambda buf, x, dt=0: buf.at[row, t + dt].set(x, mode="drop")
            bufs = (put(obs_b, ob, 1), put(act_b, a), put(rew_b, r), put(st_b, st),
                    put(sub_b, sb), put(om_b, om))
            # Episodes that ended in this chunk: their record, then a new episode per free slot.
            task = s.pipeline_state.task
            over = ((s.done != 0) | (task.t >= max_steps)) & (ep < n)
            done_row = jnp.where(over, ep, n)
            lengths, stages, nonfinite = finals
            finals = (lengths.at[done_row].set(jnp.minimum(task.t, max_steps), mode="drop"),
                      stages.at[done_row].set(s.metrics["stages_completed"].astype(jnp.int8),
                                              mode="drop"),
                      nonfinite.at[done_row].set(task.nonfinite, mode="drop"))
            new = jnp.where(over, nxt + jnp.cumsum(over) - 1, ep)
            new = jnp.where(new < n, new, n)
            start = over & (new < n)
            src = jnp.minimum(new, n - 1)

            def refill_slots(s):
                fresh = reset(keys[src], _take(params, src))
                return select_lanes(start, fresh, s), fresh.obs

            # (The big buffers stay outside the cond, so that it cannot copy them.)
            s, obs0 = jax.lax.cond(jnp.any(start), refill_slots,
                                   lambda s: (s, jnp.zeros_like(s.obs)), s)
            obs_b = bufs[0].at[jnp.where(start, new, n), 0].set(obs0, mode="drop")
            eo = jnp.where(start[:, None], expert_omega[src], eo)
            return s, new, eo, nxt + jnp.sum(over), (obs_b,) + bufs[1:], finals

        c = (s, first, expert_omega[:w], jnp.int32(w), bufs, finals)
        c = jax.lax.while_loop(lambda c: jnp.any(c[1] < n), body, c)
        (obs_b, act_b, rew_b, st_b, sub_b, om_b), (lengths, stages, nonfinite) = c[4], c[5]
        return Rollout(observations=obs_b, actions=act_b, rewards=rew_b,
                       valid=jnp.arange(max_steps)[None] < lengths[:, None], stage=st_b,
                       subtask=sub_b, omega=om_b, lengths=lengths, stages_completed=stages,
                       nonfinite=nonfinite)

    @xla.jit(static_argnames="slots")
    def collect(keys: jax.Array, params: EnvParams, expert_omega: jax.Array,
                slots: Optional[int] = None) -> Rollout:
        """``slots`` None: every lane at once, in lockstep, until the slowest is done.
        ``slots`` = W < the lanes per device: a queue, W episodes at a time per device; a
        slot whose episode is over takes the next lane in order at the next refill edge
        (every ``refill_chunk`` steps). Pass the lanes longest first: the loop lasts about
        max(longest, total steps / W) steps, each costing less than a lockstep step of
        every lane."""
        xs = (keys, params, expert_omega)
        if slots is None:
            return map_lanes(one_lane, xs, cfg.lanes_per_call)
        if slots < 1:
            raise ValueError(f"collect: slots must be >= 1 or None, got {slots}")
        return shard_map_local(lambda x: queue_local(*x, slots=slots), xs)

    return collect


def _take(tree, idx: jax.Array):
    """Rows ``idx`` of every leaf (a batch of per-lane pytrees)."""
    return jax.tree.map(lambda x: x[idx], tree)


def make_episode_runner(env: MultiStageEnv, cfg: CollectorConfig = CollectorConfig(),
                        expert_cfg: ExpertConfig = ExpertConfig()):
    """Like :func:`make_collector` but keeps only each lane's final ``TaskState``.

    For evaluations over many episodes (acceptance, the domain-shift matrix) where the
    per-step record is not needed: no (B, T, ...) buffers, and the loop still stops once
    every lane is done. Returns jitted ``run(keys, params, expert_omega) -> TaskState``.
    """
    max_steps = cfg.max_steps or env.episode_length
    chunk = min(cfg.chunk, max_steps)

    def one_lane(key, params, expert_omega):
        def step(s, _):
            return expert_step(env, s, expert_omega, expert_cfg)[0], None

        s = run_until_done(step, env.reset_with_params(key, params), max_steps, chunk)
        return s.pipeline_state.task

    @xla.jit
    def run(keys: jax.Array, params: EnvParams, expert_omega: jax.Array):
        return map_lanes(one_lane, (keys, params, expert_omega), cfg.lanes_per_call)

    return run
