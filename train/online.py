"""Online RL inside jit (the paper's "Downstream Policy Learning" with SAC) and Table 2.

``make_train(config, env, method, agent, demos)`` returns an :class:`OnlineTrainer` of pure
functions for one run (PureJaxRL style): ``init(key, run, demos)`` warms the policy up on
one target trajectory of ``demos`` (an argument, not a closure: a captured stack would be
baked into the program as constants) and builds the whole training state (SAC learner,
on-device replay buffer, the run's batched envs, PRNG key, counters, the frozen
pretrained model);
``run_chunk(state, iters)`` keeps the policy it starts from and does ``iters`` iterations
of collection + gradient updates without leaving the device, and with ``iters`` 0 (a run's
last call) evaluates every policy it kept; ``train(key, run, demos)`` is the whole run.
Runs are independent, so any number of them (seeds x settings x targets of Table 2) run
side by side under ``vmap`` in one program (:func:`run_online`: vmapped on a GPU, split
over the local GPUs when there are several; one at a time on a CPU).

One *iteration*: every one of the ``num_envs`` training envs makes one decision of the
agent (a skill latent every h = 10 env steps for DuSkill; an action every env step for
BC+SAC), the h env steps run with the decoder making every action from the current state,
each env's transition (s, u, sum of the h rewards, terminal, s') goes into the replay
buffer, finished episodes are recorded and reset, and ``updates_per_iteration`` SAC
updates follow. Episodes end when the env says so (all four stages over, or 3000 steps)
or at ``max_steps``; only the end of the four stages (or a non-finite physics state) is
terminal, a time limit is bootstrapped through.

**How the paper's 3e5 env steps split** (``OnlineConfig`` defaults, ours): 50 envs per
run, so a run is 6,000 sequential env steps (600 skill decisions per env; 2 to 6
episodes of 500 to 3,000 steps each). Fewer envs would make more sequential steps (wall
time: each env step of DuSkill is a 50-step reverse diffusion); many more would leave
each env fewer than two episodes, i.e. fewer policy improvements between the episodes.
Skill level: one update per transition (SPiRL's ratio): 50 updates per iteration, 30,000
in all. Action level: 8 updates per iteration of 50 env steps (48,000 in all; one per env
step would be 300,000 sequential updates, several minutes of the GPU per program). 36
runs x 50 envs = 1,800 MJX training lanes in one program. Evaluation: ``eval_envs``
episodes per run with the deterministic policy at every chunk edge (every 50k env steps
and at 0); the learning curve is those evaluations against env steps (the paper's
sample-efficiency figure), and Table 2 is the last one. Each training call keeps the
policy it starts from (``OnlineState.snapshots``), and a last call evaluates all seven
at once in 7 x ``eval_envs`` lanes beside the (then frozen) training envs, with the
policy before the warm-up (the priors, or BC's pretrained policy: what the regularizer
pulls towards unless ``kl_to_warmup``) in ``eval_envs`` more, every policy from the same
``eval_envs`` initial states (reset keys of the run's ``eval_key``: a paired curve): a
run is 6 x 1,000 + one evaluation length (at most 3,000) sequential env steps.
An evaluation beside each chunk's training made each chunk as long as the longer of the
two (3,000 steps for a policy that runs its episodes to their budgets), and one after it
added the evaluation's length to every chunk.

Checkpoints (orbax) hold the whole vmapped state, replay buffers and snapshots included,
and the chunks' metrics; a run resumed from one continues exactly (same device and
program).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import itertools
import json
import math
import os
import time
from typing import Any, Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from duskill_mjx import replay as replay_lib
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import DatasetStack
from duskill_mjx.fewshot import FewShotConfig, make_fewshot_fit
from duskill_mjx.method import Method
from duskill_mjx.sac import (SWEEPABLE, Agent, SACConfig, SACState, Transition,
                             make_action_agent, make_duskill_skill_model, make_sac,
                             check_level, make_skill_agent, sac_hyper)
from experts.dataset_format import write_bytes, write_text
from experts.sharding import map_local, select_lanes
from train.tables import git_commit, load_models

RESULT_FORMAT = "duskill-mjx-online-v1"


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
    """Schedule of one online run ("paper": the appendix's BC+SAC table; "ours": see the
    module docstring for why).

    Raises (from ``__post_init__``): ValueError naming the field for a non-positive count,
    or chunk_env_steps not dividing total_env_steps.
    """

    total_env_steps: int = 300_000  # paper: timestep 3e5
    num_envs: int = 50  # ours: training envs per run
    chunk_env_steps: int = 50_000  # ours: env steps between evaluations / logs / checkpoints
    updates_per_iteration: Optional[int] = None  # None: num_envs at the skill level (one
    #   update per transition, SPiRL), 8 at the action level (ours: GPU time)
    learning_starts: Optional[int] = None  # transitions before updates; None: SAC batch size
    replay_capacity: Optional[int] = None  # None: every transition of the run (no overwrite)
    eval_envs: int = 10  # ours: evaluation episodes per run at each chunk edge
    max_steps: Optional[int] = None  # episode cap; None: the env's (3000)
    warmup_steps: int = 1000  # ours: few-shot updates on the single target trajectory
    #   before online training (the paper warms up with one trajectory; no count given)
    warmup_lr: Optional[float] = None  # None: the method's few-shot learning rate
    warmup_batch_size: Optional[int] = None  # None: the method's batch size
    sample_steps: Optional[int] = None  # DuSkill decoder's sampler steps in the loop; None:
    #   its config's (the full K = 50 step DDPM)
    lanes_per_call: Optional[int] = None  # envs vmapped at once; None: all (GPU) / 1 (CPU)
    score_metric: str = "stages_completed"  # the env metric read at each episode's end
    sac: SACConfig = SACConfig()

    def __post_init__(self):
        for name in ("total_env_steps", "num_envs", "chunk_env_steps", "eval_envs"):
            v = getattr(self, name)
            if not _is_int(v) or v < 1:
                raise ValueError(f"OnlineConfig.{name} must be an int >= 1, got {v!r}")
        for name in ("updates_per_iteration", "replay_capacity", "max_steps",
                     "warmup_batch_size", "sample_steps", "lanes_per_call"):
            v = getattr(self, name)
            if v is not None and (not _is_int(v) or v < 1):
                raise ValueError(f"OnlineConfig.{name} must be None or an int >= 1, got {v!r}")
        for name in ("learning_starts", "warmup_steps"):
            v = getattr(self, name)
            if v is not None and (not _is_int(v) or v < 0):
                raise ValueError(f"OnlineConfig.{name} must be an int >= 0, got {v!r}")
        if self.warmup_lr is not None and not (isinstance(self.warmup_lr, (int, float))
                                               and math.isfinite(self.warmup_lr)
                                               and self.warmup_lr > 0):
            raise ValueError(f"OnlineConfig.warmup_lr must be None or > 0, got {self.warmup_lr!r}")
        if self.total_env_steps % self.chunk_env_steps:
            raise ValueError(f"OnlineConfig.chunk_env_steps {self.chunk_env_steps} does not "
                             f"divide total_env_steps {self.total_env_steps}")
        if not isinstance(self.sac, SACConfig):
            raise ValueError(f"OnlineConfig.sac must be a SACConfig, got {self.sac!r}")


class Schedule(NamedTuple):
    """Static counts of a run (from :func:`schedule`)."""

    env_steps_per_iteration: int  # num_envs x horizon
    iterations_per_chunk: int
    num_chunks: int
    updates_per_iteration: int
    learning_starts: int
    replay_capacity: int
    max_steps: int


def schedule(config: OnlineConfig, horizon: int, episode_length: int) -> Schedule:
    """The run's counts for an agent deciding every ``horizon`` env steps.

    Raises:
      ValueError: num_envs x horizon does not divide chunk_env_steps.
    """
    per_iter = config.num_envs * horizon
    if config.chunk_env_steps % per_iter:
        raise ValueError(f"OnlineConfig.chunk_env_steps {config.chunk_env_steps} is not a "
                         f"multiple of num_envs x horizon = {config.num_envs} x {horizon}")
    iters = config.chunk_env_steps // per_iter
    chunks = config.total_env_steps // config.chunk_env_steps
    updates = config.updates_per_iteration or (config.num_envs if horizon > 1 else 8)
    transitions = iters * chunks * config.num_envs
    starts = (config.sac.batch_size if config.learning_starts is None
              else config.learning_starts)
    return Schedule(per_iter, iters, chunks, updates, starts,
                    config.replay_capacity or transitions,
                    min(config.max_steps or episode_length, episode_length))


@struct.dataclass
class RunInputs:
    """What differs between runs (leading run axis when stacked).

    Attributes:
      params: the method's pretrained parameters (read, never trained: the skill model
        of the skill level; at the action level, BC's, whose policy starts the actor).
      env_params: the target configuration (single-lane ``envs.EnvParams``).
      demo_index: () int32, the run's warm-up trajectory in the demo DatasetStack.
      hyper: the run's ``sac.SACHyper`` (a sweep's variant), or None: the trainer's
        ``config.sac``.
    """

    params: Any
    env_params: Any
    demo_index: jax.Array
    hyper: Any = None


@struct.dataclass
class Lanes:
    """A batch of E env lanes.

    Attributes:
      state: brax ``State`` with (E, ...) leaves.
      t: (E,) int32 env steps since the lane's reset.
      ret: (E,) float32 episode return so far.
    """

    state: Any
    t: jax.Array
    ret: jax.Array


@struct.dataclass
class OnlineState:
    """The whole state of one run (a leading run axis once vmapped).

    Attributes:
      sac: the SAC learner (actor = the policy, twin critics, targets, temperature, Adam).
      replay: the on-device replay buffer of Transitions.
      lanes: the E training envs, then G = num_chunks + 2 groups of Ev evaluation lanes
        (finished but during the last call).
      key: PRNG key the next iteration splits.
      iteration: () int32 iterations done.
      env_steps: () int32 env steps taken by the training envs (iterations x E x h; a
        lane's frozen steps after its episode ended within a decision are included).
      params: the frozen pretrained model (RunInputs.params; with the run's kl_to_warmup
        1, its prior replaced by the warmed-up policy: ``Agent.anchor``).
      env_params: the target configuration.
      snapshots: the policies the last call evaluates, every leaf (G, ...): slot j < P =
        num_chunks + 1, the actor at the start of chunk call j, i.e. the policy after j
        chunks (the last call's own start is slot P - 1); slot P, the policy before the
        warm-up (the method's ``init_policy``: a copy of the priors, or the pretrained BC
        policy), so that a run also measures where its regularizer pulls it back to (unless
        kl_to_warmup).
      snapshot_steps: (G,) int32 env steps of each snapshot (0 for slot P).
      calls: () int32 chunk calls made (snapshots taken).
      eval_key: PRNG key of the evaluation lanes' resets (fixed for the run, the same for
        every group).
    """

    sac: SACState
    replay: replay_lib.ReplayState
    lanes: Lanes
    key: jax.Array
    iteration: jax.Array
    env_steps: jax.Array
    params: Any
    env_params: Any
    snapshots: Any
    snapshot_steps: jax.Array
    calls: jax.Array
    eval_key: jax.Array


class OnlineTrainer(NamedTuple):
    """Pure functions of one online run (see :func:`make_train`)."""

    config: OnlineConfig
    schedule: Schedule
    agent: Agent
    init: Callable[..., Any]
    run_chunk: Callable[..., Any]
    run_chunks: Callable[..., Any]
    train: Callable[..., Any]
    evaluate: Callable[..., Any]
    # () -> the warm-up DatasetStack given to make_train (or None); a function, not the
    # stack, so that the trainer stays hashable (compiled_programs caches per trainer).
    demos: Callable[[], Optional[DatasetStack]]


def _map_env_lanes(fn, xs, lanes_per_call: Optional[int]):
    """:func:`experts.sharding.map_local` over the env lanes, whose outputs hold an MJX Data:
    only group sizes that divide the lane count are allowed (the others need
    ``lax.map(batch_size=...)``, whose reshape fails on the Data's zero-size arrays).

    Raises:
      ValueError: ``lanes_per_call`` does not divide the lane count.
    """
    n = jax.tree.leaves(xs)[0].shape[0]
    b = min(lanes_per_call or n, n)
    if n % b:  # map_local would fall back to lax.map(batch_size), which fails on MJX Data
        raise ValueError(f"lanes_per_call {b} does not divide the {n} env lanes")
    return map_local(fn, xs, lanes_per_call)


EVAL_KEYS = ("eval_score", "eval_return", "eval_length", "eval_all")
EVAL_OUTPUTS = EVAL_KEYS + ("eval_env_steps",)  # the chunk call's evaluation metrics


START_KEYS = tuple("start_" + k[len("eval_"):] for k in EVAL_KEYS)  # the start policy's


def chunk_rows(trains: dict, evals: dict) -> dict:
    """The log rows of a run (or of R runs) from its chunk calls' metrics.

    Args:
      trains: the training calls' metrics, every leaf (C, ...): chunk c + 1's training.
      evals: the last call's metrics, every eval leaf (..., G = C + 2): policy j's
        evaluation for j <= C (the policy after j chunks), then the start policy's (before
        the warm-up).
    Returns the rows, every leaf (P = C + 1, ...): row j is policy j's evaluation and chunk
    j's training metrics (zeros for row 0); ``env_steps`` is the evaluated policy's;
    ``start_score``, ``start_return``, ``start_length``, ``start_all`` (START_KEYS) are the
    start policy's evaluation, the same in every row.
    """
    P = jax.tree.leaves(trains)[0].shape[0] + 1
    row = {k: jnp.concatenate([jnp.zeros_like(v[:1]), v]) for k, v in trains.items()
           if k not in EVAL_OUTPUTS}
    row.update({k: jnp.moveaxis(evals[k][..., :P], -1, 0) for k in EVAL_KEYS})
    row.update({s: jnp.broadcast_to(evals[k][..., P], (P,) + evals[k].shape[:-1])
                for s, k in zip(START_KEYS, EVAL_KEYS)})
    row["env_steps"] = jnp.moveaxis(evals["eval_env_steps"][..., :P], -1, 0)
    return row


# learn's sums over the episodes that ended, and over every training transition's reward
EPISODE_KEYS = ("episodes", "score", "return", "reward")


def warmup_config(config: OnlineConfig, method: Method) -> Optional[FewShotConfig]:
    """The online warm-up's schedule: few-shot imitation on the single target trajectory
    (None with ``warmup_steps`` 0)."""
    if config.warmup_steps == 0:
        return None
    return FewShotConfig(steps=config.warmup_steps, lr=config.warmup_lr,
                         batch_size=config.warmup_batch_size or method.config.batch_size)


def warmup_regularizer(agent: Agent) -> Optional[Callable[..., jax.Array]]:
    """The warm-up loss's regularizer for :func:`duskill_mjx.fewshot.make_fewshot_fit`:
    at the skill level KL(pi || prior) at the windows' first states, weighted per run by
    ``warmup_kl`` (weight 0, the default, fits as the few-shot loss alone does); None at
    the action level, which has no prior."""
    if agent.name == "action":
        return None
    return lambda policy, params, obs, key: agent.sample(policy, params, obs, key)[1]


def make_train(config: OnlineConfig, env, method: Method, agent: Agent,
               demos: Optional[DatasetStack] = None) -> OnlineTrainer:
    """Online SAC of ``agent`` for ``method`` in ``env`` (see the module docstring).

    Args:
      config: the schedule and SAC settings.
      env: a brax-style env with ``reset_with_params(key, env_params)``, ``step(state,
        action)``, ``observation_size``, ``episode_length``, and ``metrics[score_metric]``
        (envs.MultiStageEnv, or a toy env in tests).
      method: the Method whose ``init_policy`` / ``fewshot_loss`` give the policy and its
        warm-up; its policy layout must be the agent's actor.
      agent: from :func:`online_agent` (or ``sac.make_*_agent``).
      demos: DatasetStack (horizon ``method.horizon``) of the warm-up trajectories; needed
        when ``config.warmup_steps`` > 0.

    Returns an OnlineTrainer of pure functions (S = obs size, U = agent action size):
      init(key, run: RunInputs, demos) -> (OnlineState, warm-up metrics dict of scalars:
        warmup_loss_first / _last, the warm-up's loss (L_rec, plus warmup_kl times the KL
        to the prior where the run's warmup_kl > 0), and warmup_cost, the mean regularizer
        c(s) of the warmed-up policy at the first states); ``demos``: the trainer's
        ``demos()`` (or a stack of the same shapes).
      run_chunk(state, iters () int32) -> (state, metrics dict): keeps the policy the state
        holds as the next snapshot, then ``iters`` iterations; with ``iters`` 0 (the last
        call) it instead evaluates every snapshot taken and the start policy (before the
        warm-up), ``eval_envs`` episodes each, all at once (one lanes program: num_envs +
        G * eval_envs lanes, G = P + 1, P = num_chunks + 1).
        Metrics, scalars: env_steps (after the iterations), train_episodes / train_score
        / train_return (episodes that ended in the chunk), train_reward (the env's reward
        per training transition, one decision, in the chunk: it needs no episode to end),
        updates, and the means of the SAC update metrics; (G,), zeros but in the last
        call: eval_env_steps (each snapshot's env steps), eval_score (mean score_metric
        at episode end), eval_return, eval_length, eval_all (fraction of episodes with
        score 4). A run is
        ``num_chunks`` calls with the chunk's iterations and a last call with 0;
        :func:`chunk_rows` makes the log rows of them.
      run_chunks(states, iters) -> (states, metrics): run_chunk of R runs stacked on a
        leading axis (metrics leaves (R,) and (R, G)); the program
        :func:`compiled_programs` jits.
      train(key, run, demos) -> (state, curve): init, ``num_chunks`` chunks and the final
        evaluation; curve leaves are (num_chunks + 1,), row i the policy after i chunks.
      evaluate(actor, params, env_params, key) -> (score (Ev,), return (Ev,), length (Ev,)):
        one actor's evaluation alone (the last call resets every group as this does with
        key ``state.eval_key``: the same initial states for every policy).

    Raises:
      ValueError: warm-up without demos, a demo stack of another horizon, an agent whose
        horizon the schedule cannot fit (see :func:`schedule`), or ``kl_to_warmup`` 1 for
        an action-level agent.
    """
    sched = schedule(config, agent.horizon, env.episode_length)
    if config.warmup_steps > 0 and demos is None:
        raise ValueError("make_train: warmup_steps > 0 needs a demo DatasetStack")
    if demos is not None and demos.horizon != method.horizon:
        raise ValueError(f"make_train: demo stack horizon {demos.horizon} != method horizon "
                         f"{method.horizon}")
    sac = make_sac(agent, env.observation_size, config.sac)
    # the runs' settings without RunInputs.hyper; built here so that its ValueError
    # (kl_to_warmup at the action level) comes before any tracing
    default_hyper = sac_hyper(agent, config.sac)
    E, Ev, h = config.num_envs, config.eval_envs, agent.horizon
    S, U = env.observation_size, agent.action_size
    max_steps, time_limit = sched.max_steps, env.episode_length
    warm_config = warmup_config(config, method)
    B = config.sac.batch_size
    metric = config.score_metric

    def reset_lanes(keys, env_params) -> Lanes:
        states = _map_env_lanes(lambda k: env.reset_with_params(k, env_params), (keys,),
                                config.lanes_per_call)
        n = keys.shape[0]
        return Lanes(states, jnp.zeros((n,), jnp.int32), jnp.zeros((n,), jnp.float32))

    def step_lanes(states, actions):
        return _map_env_lanes(env.step, (states, actions), config.lanes_per_call)

    def finished(lanes: Lanes) -> jax.Array:
        """(n,) bool: the lane's episode is over (done, or at the step cap)."""
        return (lanes.state.done > 0) | (lanes.t >= max_steps)

    def run_decision(u, params, lanes: Lanes, key, frozen=None):
        """The h env steps of one decision ``u`` (n, U) per lane; lanes already over (or
        ``frozen`` (n,) bool) stay as they are.
        Returns (lanes, reward (n,) summed, over (n,), terminal (n,))."""
        over0 = finished(lanes) if frozen is None else finished(lanes) | frozen
        u = jax.lax.stop_gradient(u)

        def one(carry, xs):
            state, t, total, over = carry
            k, kk = xs
            a = agent.low_level(params, state.obs, u, k, kk)
            nxt = step_lanes(state, a)
            state = select_lanes(over, state, nxt)
            total = total + jnp.where(over, 0.0, nxt.reward)
            t = t + (~over).astype(jnp.int32)
            over = over | (nxt.done > 0) | (t >= max_steps)
            return (state, t, total, over), None

        carry = (lanes.state, lanes.t, jnp.zeros_like(lanes.ret), over0)
        (state, t, total, over), _ = jax.lax.scan(
            one, carry, (jnp.arange(h, dtype=jnp.int32), jax.random.split(key, h)))
        terminal = (state.done > 0) & (t < time_limit)
        return Lanes(state, t, lanes.ret + total), total, over, terminal

    regularizer = warmup_regularizer(agent)

    def warmup(policy, params, demo_index, key, demos, weight):
        if warm_config is None:
            return policy, {"warmup_loss_first": jnp.float32(0), "warmup_loss_last": jnp.float32(0)}
        fit = make_fewshot_fit(method, demos, warm_config, regularizer)
        policy, trace = fit(params, policy, demo_index, key, weight)
        return policy, {"warmup_loss_first": trace["loss"][0],
                        "warmup_loss_last": trace["loss"][-1]}

    # The chunk program holds one batch of L = E + G * Ev lanes: the E training envs and G
    # groups of Ev evaluation lanes, group j for the policy after j chunks (j < P =
    # num_chunks + 1), group P for the policy before the warm-up. A training call keeps the
    # policy it starts from as its snapshot and trains; its evaluation lanes stay finished
    # (frozen). The last call (0 iterations) evaluates every group at once, so a run is
    # num_chunks x 1,000 training steps and one evaluation (up to 3,000 sequential env
    # steps) instead of one evaluation per chunk: each chunk beside its evaluation lasted
    # as long as the longer of the two. One MJX step, reset and decoder serve both (on a
    # CPU one program for both took the DuSkill chunk program's XLA compile from 92.7 s to
    # 50.7 s).
    P = sched.num_chunks + 1
    G = P + 1
    L = E + G * Ev
    # The decision steps a window of W lanes, not all L: lanes [0, W) in training (the E
    # training envs and, for W > E, finished evaluation lanes) and [L - W, L) in the last
    # call (the evaluation lanes and, for W > G * Ev, frozen training envs). One MJX step
    # and decoder trace of width W serve both phases (a second trace would cost another
    # compile); the lanes outside the window are finished or frozen, so skipping them
    # changes no episode, and each decision simulates W instead of L lanes (80 of 130 at
    # the defaults: what many runs in one program pay for).
    W = max(E, G * Ev)

    def lane_reset_keys(k_reset, eval_key):
        """(L, 2): the training lanes' reset keys from ``k_reset``, then the evaluation
        lanes', the same Ev keys from ``eval_key`` for every group, as :func:`evaluate`
        with key ``eval_key`` would reset: every policy of a run is evaluated from the same
        Ev initial states (a paired curve: two policies' scores differ by the policies,
        not by their episodes' draws)."""
        evals = jax.random.split(jax.random.split(eval_key)[0], Ev)
        return jnp.concatenate([jax.random.split(k_reset, E), jnp.tile(evals, (G, 1))])

    def init(key, run: RunInputs, demos: Optional[DatasetStack]):
        k_warm, k_sac, k_reset, k_run, k_eval, k_cost = jax.random.split(key, 6)
        start = method.init_policy(run.params, None, None)
        hyper = default_hyper if run.hyper is None else run.hyper
        policy, warm_metrics = warmup(start, run.params, run.demo_index, k_warm, demos,
                                      hyper.warmup_kl)
        # kl_to_warmup: the run's frozen model with the warmed-up policy as its prior, so
        # that the regularizer pulls towards it (a per-run select: no recompile per value)
        params = jax.tree.map(lambda a, b: jnp.where(hyper.kl_to_warmup > 0, a, b),
                              agent.anchor(run.params, policy), run.params)
        example = Transition(obs=jnp.zeros((S,)), action=jnp.zeros((U,)), reward=jnp.float32(0),
                             terminal=jnp.float32(0), next_obs=jnp.zeros((S,)))
        lanes = reset_lanes(lane_reset_keys(k_reset, k_eval), run.env_params)
        # the evaluation lanes start finished: only the last call resets and runs them
        lanes = lanes.replace(t=jnp.where(jnp.arange(L) < E, lanes.t, max_steps))
        # the warmed-up policy's regularizer at the training envs' first states (the KL to
        # the prior at the skill level, whatever kl_to_warmup says: the distance the
        # warm-up went)
        warm_metrics["warmup_cost"] = jnp.mean(
            agent.sample(policy, run.params, lanes.state.obs[:E], k_cost)[1])
        state = OnlineState(
            sac=sac.init(k_sac, policy, hyper),
            replay=replay_lib.init(sched.replay_capacity, example),
            lanes=lanes, key=k_run, iteration=jnp.int32(0), env_steps=jnp.int32(0),
            params=params, env_params=run.env_params,
            snapshots=jax.tree.map(
                lambda a, b: jnp.concatenate([jnp.broadcast_to(a, (P,) + a.shape), b[None]]),
                policy, start),
            snapshot_steps=jnp.zeros((G,), jnp.int32), calls=jnp.int32(0), eval_key=k_eval)
        return state, warm_metrics

    def collect(state: OnlineState, lanes: Lanes, training, start, final):
        """One decision of one run's L ``lanes``: the training lanes (stochastic, the current
        actor; frozen unless ``training``, a traced unbatched () bool) and the evaluation
        lanes (deterministic, group j the snapshot j), whose groups with a snapshot start
        from fresh resets on the last call's first decision (``start`` & ``final``)."""
        key, k_pi, k_dec, k_reset, k_upd = jax.random.split(state.key, 5)
        o = jnp.where(training, 0, L - W)  # the window (unbatched: one slice for all runs)
        window = lambda x: jax.lax.dynamic_slice_in_dim(x, o, W)  # noqa: E731

        def put(base, w):  # the window's lanes ``w`` into the L lanes ``base``
            return jax.tree.map(lambda x, y: jax.lax.dynamic_update_slice_in_dim(x, y, o, 0),
                                base, w)

        # one reset of the window's lanes (every lane's own key), for the finished training
        # lanes after the decision and the evaluation's start (a second reset in the
        # program took the tiny chunk program's CPU compile from 45 s to 63 s); the flags
        # are unbatched, so this is a real branch even under vmap
        fresh = jax.lax.cond(
            training | start,
            lambda: put(lanes, reset_lanes(window(lane_reset_keys(k_reset, state.eval_key)),
                                           state.env_params)),
            lambda: lanes)
        # groups with a snapshot (the start policy's always)
        taken = jnp.repeat((jnp.arange(G) < state.calls) | (jnp.arange(G) == P), Ev)
        begin = start & final & jnp.concatenate([jnp.zeros((E,), bool), taken])
        lanes = select_lanes(begin, fresh, lanes)
        obs = lanes.state.obs
        u_eval = jax.vmap(lambda pol, ob: agent.mode(pol, state.params, ob))(
            state.snapshots, obs[E:].reshape(G, Ev, S)).reshape(G * Ev, U)
        u = jnp.concatenate([agent.sample(state.sac.actor, state.params, obs[:E], k_pi)[0],
                             u_eval])
        frozen = jnp.arange(L) < jnp.where(training, 0, E)
        moved, reward, over, terminal = run_decision(
            window(u), state.params, jax.tree.map(window, lanes), k_dec, window(frozen))
        nxt = put(lanes, moved)
        # the training lanes' transition (window [0, W) in training; unused in the last
        # call, whose window starts elsewhere)
        step = (u[:E], obs[:E], reward[:E], over[:E], terminal[:E], moved.state.obs[:E],
                moved.state.metrics[metric][:E].astype(jnp.float32), moved.ret[:E])
        return state.replace(key=key), nxt, fresh, (k_upd, step)

    def learn(state: OnlineState, lanes: Lanes, fresh: Lanes, k_upd, step):
        """One run's training after its decision: replay insert, resets of the training
        lanes that finished, SAC updates. Returns (state, lanes, metrics, ready, episodes)."""
        u, obs, reward, over, terminal, next_obs, score, ret = step
        replay = replay_lib.insert(state.replay, Transition(
            obs=obs, action=u, reward=reward, terminal=terminal.astype(jnp.float32),
            next_obs=next_obs))
        episodes = {"episodes": jnp.sum(over.astype(jnp.float32)),  # EPISODE_KEYS
                    "score": jnp.sum(jnp.where(over, score, 0.0)),
                    "return": jnp.sum(jnp.where(over, ret, 0.0)), "reward": jnp.sum(reward)}
        lanes = select_lanes(jnp.concatenate([over, jnp.zeros((G * Ev,), bool)]), fresh, lanes)

        def update(s, k):
            k_batch, k_sac = jax.random.split(k)
            return sac.update(s, state.params, replay_lib.sample(replay, k_batch, B), k_sac)

        learner, metrics = jax.lax.scan(update, state.sac,
                                        jax.random.split(k_upd, sched.updates_per_iteration))
        ready = replay.size >= sched.learning_starts
        learner = jax.tree.map(lambda a, b: jnp.where(ready, a, b), learner, state.sac)
        metrics = jax.tree.map(jnp.mean, metrics)
        new = state.replace(sac=learner, replay=replay, iteration=state.iteration + 1,
                            env_steps=state.env_steps + sched.env_steps_per_iteration)
        return new, lanes, metrics, ready, episodes

    def take_snapshot(state: OnlineState) -> OnlineState:
        """The policy a call starts from becomes snapshot ``calls`` (the last slot again
        past P calls), with its env steps."""
        j = jnp.minimum(state.calls, P - 1)
        return state.replace(
            snapshots=jax.tree.map(lambda s, a: s.at[j].set(a), state.snapshots,
                                   state.sac.actor),
            snapshot_steps=state.snapshot_steps.at[j].set(state.env_steps),
            calls=state.calls + 1)

    def run_chunks(states: OnlineState, iters):
        """``run_chunk`` of R runs at once (a leading run axis R on every leaf): the loop is
        outside the map over runs, so its phase (training, or the last call's evaluation)
        is one unbatched flag and the evaluation skips the SAC updates (a ``lax.cond``),
        and the loop ends when every run has done its iterations (and, in the last call,
        every evaluation episode)."""
        R = jax.tree.leaves(states)[0].shape[0]
        final = iters == 0
        states = map_local(take_snapshot, (states,))
        one = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), states)

        def one_update(s):  # a SAC update's metrics, for their shapes
            k = jax.random.PRNGKey(0)
            return sac.update(s.sac, s.params, replay_lib.sample(s.replay, k, B), k)[1]

        # the shapes of one update's metrics (traced without the env or the decoder: an
        # eval_shape of a whole decision would trace the MJX step a second time)
        update_shapes = jax.eval_shape(one_update, one)

        def zeros(tree):  # R runs' zeros of one run's shapes
            return jax.tree.map(lambda x: jnp.zeros((R,) + x.shape, x.dtype), tree)

        def no_episodes():
            return {k: jnp.zeros((R,), jnp.float32) for k in EPISODE_KEYS}

        acc0 = {"updates": zeros(update_shapes), "ready": jnp.zeros((R,), jnp.float32),
                "episodes": no_episodes()}

        def evaluating(lanes: Lanes) -> jax.Array:
            return jnp.any(~finished(lanes)[:, E:])

        def cond(carry):
            _, lanes, _, i = carry
            return (i < iters) | (final & (i == 0)) | evaluating(lanes)

        def body(carry):
            states, lanes, acc, i = carry
            training = i < iters
            states, lanes, fresh, (k_upd, step) = map_local(
                lambda s, ln: collect(s, ln, training, i == 0, final), (states, lanes))

            def train_branch(states, lanes):
                return map_local(learn, (states, lanes, fresh, k_upd, step))

            def eval_branch(states, lanes):
                return (states, lanes, zeros(update_shapes), jnp.zeros((R,), bool),
                        no_episodes())

            states, lanes, m, ready, eps = jax.lax.cond(training, train_branch, eval_branch,
                                                        states, lanes)
            r = ready.astype(jnp.float32)
            acc = {"updates": jax.tree.map(lambda a, x: a + r * x, acc["updates"], m),
                   "ready": acc["ready"] + r,
                   "episodes": jax.tree.map(jnp.add, acc["episodes"], eps)}
            return states, lanes, acc, i + 1

        states, lanes, acc, _ = jax.lax.while_loop(cond, body,
                                                   (states, states.lanes, acc0, jnp.int32(0)))
        states = states.replace(lanes=lanes)
        ev = lambda x: jnp.where(final, x, 0).reshape(R, G, Ev)  # noqa: E731
        score = ev(lanes.state.metrics[metric][:, E:].astype(jnp.float32))
        ret, length = ev(lanes.ret[:, E:]), ev(lanes.t[:, E:]).astype(jnp.float32)
        n_ep = acc["episodes"]["episodes"]
        ready = jnp.maximum(acc["ready"], 1.0)
        return states, {
            "eval_env_steps": jnp.where(final, states.snapshot_steps, 0),
            "eval_score": jnp.mean(score, -1), "eval_return": jnp.mean(ret, -1),
            "eval_length": jnp.mean(length, -1),
            "eval_all": jnp.mean((score >= 4).astype(jnp.float32), -1),
            "env_steps": states.env_steps, "train_episodes": n_ep,
            "train_score": acc["episodes"]["score"] / jnp.maximum(n_ep, 1.0),
            "train_return": acc["episodes"]["return"] / jnp.maximum(n_ep, 1.0),
            # a chunk's training transitions: E per iteration
            "train_reward": acc["episodes"]["reward"] / jnp.maximum(iters * E, 1),
            "updates": acc["ready"] * sched.updates_per_iteration,
            **{k: v / ready for k, v in acc["updates"].items()},
        }

    def evaluate(actor, params, env_params, key):
        """Standalone evaluation of one actor; the last chunk call resets every snapshot's
        lanes as this does with key ``state.eval_key``."""
        k_reset, k_run = jax.random.split(key)
        lanes = reset_lanes(jax.random.split(k_reset, Ev), env_params)

        def cond(carry):
            lanes = carry[0]
            return ~jnp.all(finished(lanes))

        def body(carry):
            lanes, k = carry
            k, k_step = jax.random.split(k)
            u = agent.mode(actor, params, lanes.state.obs)
            return run_decision(u, params, lanes, k_step)[0], k

        lanes, _ = jax.lax.while_loop(cond, body, (lanes, k_run))
        return lanes.state.metrics[metric].astype(jnp.float32), lanes.ret, lanes.t

    def run_chunk(state: OnlineState, iters):
        state, metrics = run_chunks(jax.tree.map(lambda x: x[None], state), iters)
        return jax.tree.map(lambda x: x[0], (state, metrics))

    def train(key, run: RunInputs, demos: Optional[DatasetStack]):
        state, _ = init(key, run, demos)
        state, trains = jax.lax.scan(
            lambda s, _: run_chunk(s, jnp.int32(sched.iterations_per_chunk)), state, None,
            length=sched.num_chunks)
        state, last = run_chunk(state, jnp.int32(0))  # every snapshot's evaluation
        return state, chunk_rows(trains, last)

    return OnlineTrainer(config, sched, agent, init, run_chunk, run_chunks, train, evaluate,
                         lambda: demos)


# ---- methods of Table 2 ------------------------------------------------------------------

# registry name -> Table 2 column
TABLE2_COLUMNS = {"bc": "BC+SAC", "spirl-c": "SPiRL-c", "duskill": "DuSkill"}
ONLINE_LEVELS = {"bc": "action", "spirl-c": "skill", "duskill": "skill"}  # online_agent's
TABLE2_METHODS = ("bc", "spirl-c", "duskill")
TABLE2_LEVELS = ("source", "level3")  # rows: Source, Target (= Level 3)
ROW_NAMES = {"source": "Source", "level3": "Target"}


def online_agent(name: str, method: Method, config: OnlineConfig = OnlineConfig()) -> Agent:
    """The SAC agent of the registry method ``name``: BC -> action level with BC's policy
    as the actor; DuSkill -> skill level over DuSkill's hierarchical skill model; SPiRL-c
    -> skill level over its prior and closed-loop decoder (prior-regularized SAC).

    Raises:
      ValueError: a method that has no online variant yet.
    """
    from duskill_mjx.methods.bc import BCConfig, bc_actor

    key = name.lower()
    if key == "bc" and isinstance(method.config, BCConfig):
        return make_action_agent(bc_actor(method.config), method.config.action_size)
    if key == "duskill" and isinstance(method.config, DuSkillConfig):
        skill = make_duskill_skill_model(method.config, sample_steps=config.sample_steps)
        return make_skill_agent(skill)
    if key == "spirl-c":
        from duskill_mjx.methods.spirl import make_spirl_skill_model

        return make_skill_agent(make_spirl_skill_model(method.config))
    raise ValueError(f"method {name!r} has no online (SAC) variant; known: bc, spirl-c, "
                     "duskill")


# ---- host-side driver --------------------------------------------------------------------

def _manager(directory: str, max_to_keep: int = 2):
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(os.path.abspath(directory), options=ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep, create=True))


def _saveable(state) -> dict:
    """The state's non-empty leaves by flat index (orbax refuses zero-size arrays, and an MJX
    Data has some); :func:`_from_saveable` rebuilds the state from them."""
    return {str(i): x for i, x in enumerate(jax.tree.leaves(state)) if math.prod(x.shape) > 0}


def _from_saveable(target, saved: dict):
    """The state shaped like ``target`` (arrays or ShapeDtypeStructs) from ``_saveable``'s dict;
    zero-size leaves are recreated empty."""
    leaves, tree = jax.tree.flatten(target)
    return jax.tree.unflatten(tree, [saved[str(i)] if math.prod(t.shape) > 0
                                     else jnp.zeros(t.shape, t.dtype)
                                     for i, t in enumerate(leaves)])


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=str))


@functools.lru_cache(maxsize=8)
def compiled_programs(trainer: OnlineTrainer):
    """Jitted (init, chunk) over a leading run axis, kept per trainer so that repeated
    drivers (resume) reuse the compiled programs. Runs are vmapped on a GPU and mapped one at
    a time on a CPU (:func:`experts.sharding.map_local`; a leading axis placed over several
    devices by ``experts.sharding.shard_leading`` is split by GSPMD); ``chunk`` donates its
    state. The warm-up trajectories are an argument of ``init``'s program, bound here."""
    init = jax.jit(lambda d, k, r: map_local(lambda kk, rr: trainer.init(kk, rr, d), (k, r)))
    init = functools.partial(init, trainer.demos())
    chunk = jax.jit(trainer.run_chunks, donate_argnums=0)
    return init, chunk


def run_online(trainer: OnlineTrainer, keys: jax.Array, runs: RunInputs, *,
               checkpoint_dir: Optional[str] = None, checkpoint_every: int = 1,
               identity: Optional[dict] = None, log: Callable[[str], None] = print,
               stop_after_chunks: Optional[int] = None,
               groups: Sequence[tuple[str, Sequence[int]]] = ()):
    """Runs R runs (``keys`` (R, 2), ``runs`` with leading R) side by side to the end.

    Log row i is the evaluation of the policy after i training chunks (row 0: after the
    warm-up) and chunk i's training metrics. The training calls log their own metrics as
    they end; the evaluations all run in the last call (each training call keeps the policy
    it starts from), so the rows exist at the end. With ``checkpoint_dir``, the state and
    the calls' metrics are saved every ``checkpoint_every`` chunk calls and at the end, and
    an existing checkpoint there is resumed (its ``identity``, e.g. configs and run names,
    must equal this one's). ``stop_after_chunks`` (training chunks done in this call) ends
    early, as a kill would. ``groups`` ((label, run indices), ...): the warm-up's and every
    chunk's log line is repeated for each group's runs alone, so that a call cut off before
    the final evaluation still leaves each group's (a sweep variant's, a level's) training
    metrics in the log.

    Returns (state, logs): logs[i] is row i's metrics (:func:`chunk_rows`), each a list over
    runs, plus ``chunk`` (i) and ``wall_s`` (seconds since the run started when chunk i's
    training ended, or the warm-up for row 0; the first chunk's includes compiling; a
    resumed run counts the time up to its checkpoint, then this call's); row 0
    also holds ``warmup``, init's warm-up metrics (lists over runs). ``[]`` if stopped
    early.

    Raises:
      ValueError: a checkpoint of another identity, or keys/runs of different lengths.
    """
    import orbax.checkpoint as ocp

    R = keys.shape[0]
    if jax.tree.leaves(runs)[0].shape[0] != R:
        raise ValueError(f"run_online: {R} keys but {jax.tree.leaves(runs)[0].shape[0]} runs")
    sched = trainer.schedule
    init, chunk = compiled_programs(trainer)
    n_dev = jax.local_device_count()
    if n_dev > 1 and R % n_dev == 0:  # several GPUs: each holds R / n_dev whole runs
        from experts.sharding import shard_leading

        keys, runs = shard_leading((keys, runs))
    identity = _jsonable(identity or {})
    # "chunk_program" 2: evaluations beside training (a checkpoint of 1, evaluations after
    # it, has another log layout); 3: SACState holds the run's SACHyper and bare Adam
    # moments (another leaf layout); 4: snapshots evaluated in the last call; 5: and the
    # policy before the warm-up; 6: every group from the same initial states, and
    # SACHyper's kl_to_warmup; 7: and its warmup_kl
    identity = {**identity, "online": _jsonable(dataclasses.asdict(trainer.config)), "runs": R,
                "chunk_program": 7}
    manager = _manager(checkpoint_dir) if checkpoint_dir else None
    t0 = time.perf_counter()

    def spread(v):  # median [min, max] over runs: runs (sweep variants) can differ a lot
        v = np.asarray(v)
        return f"{np.median(v):.3g} [{np.min(v):.3g}, {np.max(v):.3g}]"

    def learner(m, idx):
        m = {k: np.asarray(v)[idx] for k, v in m.items()}
        return (f"train {np.mean(m['train_score']):.2f} ({int(np.sum(m['train_episodes']))} "
                f"ep)  reward {spread(m['train_reward'])}  alpha {spread(m['alpha'])}  cost "
                f"{spread(m['cost'])}  critic {spread(m['critic_loss'])}")

    def show(c, m, wall):
        log(f"chunk {c:>3d} env steps {int(np.max(m['env_steps'])):>8d}  "
            f"{learner(m, slice(None))}  [{wall:.1f} s]")
        for label, idx in groups:
            log(f"chunk {c:>3d} {label}: {learner(m, np.asarray(idx))}")

    def save(i, state, trains, logs):
        manager.save(i, args=ocp.args.Composite(
            state=ocp.args.StandardSave(_saveable(state)),
            meta=ocp.args.JsonSave({"identity": identity, "trains": _jsonable(trains),
                                    "logs": _jsonable(logs), "warmup": _jsonable(warmup),
                                    "warm_s": warm_s})))

    # Calls 0 .. num_chunks - 1 train chunks 1 .. num_chunks (``trains``: their metrics and
    # wall times); call num_chunks evaluates every chunk edge's policy. A checkpoint's step
    # is the number of calls done.
    trains: list[dict] = []
    logs: list[dict] = []
    if manager is not None and manager.latest_step() is not None:
        latest = manager.latest_step()
        target = jax.eval_shape(init, keys, runs)[0]
        restored = manager.restore(latest, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(_saveable(target)), meta=ocp.args.JsonRestore()))
        if json.dumps(restored.meta["identity"], sort_keys=True) != json.dumps(identity,
                                                                               sort_keys=True):
            raise ValueError(f"checkpoint in {checkpoint_dir} was made by another run "
                             "(configs, methods or targets differ); use a new folder")
        state = _from_saveable(target, restored.state)
        trains, logs = restored.meta["trains"], restored.meta["logs"]
        warmup, warm_s = restored.meta["warmup"], restored.meta["warm_s"]
        # wall times go on from the checkpoint's (work lost after it is not counted)
        t0 = time.perf_counter() - (trains[-1]["wall_s"] if trains else warm_s)
        log(f"resumed after chunk {latest} from {checkpoint_dir}")
    else:
        state, warm = init(keys, runs)
        warmup = {k: np.asarray(v).tolist() for k, v in warm.items()}
        log("warm-up: " + ", ".join(f"{k} {np.mean(v):.4f}" for k, v in warmup.items()))
        for label, idx in groups:
            log(f"warm-up {label}: " + ", ".join(
                f"{k} {spread(np.asarray(v)[np.asarray(idx)])}" for k, v in warmup.items()))
        warm_s = time.perf_counter() - t0
    iters = jnp.int32(sched.iterations_per_chunk)
    done_here, stopped = 0, False
    while len(trains) < sched.num_chunks and not logs:
        if stop_after_chunks is not None and done_here >= stop_after_chunks:
            stopped = True
            break
        state, metrics = chunk(state, iters)
        m = {k: np.asarray(v).tolist() for k, v in metrics.items() if k not in EVAL_OUTPUTS}
        wall = time.perf_counter() - t0
        trains.append({**m, "wall_s": wall})
        show(len(trains), m, wall)
        done_here += 1
        if manager is not None and len(trains) % checkpoint_every == 0:
            save(len(trains), state, trains, [])
    if not logs and not stopped:
        state, metrics = chunk(state, jnp.int32(0))
        walls = [warm_s] + [t["wall_s"] for t in trains]
        stacked = {k: np.asarray([t[k] for t in trains]) for k in trains[0] if k != "wall_s"}
        rows = chunk_rows(stacked, {k: np.asarray(v) for k, v in metrics.items()})
        logs = [{"chunk": j, "wall_s": walls[j],
                 **{k: np.asarray(v[j]).tolist() for k, v in rows.items()}}
                for j in range(sched.num_chunks + 1)]
        logs[0]["warmup"] = warmup
        log("evaluation after each chunk (mean stages over runs): " + "  ".join(
            f"{int(np.max(r['env_steps']))}: {np.mean(r['eval_score']):.2f}" for r in logs)
            + f"; before the warm-up {np.mean(logs[0]['start_score']):.2f}"
            + f"  [{time.perf_counter() - t0:.1f} s]")
        if manager is not None:
            save(sched.num_chunks + 1, state, trains, logs)
    if manager is not None:
        manager.wait_until_finished()
        manager.close()
    return state, logs


# ---- Table 2 -----------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Table2Config:
    """What a Table 2 (or single online) run computes. Defaults: the paper's protocol."""

    data: str  # dataset root (``duskill-mjx datasets``)
    out: str  # output folder
    methods: tuple[str, ...] = TABLE2_METHODS
    levels: tuple[str, ...] = TABLE2_LEVELS
    targets: Optional[tuple[str, ...]] = None  # target config names; None: all few-shot
    #   configurations of each level (Source 3, Level 3 9: 36 runs per method with 3 seeds)
    targets_per_level: Optional[int] = None  # keep the first N targets of each level
    seeds: int = 3  # paper: 3 seeds
    seed: int = 0
    domain: str = "speed"  # paper: Table 2 is the speed domain
    pretrain_steps: Optional[int] = None  # None: the method's num_steps (paper 1e5)
    pretrain_chunk: int = 5000
    models: Optional[str] = None  # a Table-1 output folder whose models/<method>/
    #   <domain>_<level> pretrained parameters are reused instead of pretraining
    model_configs: tuple = ()  # ((method, config), ...) overriding the paper defaults
    online: OnlineConfig = OnlineConfig()
    checkpoint_every: int = 1
    sweep: tuple = ()  # ((SACConfig field of sac.SWEEPABLE, (value, ...)), ...): every
    #   combination of the values runs beside the others, with the same seeds (a variant
    #   sets those fields of online.sac); (): online.sac alone

    def __post_init__(self):
        from experts import suite

        for m in self.methods:
            if m.lower() not in TABLE2_COLUMNS:
                raise ValueError(f"unknown online method {m!r}; known: {', '.join(TABLE2_COLUMNS)}")
        for lv in self.levels:
            suite.parse_level(lv)
        if not self.methods or not self.levels:
            raise ValueError("Table2Config needs at least one method and one level")
        for name in ("seeds", "pretrain_chunk", "checkpoint_every"):
            v = getattr(self, name)
            if not _is_int(v) or v < 1:
                raise ValueError(f"Table2Config.{name} must be an int >= 1, got {v!r}")
        if self.targets_per_level is not None and self.targets_per_level < 1:
            raise ValueError(f"Table2Config.targets_per_level must be >= 1, got "
                             f"{self.targets_per_level}")
        names = [n for n, _ in self.sweep]
        for n, vals in self.sweep:
            if n not in SWEEPABLE:
                raise ValueError(f"Table2Config.sweep: {n!r} is not a per-run SAC setting; "
                                 f"known: {', '.join(SWEEPABLE)}")
            if not isinstance(vals, tuple) or not vals:
                raise ValueError(f"Table2Config.sweep: {n} needs a non-empty tuple of values, "
                                 f"got {vals!r}")
        if len(set(names)) != len(names):
            raise ValueError(f"Table2Config.sweep names a field twice: {names}")
        # each combination is a valid SACConfig, and one for each method's agent level
        for _, v in sweep_variants(self):
            for m in self.methods:
                try:
                    check_level(ONLINE_LEVELS[m.lower()],
                                dataclasses.replace(self.online.sac, **v))
                except ValueError as e:
                    raise ValueError(f"{e}: run {m} in a command of its own") from None


def sweep_variants(cfg: Table2Config) -> list[tuple[str, dict]]:
    """(label, {SACConfig field: value}) of every combination of ``cfg.sweep``, the first
    values of every field first; [("", {})] without a sweep.

    Raises:
      ValueError: a combination that is no valid SACConfig (the field is named).
    """
    if not cfg.sweep:
        return [("", {})]
    names = [n for n, _ in cfg.sweep]
    out = []
    for combo in itertools.product(*[vals for _, vals in cfg.sweep]):
        values = dict(zip(names, combo))
        dataclasses.replace(cfg.online.sac, **values)  # validates
        out.append((" ".join(f"{n}={v}" for n, v in values.items()), values))
    return out


def level_targets(cfg: Table2Config) -> dict:
    """level -> the TaskConfigs of its few-shot split that the run uses.

    Raises:
      ValueError: a requested target name that is in none of the levels.
    """
    from experts import suite

    out = {}
    for lv in cfg.levels:
        ts = list(suite.configs(lv, "fewshot"))
        if cfg.targets is not None:
            ts = [t for t in ts if t.name in cfg.targets]
        out[lv] = ts[:cfg.targets_per_level] if cfg.targets_per_level else ts
    if cfg.targets is not None:
        known = {t.name for ts in out.values() for t in ts}
        missing = [t for t in cfg.targets if t not in known]
        if missing:
            raise ValueError(f"targets {missing} are not few-shot configs of levels "
                             f"{list(cfg.levels)}")
    for lv, ts in out.items():
        if not ts:
            raise ValueError(f"level {lv!r} has no target left to run")
    return out


def _pretrained(cfg: Table2Config, name: str, method: Method, log) -> Any:
    """The method's pretrained params (L x seeds, ...) for cfg.levels, level-major."""
    from duskill_mjx.data import stack_datasets, to_device
    from experts.dataset_format import load_dataset
    from train.pretrain import PretrainConfig, pretrain

    if cfg.models:
        parts = []
        for lv in cfg.levels:
            part = load_models(cfg.models, name, cfg.domain, lv, method)
            seeds = jax.tree.leaves(part)[0].shape[0]
            if seeds != cfg.seeds:
                raise ValueError(f"the {name} models of {cfg.domain}/{lv} in {cfg.models} have "
                                 f"{seeds} seeds; this run asks for seeds={cfg.seeds}")
            parts.append(part)
            log(f"[{method.name}] pretrained params of {cfg.domain}/{lv} from {cfg.models}")
        return jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
    data = [to_device(load_dataset(cfg.data, cfg.domain, lv, "train")) for lv in cfg.levels]
    pcfg = PretrainConfig(steps=cfg.pretrain_steps, chunk=cfg.pretrain_chunk, seeds=cfg.seeds,
                          seed=cfg.seed,
                          checkpoint_dir=os.path.join(cfg.out, "pretrain", name, "checkpoints"))
    steps = cfg.pretrain_steps or method.config.num_steps
    log(f"[{method.name}] pretraining {len(data)} level(s) x {cfg.seeds} seed(s), {steps} steps")
    state, _ = pretrain(method, stack_datasets(data, method.horizon), pcfg,
                        log=lambda m: log(f"[{method.name}] pretrain {m}"))
    return state.params


def _demo_stack(cfg: Table2Config, targets: dict, horizon: int):
    """(DatasetStack of one trajectory per (level, target, seed), run descriptions)."""
    from duskill_mjx.data import stack_datasets, to_device
    from experts.dataset_format import load_dataset

    demos, runs = [], []
    for li, lv in enumerate(cfg.levels):
        for ti, t in enumerate(targets[lv]):
            full = to_device(load_dataset(cfg.data, cfg.domain, lv, "fewshot", t.name))
            n = int(full.lengths.shape[0])
            for s in range(cfg.seeds):
                j = s % n  # the single warm-up trajectory: a different one per seed if there are
                demos.append(jax.tree.map(lambda x: x[j:j + 1], full))
                runs.append(dict(level=lv, level_index=li, target=t.name,
                                 sequence=t.sequence, omega=list(t.omega), seed=cfg.seed + s,
                                 demo_trajectory=j))
    return stack_datasets(demos, horizon), runs


def _method(cfg: Table2Config, name: str) -> Method:
    from duskill_mjx.methods import make_method

    return make_method(name, dict(cfg.model_configs).get(name))


def run_method(cfg: Table2Config, name: str, log: Callable[[str], None] = print) -> dict:
    """All online runs of one method (levels x targets x seeds, one program); writes and
    returns its record (``online/<method>/result.json``)."""
    import envs

    method = _method(cfg, name)
    agent = online_agent(name, method, cfg.online)
    targets = level_targets(cfg)
    t0 = time.perf_counter()
    params = _pretrained(cfg, name, method, log)
    pretrain_s = time.perf_counter() - t0
    demos, base_info = _demo_stack(cfg, targets, method.horizon)
    variants = sweep_variants(cfg)
    # variant-major: run v * n + i is variant v of (level, target, seed) i, whose warm-up
    # trajectory and PRNG key are the same in every variant (a paired comparison)
    n = len(base_info)
    run_info = [dict(r, **({"variant": label, "sweep": values} if cfg.sweep else {}))
                for label, values in variants for r in base_info]
    R = len(run_info)
    index = np.asarray([r["level_index"] * cfg.seeds + (r["seed"] - cfg.seed) for r in run_info])
    env_params = envs.stack_params([envs.make_params(r["sequence"], cfg.domain, r["omega"])
                                    for r in run_info])
    per_variant = [sac_hyper(agent, dataclasses.replace(cfg.online.sac, **values))
                   for _, values in variants]
    hypers = [h for h in per_variant for _ in base_info]
    runs = RunInputs(params=jax.tree.map(lambda x: jnp.asarray(x)[index], params),
                     env_params=env_params,
                     demo_index=jnp.asarray(np.arange(R) % n, jnp.int32),
                     hyper=jax.tree.map(lambda *x: jnp.stack(x), *hypers))
    keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(r["seed"]), 1 + i % n)
                      for i, r in enumerate(run_info)])
    env = envs.MultiStageEnv()
    trainer = make_train(cfg.online, env, method, agent, demos)
    sch = trainer.schedule
    log(f"[{method.name}] {R} online runs in one program on {jax.devices()[0].device_kind}: "
        f"{cfg.online.num_envs} envs each, {sch.num_chunks} chunks x "
        f"{sch.iterations_per_chunk} iterations x {sch.env_steps_per_iteration} env steps, "
        f"{sch.updates_per_iteration} updates per iteration")
    identity = {"method": name, "model": dataclasses.asdict(method.config),
                "runs": run_info, "domain": cfg.domain, "pretrain_steps": cfg.pretrain_steps,
                "models": cfg.models, "sweep": _jsonable(cfg.sweep)}
    t1 = time.perf_counter()
    _, logs = run_online(trainer, keys, runs,
                         checkpoint_dir=os.path.join(cfg.out, "online", name, "checkpoints"),
                         checkpoint_every=cfg.checkpoint_every, identity=identity,
                         log=lambda m: log(f"[{method.name}] {m}"), groups=_log_groups(run_info))
    online_s = time.perf_counter() - t1
    record = summarize(cfg, name, method, run_info, logs)
    record.update(wall_s=dict(pretrain=pretrain_s, online=online_s,
                              online_first_chunk=logs[1]["wall_s"] if len(logs) > 1 else None),
                  device=jax.devices()[0].device_kind, schedule=sch._asdict(),
                  online=_jsonable(dataclasses.asdict(cfg.online)),
                  config={"method": method.name, **_jsonable(dataclasses.asdict(method.config))},
                  commit=git_commit(), logs=logs)
    write_text(os.path.join(cfg.out, "online", name, "result.json"),
                  json.dumps(record, indent=1))
    return record


def _log_groups(run_info: list) -> list[tuple[str, list[int]]]:
    """(label, run indices) of each (sweep variant, level), in run order, for the log."""
    groups: dict[str, list[int]] = {}
    for i, r in enumerate(run_info):
        label = f"{r['variant']}, {r['level']}" if "variant" in r else r["level"]
        groups.setdefault(label, []).append(i)
    return list(groups.items())


def summarize(cfg: Table2Config, name: str, method: Method, run_info: list, logs: list) -> dict:
    """Per level: the final evaluation's mean and std over seeds (each seed averaged over
    its targets), and the learning curve (the same statistic at every chunk edge). With a
    sweep, ``levels`` is the first variant's and ``variants`` lists every variant's."""
    steps = [int(np.max(r["env_steps"])) for r in logs]
    variants = sweep_variants(cfg)
    finished = len(logs) == (cfg.online.total_env_steps // cfg.online.chunk_env_steps) + 1
    record = dict(format=RESULT_FORMAT, method=method.name, key=name,
                  column=TABLE2_COLUMNS[name], domain=cfg.domain, seeds=cfg.seeds,
                  levels=_level_stats(cfg, name, run_info, logs, variants[0][0]),
                  env_steps=steps, finished=finished,
                  eval_episodes_per_run=cfg.online.eval_envs, runs=run_info)
    if cfg.sweep:
        record["variants"] = [dict(label=label, values=values,
                                   levels=_level_stats(cfg, name, run_info, logs, label))
                              for label, values in variants]
    return record


def _level_stats(cfg: Table2Config, name: str, run_info: list, logs: list, variant: str) -> dict:
    """summarize's per-level statistics over the runs of one sweep ``variant`` label ("":
    no sweep)."""
    from train import paper_results

    levels = {}
    mine = [i for i, ri in enumerate(run_info) if ri.get("variant", "") == variant]

    def stats(score, runs):  # mean and std over seeds of each seed's mean over its targets
        score = np.asarray(score)
        per_seed = [float(np.mean([score[i] for i in runs
                                   if run_info[i]["seed"] == cfg.seed + s]))
                    for s in range(cfg.seeds)]
        return dict(mean=float(np.mean(per_seed)), std=float(np.std(per_seed)),
                    per_seed=per_seed)

    for lv in cfg.levels:
        runs = [i for i in mine if run_info[i]["level"] == lv]  # this level's runs
        curve = [stats(r["eval_score"], runs) for r in logs]
        final = np.asarray(logs[-1]["eval_score"])
        per_target = {}
        for i in runs:
            per_target.setdefault(run_info[i]["target"], []).append(float(final[i]))
        paper_key = "bc+sac" if name == "bc" else name
        paper = paper_results.TABLE2.get(paper_key)
        row = TABLE2_LEVELS.index(lv) if lv in TABLE2_LEVELS else None
        levels[lv] = dict(
            row=ROW_NAMES.get(lv, lv), mean=curve[-1]["mean"], std=curve[-1]["std"],
            per_seed=curve[-1]["per_seed"],
            per_target={k: float(np.mean(v)) for k, v in per_target.items()},
            curve=curve,
            # the policy before the warm-up (the priors; BC's pretrained policy)
            start=stats(logs[0]["start_score"], runs) if "start_score" in logs[0] else None,
            learner=_learner_medians(logs, runs),
            # final minus the warmed-up policy's score, per run (the same initial states)
            change=stats(final.astype(np.float64)
                         - np.asarray(logs[0]["eval_score"], np.float64), runs),
            paper=(dict(mean=paper[row][0], std=paper[row][1])
                   if paper is not None and row is not None else None))
    return levels


# sweep tables' learner columns (record key: header): train_score and train_reward are
# what the sampling policy achieves (stages over the training episodes that ended in the
# last chunk; reward per transition), which tells "explores nothing useful" from "learns
# the wrong thing"
LEARNER_COLUMNS = {"train_score": "train", "train_reward": "reward", "alpha": "alpha",
                   "cost": "c(s)", "q": "Q", "critic_loss": "critic loss"}
LEARNER_KEYS = tuple(LEARNER_COLUMNS)


def _learner_medians(logs: list, runs: list) -> Optional[dict]:
    """Median over ``runs`` (indices) of the last training chunk's training score (over
    the runs where a training episode ended; None if none did), reward per transition,
    temperature, regularizer c(s) (KL to the prior, or log pi), Q and critic loss (means
    over the chunk); None without a trained chunk or those metrics."""
    if len(logs) < 2 or not runs:
        return None
    last = logs[-1]
    if any(k not in last for k in LEARNER_KEYS + ("train_episodes",)):
        return None
    # the training score over the runs where an episode ended, the rest over all runs
    over = {k: runs for k in LEARNER_KEYS}
    over["train_score"] = [i for i in runs if last["train_episodes"][i] > 0]
    return {k: float(np.median([last[k][i] for i in over[k]])) if over[k] else None
            for k in LEARNER_KEYS}


def _fmt(m, s) -> str:
    return f"{m:.2f} ± {s:.2f}"


def _start_note(records: list[dict], levels) -> str:
    """A line with each method's policy before the warm-up (the priors, or BC's pretrained
    policy; what the regularizer pulls towards unless kl_to_warmup), per level."""
    parts = [f"{r['column']} {ROW_NAMES.get(lv, lv)} "
             f"{_fmt(r['levels'][lv]['start']['mean'], r['levels'][lv]['start']['std'])}"
             for r in records for lv in levels if r["levels"][lv].get("start") is not None]
    return ("Before the warm-up (the priors, or BC's pretrained policy): "
            + "; ".join(parts) + ".\n") if parts else ""


def write_table2(cfg: Table2Config, records: list[dict], wall_s: float) -> dict:
    """Writes table2.md, table2.csv, curves.csv, curves.png and table2.json into cfg.out,
    and with a sweep sweep_<method>.md (every variant's curve per level; the others show
    the first variant); returns the JSON record."""
    from train import paper_results

    if cfg.sweep:
        for r in records:
            write_text(os.path.join(cfg.out, f"sweep_{r['key']}.md"),
                       "\n".join(sweep_table(r, lv) for lv in cfg.levels))
    by = {r["key"]: r for r in records}
    cols = [k for k in TABLE2_COLUMNS if k in by or k == "spirl-c"]
    head = ["Level"]
    for k in cols:
        head += [f"{TABLE2_COLUMNS[k]} (ours)", f"{TABLE2_COLUMNS[k]} (paper)"]
    md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows_csv = [["level", "method", "mean", "std", "per_seed", "paper_mean", "paper_std"]]
    for lv in cfg.levels:
        cells = [ROW_NAMES.get(lv, lv)]
        for k in cols:
            paper = paper_results.TABLE2.get("bc+sac" if k == "bc" else k)
            row = TABLE2_LEVELS.index(lv) if lv in TABLE2_LEVELS else None
            pm = paper[row] if paper is not None and row is not None else None
            if k in by:
                c = by[k]["levels"][lv]
                cells.append(_fmt(c["mean"], c["std"]))
                rows_csv.append([lv, TABLE2_COLUMNS[k], f"{c['mean']:.4f}", f"{c['std']:.4f}",
                                 " ".join(f"{v:.4f}" for v in c["per_seed"]),
                                 "" if pm is None else pm[0], "" if pm is None else pm[1]])
            else:
                cells.append("not run")
            cells.append("—" if pm is None else _fmt(*pm))
        md.append("| " + " | ".join(cells) + " |")
    device = jax.devices()[0].device_kind
    note = (f"\nMean stages completed (0..4) at the last evaluation "
            f"({cfg.online.total_env_steps:,} env steps), {cfg.online.eval_envs} episodes per "
            f"run; mean ± std over {cfg.seeds} seed(s), each seed averaged over its targets. "
            f"Speed domain; Source = source level, Target = Level 3. Targets: "
            + "; ".join(f"{ROW_NAMES.get(lv, lv)} {', '.join(t.name for t in ts)}"
                        for lv, ts in level_targets(cfg).items())
            + f". Card: {device}; wall {wall_s:.0f} s.\n"
            + (f"SAC settings: the sweep's first variant ({sweep_variants(cfg)[0][0]}); every "
               f"variant in sweep_<method>.md.\n" if cfg.sweep else "")
            + _start_note(records, cfg.levels))
    write_text(os.path.join(cfg.out, "table2.md"), "\n".join(md) + "\n" + note)
    buf = io.StringIO()
    csv.writer(buf).writerows(rows_csv)
    write_text(os.path.join(cfg.out, "table2.csv"), buf.getvalue())
    curves = [["method", "level", "env_steps", "mean", "std", "per_seed"]]
    series = []
    for r in records:
        for lv in cfg.levels:
            pts = []
            for steps, c in zip(r["env_steps"], r["levels"][lv]["curve"]):
                curves.append([r["column"], lv, steps, f"{c['mean']:.4f}", f"{c['std']:.4f}",
                               " ".join(f"{v:.4f}" for v in c["per_seed"])])
                pts.append((steps, c["mean"], c["std"]))
            series.append((r["column"], lv, pts))
    buf = io.StringIO()
    csv.writer(buf).writerows(curves)
    write_text(os.path.join(cfg.out, "curves.csv"), buf.getvalue())
    png = draw_curves(series, [ROW_NAMES.get(lv, lv) for lv in cfg.levels], list(cfg.levels),
                      cfg.online.total_env_steps)
    write_bytes(os.path.join(cfg.out, "curves.png"), png)
    record = dict(format="duskill-mjx-table2-v1", device=device, seeds=cfg.seeds,
                  seed=cfg.seed, domain=cfg.domain, wall_s=wall_s, commit=git_commit(),
                  online=_jsonable(dataclasses.asdict(cfg.online)),
                  methods={r["key"]: {k: v for k, v in r.items() if k != "logs"}
                           for r in records})
    write_text(os.path.join(cfg.out, "table2.json"), json.dumps(record, indent=1))
    return record


_COLORS = {"BC+SAC": (214, 39, 40), "SPiRL-c": (31, 119, 180), "DuSkill": (44, 160, 44),
           "SPiRL-c*": (255, 127, 14), "FIST*": (148, 103, 189)}


def draw_curves(series, titles, levels, max_steps: int, width: int = 900,
                height: int = 380, x_label: str = "env steps") -> bytes:
    """PNG (bytes) of learning curves: one panel per level, stages completed (0..4)
    against ``x_label`` (env steps; few-shot trajectories for the few-shot curve), a line
    per method with a band of +- std over seeds.

    ``series``: [(method column, level, [(env_steps, mean, std), ...]), ...].
    """
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (width, height), "white")
    d = ImageDraw.Draw(img)
    n = len(levels)
    pw = width // n
    for p, (lv, title) in enumerate(zip(levels, titles)):
        x0, x1 = p * pw + 55, (p + 1) * pw - 15
        y0, y1 = 30, height - 50

        def xy(s, v):
            return (x0 + (x1 - x0) * s / max(max_steps, 1), y1 - (y1 - y0) * v / 4.0)

        d.rectangle([x0, y0, x1, y1], outline=(0, 0, 0))
        for v in range(5):
            y = xy(0, v)[1]
            d.line([x0, y, x1, y], fill=(225, 225, 225))
            d.text((x0 - 18, y - 6), str(v), fill=(0, 0, 0))
        for k in range(7):
            s = max_steps * k / 6
            x = xy(s, 0)[0]
            d.line([x, y1, x, y1 + 4], fill=(0, 0, 0))
            d.text((x - 12, y1 + 8), f"{s / 1000:.0f}k" if max_steps >= 6000 else f"{s:.3g}",
                   fill=(0, 0, 0))
        d.text(((x0 + x1) // 2 - 30, 10), f"{title} ({lv})", fill=(0, 0, 0))
        d.text(((x0 + x1) // 2 - 25, height - 22), x_label, fill=(0, 0, 0))
        d.text((p * pw + 2, (y0 + y1) // 2), "stages", fill=(0, 0, 0))
        legend_y = y0 + 6
        for col, slv, pts in series:
            if slv != lv or not pts:
                continue
            color = _COLORS.get(col, (90, 90, 90))
            light = tuple(int(c + (255 - c) * 0.75) for c in color)
            band = [xy(s, min(4, m + sd)) for s, m, sd in pts] + \
                   [xy(s, max(0, m - sd)) for s, m, sd in reversed(pts)]
            if len(pts) > 1:
                d.polygon(band, fill=light)
            line = [xy(s, m) for s, m, _ in pts]
            if len(line) > 1:
                d.line(line, fill=color, width=2)
            for q in line:
                d.ellipse([q[0] - 2, q[1] - 2, q[0] + 2, q[1] + 2], fill=color)
            d.line([x1 - 90, legend_y + 6, x1 - 70, legend_y + 6], fill=color, width=2)
            d.text((x1 - 65, legend_y), col, fill=(0, 0, 0))
            legend_y += 14
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def run_table2(cfg: Table2Config, log: Callable[[str], None] = print) -> dict:
    """Every method of ``cfg`` (one program each), then the table, curves and record."""
    t0 = time.perf_counter()
    records = [run_method(cfg, m.lower(), log) for m in cfg.methods]
    return write_table2(cfg, records, time.perf_counter() - t0)


# ---- presets and CLI ---------------------------------------------------------------------

def tiny_preset() -> dict:
    """Settings small enough for a CPU in a few minutes (a smoke test of the whole path,
    not a result): small networks, 20-step pretraining, 2 envs, 40-step episodes."""
    from duskill_mjx.methods.bc import BCConfig
    from duskill_mjx.methods.spirl import SPiRLConfig

    return dict(
        online=OnlineConfig(total_env_steps=80, num_envs=2, chunk_env_steps=40,
                            updates_per_iteration=2, learning_starts=4, eval_envs=1,
                            max_steps=40, warmup_steps=5,
                            sample_steps=None,
                            sac=SACConfig(hidden=32, depth=2, batch_size=16)),
        model_configs=(("duskill", DuSkillConfig(hidden=32, depth=2, diffusion_steps=5,
                                                 batch_size=32, latent_rho=8, latent_sigma=8)),
                       ("bc", BCConfig(hidden=32, depth=2, batch_size=32)),
                       ("spirl-c", SPiRLConfig(hidden=32, depth=2, batch_size=32, latent=8))),
        pretrain_steps=20, pretrain_chunk=10, targets_per_level=1)


def _sac_value(name: str, text: str):
    """A --sac / --sweep value of SACConfig field ``name`` (int for actor_start and
    kl_to_warmup, else a float); ValueError naming both if ``name`` is not per-run or
    ``text`` no number."""
    if name not in SWEEPABLE:
        raise ValueError(f"unknown SAC setting {name!r}; known: {', '.join(SWEEPABLE)}")
    integer = name in ("actor_start", "kl_to_warmup")
    try:
        return int(text) if integer else float(text)
    except ValueError:
        kind = "an int" if integer else "a number"
        raise ValueError(f"{name}={text!r}: the value must be {kind}") from None


def parse_assignments(items, many: bool) -> tuple:
    """((name, value), ...) from ``--sac NAME=VALUE`` items, or ((name, (value, ...)), ...)
    from ``--sweep NAME=V1,V2`` items (``many``).

    Raises:
      ValueError: an item without '=', an unknown name, a value that is no number, or a
        name given twice.
    """
    out, seen = [], set()
    for item in items or ():
        name, eq, text = item.partition("=")
        name = name.strip().replace("-", "_")
        if not eq or not text.strip():
            raise ValueError(f"{item!r}: expected NAME=VALUE" + (",VALUE..." if many else ""))
        if name in seen:
            raise ValueError(f"{name} is given twice")
        seen.add(name)
        if many:
            out.append((name, tuple(_sac_value(name, t.strip()) for t in text.split(","))))
        else:
            out.append((name, _sac_value(name, text.strip())))
    return tuple(out)


def _online_config(args, base: OnlineConfig) -> OnlineConfig:
    over = {}
    for arg, field in (("env_steps", "total_env_steps"), ("num_envs", "num_envs"),
                       ("chunk_env_steps", "chunk_env_steps"), ("eval_envs", "eval_envs"),
                       ("max_steps", "max_steps"), ("sample_steps", "sample_steps"),
                       ("warmup_steps", "warmup_steps"), ("updates", "updates_per_iteration")):
        v = getattr(args, arg, None)
        if v is not None:
            over[field] = v
    sac = dict(parse_assignments(getattr(args, "sac", None), many=False))
    if sac:
        over["sac"] = dataclasses.replace(base.sac, **sac)
    return dataclasses.replace(base, **over)


def _table2_config(args, methods, levels, targets=None) -> Table2Config:
    preset = tiny_preset() if args.tiny else {}
    online = _online_config(args, preset.get("online", OnlineConfig()))
    return Table2Config(
        data=args.data, out=args.out, methods=tuple(methods), levels=tuple(levels),
        targets=targets,
        targets_per_level=(preset.get("targets_per_level") if getattr(args, "targets_per_level",
                                                                        None) is None
                           else args.targets_per_level),
        seeds=args.seeds, seed=args.seed,
        pretrain_steps=args.pretrain_steps or preset.get("pretrain_steps"),
        pretrain_chunk=args.pretrain_chunk or preset.get("pretrain_chunk", 5000),
        models=args.models or None, model_configs=preset.get("model_configs", ()),
        online=online, checkpoint_every=args.checkpoint_every,
        sweep=parse_assignments(getattr(args, "sweep", None), many=True))


def cmd_online(args) -> int:
    """``duskill-mjx online``: one method on one target, N seeds vmapped."""
    from train.cli import _enable_compilation_cache

    try:
        cfg = _table2_config(args, [args.method], [args.level],
                             targets=(args.target,) if args.target else None)
        if not args.target:
            cfg = dataclasses.replace(cfg, targets_per_level=1)
        args.target = level_targets(cfg)[args.level][0].name
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    _enable_compilation_cache()
    try:
        rec = run_method(cfg, args.method.lower(), log=lambda m: print(m, flush=True))
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    folder = os.path.join(cfg.out, "online", args.method.lower())
    if cfg.sweep:
        table = sweep_table(rec, args.level)
        write_text(os.path.join(folder, "sweep.md"), table)
        print(table, end="")
    c = rec["levels"][args.level]
    print(f"{rec['column']} on {args.target} ({args.level}): {_fmt(c['mean'], c['std'])} "
          f"stages after {rec['env_steps'][-1]} env steps"
          + (" (the sweep's first variant)" if cfg.sweep else "")
          + f"; {os.path.join(folder, 'result.json')}")
    return 0


def sweep_table(record: dict, level: str) -> str:
    """Markdown: one row per sweep variant of ``record`` (run_method's, with a sweep): the
    mean stages completed at every evaluation, the last one's mean ± std over seeds, and
    the learner at the last training chunk (medians over the variant's runs)."""
    steps = record["env_steps"]
    head = ["variant"] + [f"{s // 1000}k" if s % 1000 == 0 and s else str(s) for s in steps] \
        + ["final", "final - 0"] + list(LEARNER_COLUMNS.values())
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for v in record["variants"]:
        c = v["levels"][level]
        learner = c.get("learner")
        lines.append("| " + " | ".join(
            [v["label"]] + [f"{p['mean']:.2f}" for p in c["curve"]] + [_fmt(c["mean"], c["std"])]
            + [_fmt(c["change"]["mean"], c["change"]["std"]) if c.get("change") else "—"]
            + [f"{learner[k]:.3g}" if learner and learner[k] is not None else "—"
               for k in LEARNER_KEYS]) + " |")
    note = _SWEEP_NOTE.format(column=record["column"], level=level, seeds=record["seeds"],
                              episodes=record["eval_episodes_per_run"], card=record["device"])
    return "\n".join(lines) + "\n\n" + note + "\n" + _start_note([record], [level])


# The sweep table's footnote: what each column is (filled in by sweep_table).
_SWEEP_NOTE = (
    "{column}, {level}, {seeds} seed(s) per variant, {episodes} evaluation episodes per run "
    "and evaluation; final - 0: the final score minus the warmed-up policy's, per run, on "
    "the same initial states (mean ± std over seeds); train (the sampling policy's mean "
    "stages in the training episodes that ended in the last chunk), reward (its env reward "
    "per transition), alpha, c(s) (the regularizer: KL to the prior, or to the warmed-up "
    "policy with kl_to_warmup=1), Q and critic loss: the last training chunk's means, median "
    "over the variant's runs; card: {card}.")


def cmd_table2(args) -> int:
    """``duskill-mjx table2``: Table 2 (speed; Source and Target) for each method."""
    from train.cli import _enable_compilation_cache

    try:
        cfg = _table2_config(args, args.methods, TABLE2_LEVELS)
        level_targets(cfg)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    _enable_compilation_cache()
    try:
        run_table2(cfg, log=lambda m: print(m, flush=True))
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    with open(os.path.join(cfg.out, "table2.md")) as f:
        print(f.read())
    print(f"wrote table2.md, table2.csv, curves.csv, curves.png, table2.json to {cfg.out}")
    return 0


def _common_args(p) -> None:
    p.add_argument("--data", required=True, help="dataset folder (from `duskill-mjx datasets`)")
    p.add_argument("--seeds", type=int, default=3, help="seeds per target (default 3)")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--models", default="", help="a Table-1 output folder: reuse its "
                   "models/<method>/speed_<level> pretrained parameters instead of pretraining")
    p.add_argument("--pretrain-steps", type=int, default=0, help="default: the method's (1e5)")
    p.add_argument("--pretrain-chunk", type=int, default=0, help="default 5000")
    p.add_argument("--env-steps", type=int, default=None, help="env steps per run (3e5)")
    p.add_argument("--num-envs", type=int, default=None, help="training envs per run (50)")
    p.add_argument("--chunk-env-steps", type=int, default=None,
                   help="env steps between evaluations/checkpoints (50000)")
    p.add_argument("--eval-envs", type=int, default=None, help="evaluation episodes (10)")
    p.add_argument("--max-steps", type=int, default=None, help="episode cap (env's 3000)")
    p.add_argument("--sample-steps", type=int, default=None,
                   help="DuSkill decoder sampler steps (default: the full K = 50)")
    p.add_argument("--warmup-steps", type=int, default=None, help="warm-up updates (1000)")
    p.add_argument("--updates", type=int, default=None, help="SAC updates per iteration")
    p.add_argument("--checkpoint-every", type=int, default=1, help="chunks between checkpoints")
    p.add_argument("--sac", action="append", metavar="NAME=VALUE",
                   help="a SAC setting for every run (repeatable): " + ", ".join(SWEEPABLE))
    p.add_argument("--sweep", action="append", metavar="NAME=V1,V2",
                   help="run every combination of these SAC settings side by side in one "
                        "program, the same seeds in each (repeatable; names as --sac); "
                        "writes sweep.md (online) or sweep_<method>.md (table2), and the "
                        "tables and curves show the first combination")
    p.add_argument("--tiny", action="store_true", help="CPU smoke-test preset: tiny networks, "
                   "80 env steps, 40-step episodes, 1 target per level (not a result)")


def add_online_parsers(subparsers) -> None:
    """Registers ``online`` and ``table2`` on the CLI's subparsers."""
    from experts.suite import LEVELS

    o = subparsers.add_parser(
        "online", help="online SAC from a pretrained model on one target",
        description="Pretrains the method on DATA/speed/<level>/train.npz (or reuses "
        "--models), warms its policy up on one trajectory of the target's few-shot set, then "
        "trains it online with SAC in MJX (skill level with the KL to the priors for DuSkill, "
        "action level for BC), N seeds vmapped in one program; evaluations every "
        "--chunk-env-steps. Running it again on the same --out resumes.")
    _common_args(o)
    o.add_argument("--method", default="duskill", choices=list(TABLE2_METHODS))
    o.add_argument("--level", default="level3", choices=list(LEVELS))
    o.add_argument("--target", default="",
                   help="few-shot config name of the level, e.g. puck-button-drawer-door_0-6-2-2 "
                        "(default: the level's first)")
    o.add_argument("--out", default="out/online", help="run folder (default %(default)s)")
    o.set_defaults(func=cmd_online)

    t = subparsers.add_parser(
        "table2", help="the paper's Table 2 (online RL, speed) and learning curves",
        description="For each method (default BC+SAC and DuSkill): pretraining on the source "
        "and Level-3 training sets (or --models), then every online run (both levels x their "
        "few-shot targets x seeds) in one program; writes table2.md/.csv with the paper's "
        "numbers, curves.csv/.png (evaluation vs env steps) and table2.json. Resumes from "
        "--out.")
    _common_args(t)
    t.add_argument("--methods", nargs="+", default=list(TABLE2_METHODS),
                   choices=list(TABLE2_METHODS))
    t.add_argument("--targets-per-level", type=int, default=None,
                   help="run only each level's first N few-shot targets (default: all, "
                        "Source 3 and Level 3 9)")
    t.add_argument("--out", default="out/table2", help="output folder (default %(default)s)")
    t.set_defaults(func=cmd_table2)


__all__ = ["Lanes", "OnlineConfig", "OnlineState", "OnlineTrainer", "RunInputs", "Schedule",
           "TABLE2_COLUMNS", "TABLE2_LEVELS", "TABLE2_METHODS", "Table2Config",
           "add_online_parsers", "cmd_online", "cmd_table2", "compiled_programs", "draw_curves",
           "level_targets", "make_train", "online_agent", "parse_assignments", "run_method",
           "run_online", "run_table2", "schedule", "summarize", "sweep_table", "sweep_variants",
           "tiny_preset", "warmup_config", "warmup_regularizer", "write_table2"]
