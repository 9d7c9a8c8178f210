"""Batched evaluation of a method's policy in the MJX environment (Table 1's protocol).

Every lane resets with its own task parameters and runs the method's ``act`` at every
env step (a skill method picks its latents every h steps and decodes every step) until
its episode is over. The result is the final ``TaskState`` of each lane;
``completed.sum(-1)`` is the paper's achieved reward (0..4).

Lanes are grouped by *run* (one pretrained + fine-tuned policy): the runs' parameters
have a leading R axis and each run plays E episodes with its own parameters shared by
those E lanes, so a step reads each run's weights once, not once per lane. Runs go
through :func:`duskill_base.lanes.map_lanes` (all in one vmap on a GPU, one at a time on
a CPU; sharded over every device of the run, every process's in a run of several) and a
run's episodes through a plain lax.map on the run's device
(:func:`duskill_base.lanes.map_local`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

import envs
from duskill_base import xla
from duskill_base.lanes import map_lanes, map_local, to_host
from duskill_mjx.method import Method
from envs import MultiStageEnv
from envs import domains as dom
from envs.tasks import EnvParams
from experts.generate import run_until_done, step_unless_done


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    max_steps: Optional[int] = None  # None: the env's episode length
    chunk: int = 50  # env steps per scan chunk between "all done?" checks
    lanes_per_call: Optional[int] = None  # lax.map batch of runs and of episodes;
    #   None: all (GPU) or 1 (CPU)

    def __post_init__(self):
        if self.chunk < 1:
            raise ValueError(f"EvalConfig.chunk must be >= 1, got {self.chunk}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"EvalConfig.max_steps must be >= 1, got {self.max_steps}")
        if self.lanes_per_call is not None and self.lanes_per_call < 1:
            raise ValueError(f"EvalConfig.lanes_per_call must be >= 1, got "
                             f"{self.lanes_per_call}")


def make_method_evaluator(env: MultiStageEnv, method: Method,
                          eval_config: EvalConfig = EvalConfig()):
    """Returns jitted ``evaluate(params, policy, keys, env_params) -> TaskState``.

    Args of ``evaluate``:
      params: the method's pretrained parameters, leading axis R (runs).
      policy: the fine-tuned policies, leading axis R.
      keys: (R, E, 2) PRNG keys, one per episode.
      env_params: EnvParams with leading axes (R, E): each episode's task.
    Returns:
      the final TaskState of every episode, leaves (R, E, ...).

    Raises (at construction):
      ValueError: the method's observation or action size differs from the env's.
    """
    cfg = method.config
    sizes = (getattr(cfg, "obs_size", env.observation_size),
             getattr(cfg, "action_size", env.action_size))
    if sizes != (env.observation_size, env.action_size):
        raise ValueError(f"{method.name}'s sizes (obs {sizes[0]}, action {sizes[1]}) do not "
                         f"match the env ({env.observation_size}, {env.action_size})")
    max_steps = eval_config.max_steps or env.episode_length
    chunk = min(eval_config.chunk, max_steps)

    def one_episode(params, policy, key, task: EnvParams):
        k_reset, key = jax.random.split(key)
        s0 = env.reset_with_params(k_reset, task)

        def step(carry, _):
            s, memory, key = carry
            key, k_act = jax.random.split(key)
            a, memory = method.act(params, policy, s.obs, s.pipeline_state.task.t, memory,
                                   k_act)
            return (step_unless_done(env, s, a), memory, key), None

        s, _, _ = run_until_done(step, (s0, method.init_carry(), key), max_steps, chunk,
                                 state_of=lambda c: c[0])
        return s.pipeline_state.task

    def one_run(params, policy, keys, tasks):
        # A run's episodes stay on the device of their run (map_lanes shards the runs).
        return map_local(lambda k, t: one_episode(params, policy, k, t), (keys, tasks),
                         eval_config.lanes_per_call)

    @xla.jit
    def evaluate(params, policy, keys: jax.Array, env_params: EnvParams):
        return map_lanes(one_run, (params, policy, keys, env_params),
                         eval_config.lanes_per_call)

    return evaluate


def _episode_params(tasks: EnvParams, episodes: int) -> EnvParams:
    """Each run's task (leading R) repeated for its ``episodes`` lanes: leading (R, E)."""
    return jax.tree.map(
        lambda x: jnp.broadcast_to(x[:, None], (x.shape[0], episodes) + x.shape[1:]), tasks)


def evaluation_program_ahead(env: MultiStageEnv, method: Method, params, policy,
                             tasks: EnvParams, keys, eval_config: EvalConfig = EvalConfig()
                             ) -> Callable[[], Callable]:
    """Starts compiling :func:`evaluate_runs`'s program on a background thread; returns a
    function that waits for it and gives the compiled ``evaluate(params, policy, keys,
    env_params)``, for ``program=`` of :func:`evaluate_runs`.

    ``params`` / ``policy``: the runs' parameters and fine-tuned policies, or any pytrees of
    their shapes and dtypes (``jax.ShapeDtypeStruct``, leading R): a table knows them before
    it has pretrained, so the compile (about a minute per method on an H100) overlaps the
    pretraining and few-shot instead of following them. ``tasks`` / ``keys``: as for
    :func:`evaluate_runs` (arrays or shapes). On several devices it gives the jitted
    program itself, which places its inputs as they come (a compiled one fixes one
    placement).
    """
    evaluate = make_method_evaluator(env, method, eval_config)
    if jax.device_count() > 1:
        return lambda: evaluate
    spec = lambda tree: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
    episodes = keys.shape[1]
    args = (spec(params), spec(policy), spec(keys),
            jax.eval_shape(lambda t: _episode_params(t, episodes), spec(tasks)))
    return xla.in_background(lambda: evaluate.lower(*args).compile(), name="eval-compile")


def evaluate_runs(env: MultiStageEnv, method: Method, params, policy, tasks: EnvParams,
                  keys: jax.Array, eval_config: EvalConfig = EvalConfig(),
                  times: Optional[dict] = None,
                  program: Optional[Callable[[], Callable]] = None):
    """Every run plays ``E`` episodes of its own task; returns the final TaskState (R, E).

    ``tasks``: EnvParams with a leading R axis (one task per run); ``keys``: (R, E, 2),
    one per episode (E = keys.shape[1]); params / policy as for
    :func:`make_method_evaluator`. ``program``: what :func:`evaluation_program_ahead`
    returned for these shapes (else the program is compiled here). ``times``, where given,
    receives ``compile_s`` (the wait for the program: tracing, lowering and compiling it,
    or loading it from the persistent cache, less what ran ahead) and ``run_s`` (the
    episodes), so that a table can say which of the two its time is.

    In a run of several processes every process makes this call with the same arguments
    (host values, or arrays placed by :mod:`duskill_base.lanes`); the runs are spread over
    every process's devices and each process gets every run's TaskState as numpy arrays.
    """
    args = (params, policy, keys, _episode_params(tasks, keys.shape[1]))
    t0 = time.perf_counter()
    if program is None:
        evaluate = make_method_evaluator(env, method, eval_config).lower(*args).compile()
    else:
        evaluate = program()
    t1 = time.perf_counter()
    final = jax.block_until_ready(evaluate(*args))
    if jax.process_count() > 1:
        final = to_host(final)
    if times is not None:
        times.update(compile_s=t1 - t0, run_s=time.perf_counter() - t1)
    return final


# Mutually exclusive fates of one stage, in the order of :func:`stage_breakdown`'s counts.
STAGE_FATES: tuple[str, ...] = ("completed", "over_constraint", "timed_out", "cut_off",
                                "not_begun")


def _stage_fates(success: np.ndarray, completed: np.ndarray, stage: np.ndarray) -> dict:
    """One (L..., 4) bool mask per :data:`STAGE_FATES` entry; each stage is in exactly one.

    The env sets a stage's success and completion only in the step that ends it, and
    advances ``stage`` in that step, so both imply the stage ended."""
    position = np.arange(success.shape[-1])
    ended = position < stage[..., None]
    return dict(completed=completed, over_constraint=success & ~completed,
                timed_out=ended & ~success, cut_off=position == stage[..., None],
                not_begun=position > stage[..., None])


def stage_outcomes(task, domain_config: dom.DomainConfig = dom.DomainConfig()) -> dict:
    """Why stages were or were not completed, per episode (host-side, numpy).

    Args:
      task: final TaskState of the episodes (leaves with any leading shape L...).
      domain_config: the env's DomainConfig (for the energy capacities).
    Returns a dict of arrays:
      reached (L...): stages whose sub-task succeeded, within the constraint or not;
      over_constraint (L...): stages that succeeded but broke the domain's constraint (the
        speed cap or the energy capacity; never in wind);
      timed_out (L...): stages that ran out of their time budget;
      cut_off (L...) bool: the episode cap ended the episode during a stage;
      energy_ratio (L..., 4): each ended stage's energy over its capacity (NaN for stages
        that did not end; meaningful in the energy domain only).
    """
    success, stage = np.asarray(task.success), np.asarray(task.stage)
    fates = _stage_fates(success, np.asarray(task.completed), stage)
    ended = ~(fates["cut_off"] | fates["not_begun"])
    cap = np.asarray(dom.energy_capacity(domain_config, jnp.asarray(task.params.omega)))
    return dict(
        reached=success.sum(-1), over_constraint=fates["over_constraint"].sum(-1),
        timed_out=fates["timed_out"].sum(-1), cut_off=stage < success.shape[-1],
        energy_ratio=np.where(ended, np.asarray(task.energy) / cap, np.nan))


def stage_breakdown(task, runs=None) -> dict:
    """What became of each stage, counted per group of stages (host-side, numpy).

    A cell's per-episode outcomes say how many stages timed out, not which: this groups
    the stages of all episodes by the stage's omega, its sub-task and its position in the
    sequence, so that a low cell shows whether, say, its omega-8 stages or its door stages
    fail.

    Args:
      task: final TaskState of the episodes (leaves with a leading shape L...; per-stage
        leaves end in 4).
      runs: indices into the leading axis to count (None: all).
    Returns ``{"by_omega": {"0": counts, "2": ...}, "by_subtask": {"puck": counts, ...},
    "by_subtask_omega": {"door 2": counts, ...}, "by_position": {"1": counts, ...,
    "4": counts}, "by_subtask_position": {"door 4": counts, ...}}``, with only the groups
    that occur. The pairs separate a sub-task from its omega, or from its position, where
    the targets' sequences tie the two together. ``counts`` maps
    ``"stages"`` and each of :data:`STAGE_FATES` to a plain int. Every stage
    has exactly one fate: completed (within budget and constraint), over_constraint
    (reached but broke the speed cap or the energy capacity), timed_out (ended unreached),
    cut_off (active when the episode cap ended the episode) or not_begun (after a cut-off
    stage).
    """
    pick = (lambda x: x) if runs is None else (lambda x: x[np.asarray(runs)])
    success = pick(np.asarray(task.success))
    fates = _stage_fates(success, pick(np.asarray(task.completed)), pick(np.asarray(task.stage)))
    omega = pick(np.asarray(task.params.omega))
    sequence = pick(np.asarray(task.params.sequence))
    position = np.broadcast_to(np.arange(success.shape[-1]), success.shape)

    def group(names) -> dict:
        out = {}
        for v in sorted(set(names.ravel().tolist())):
            sel = names == v
            out[v] = dict(stages=int(sel.sum()),
                          **{f: int((fates[f] & sel).sum()) for f in STAGE_FATES})
        return out

    omega_names = np.vectorize(lambda v: f"{float(v):g}", otypes=[object])(omega)
    subtask_names = np.asarray(envs.SUBTASKS, dtype=object)[sequence]
    position_names = (position + 1).astype(str).astype(object)
    return dict(by_omega=group(omega_names), by_subtask=group(subtask_names),
                by_subtask_omega=group(subtask_names + " " + omega_names),
                by_position=group(position_names),
                by_subtask_position=group(subtask_names + " " + position_names))


def summarize_outcomes(outcomes: dict, energy: bool, runs=None) -> dict:
    """Means per episode of :func:`stage_outcomes` over the runs ``runs`` (indices into the
    leading axis; None: all), and with ``energy`` the median energy / capacity of the ended
    stages (None if none ended). Plain floats, for JSON."""
    pick = (lambda x: x) if runs is None else (lambda x: x[runs])
    out = {k: float(np.mean(pick(outcomes[k])))
           for k in ("reached", "over_constraint", "timed_out", "cut_off")}
    if energy:
        ratio = pick(outcomes["energy_ratio"])
        out["energy_over_capacity_median"] = (float(np.nanmedian(ratio))
                                              if np.isfinite(ratio).any() else None)
    return out


__all__ = ["EvalConfig", "STAGE_FATES", "evaluate_runs", "evaluation_program_ahead",
           "make_method_evaluator", "stage_breakdown", "stage_outcomes", "summarize_outcomes"]
