"""Online RL inside jit (the paper's "Downstream Policy Learning" with SAC).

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

Table 2 and the ``online`` and ``table2`` commands, which drive this trainer, are in
:mod:`train.table2`; :func:`parse_assignments` here reads the commands' ``--sac`` /
``--sweep`` values.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from typing import Any, Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from duskill_base import xla
from duskill_base.files import jsonable
from duskill_base.lanes import as_fresh, map_local, select_lanes
from duskill_mjx import replay as replay_lib
from duskill_mjx.config import DuSkillConfig, is_int, is_positive_int
from duskill_mjx.data import DatasetStack
from duskill_mjx.fewshot import FewShotConfig, make_fewshot_fit
from duskill_mjx.method import Method
from duskill_mjx.sac import (
    SWEEPABLE,
    Agent,
    SACConfig,
    SACState,
    Transition,
    explore,
    make_action_agent,
    make_duskill_skill_model,
    make_sac,
    make_skill_agent,
    sac_hyper,
)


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
            if not is_positive_int(v):
                raise ValueError(f"OnlineConfig.{name} must be an int >= 1, got {v!r}")
        for name in ("updates_per_iteration", "replay_capacity", "max_steps",
                     "warmup_batch_size", "sample_steps", "lanes_per_call"):
            v = getattr(self, name)
            if v is not None and not is_positive_int(v):
                raise ValueError(f"OnlineConfig.{name} must be None or an int >= 1, got {v!r}")
        for name in ("learning_starts", "warmup_steps"):
            v = getattr(self, name)
            if v is not None and (not is_int(v) or v < 0):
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


EVAL_KEYS = ("eval_score", "eval_return", "eval_length", "eval_all", "eval_reached")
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
    ``start_score``, ``start_return``, ``start_length``, ``start_all``, ``start_reached``
    (START_KEYS) are the start policy's evaluation, the same in every row.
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
        action)``, ``observation_size``, ``episode_length``, ``metrics[score_metric]``,
        ``metrics["reward_dense"]``, the shaping part of each step's reward, which the
        runs' ``dense_reward`` weighs, and ``metrics["stages_reached"]``, the stages
        whose goal was reached in or out of their constraint (envs.MultiStageEnv, or a
        toy env in tests); an env whose metrics lack one of them fails the init's trace
        with a ValueError naming it.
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
        / train_return (episodes that ended in the chunk), train_reward (the replayed reward
        per training transition, one decision, in the chunk: the env's, its shaping part
        weighted by the run's dense_reward; it needs no episode to end),
        updates, and the means of the SAC update metrics; (G,), zeros but in the last
        call: eval_env_steps (each snapshot's env steps), eval_score (mean score_metric
        at episode end), eval_return, eval_length, eval_all (fraction of episodes with
        score 4), eval_reached (mean stages_reached at episode end). A run is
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
        # the env contract's metrics, named at trace time (the init traces this first)
        missing = [k for k in dict.fromkeys((metric, "reward_dense", "stages_reached"))
                   if k not in states.metrics]
        if missing:
            raise ValueError(f"make_train: the env's metrics lack {', '.join(missing)}; it "
                             f"has {', '.join(sorted(states.metrics)) or 'none'} (online "
                             f"training reads score_metric={metric!r}, reward_dense and "
                             f"stages_reached)")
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
        Returns (lanes, reward (n,) summed, over (n,), terminal (n,), dense (n,): the
        shaping part of that reward, the env's metric ``reward_dense``, summed)."""
        over0 = finished(lanes) if frozen is None else finished(lanes) | frozen
        u = jax.lax.stop_gradient(u)

        def one(carry, xs):
            state, t, total, dense, over = carry
            k, kk = xs
            a = agent.low_level(params, state.obs, u, k, kk)
            nxt = step_lanes(state, a)
            state = select_lanes(over, state, nxt)
            total = total + jnp.where(over, 0.0, nxt.reward)
            dense = dense + jnp.where(over, 0.0, nxt.metrics["reward_dense"])
            t = t + (~over).astype(jnp.int32)
            over = over | (nxt.done > 0) | (t >= max_steps)
            return (state, t, total, dense, over), None

        zero = jnp.zeros_like(lanes.ret)
        carry = (lanes.state, lanes.t, zero, zero, over0)
        (state, t, total, dense, over), _ = jax.lax.scan(
            one, carry, (jnp.arange(h, dtype=jnp.int32), jax.random.split(key, h)))
        terminal = (state.done > 0) & (t < time_limit)
        return Lanes(state, t, lanes.ret + total), total, over, terminal, dense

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
        # the training lanes' actions, with the run's exploration noise (a key folded
        # from k_pi: at noise 0 the actions and the random stream are as without it)
        u_train = explore(agent, agent.sample(state.sac.actor, state.params, obs[:E], k_pi)[0],
                          state.sac.hyper.explore_noise, jax.random.fold_in(k_pi, 1))
        u = jnp.concatenate([u_train, u_eval])
        frozen = jnp.arange(L) < jnp.where(training, 0, E)
        moved, reward, over, terminal, dense = run_decision(
            window(u), state.params, jax.tree.map(window, lanes), k_dec, window(frozen))
        nxt = put(lanes, moved)
        # the run's transition reward: the shaping reward weighted by its dense_reward
        # (+ 0 at the default 1: the env's reward, bit for bit); returns stay the env's
        reward = reward + (state.sac.hyper.dense_reward - 1.0) * dense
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
            "eval_reached": jnp.mean(ev(lanes.state.metrics["stages_reached"][:, E:]
                                        .astype(jnp.float32)), -1),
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


# ---- the online agent of each method -----------------------------------------------------

ONLINE_LEVELS = {"bc": "action", "spirl-c": "skill", "duskill": "skill"}  # online_agent's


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


@functools.lru_cache(maxsize=8)
def compiled_programs(trainer: OnlineTrainer):
    """Jitted (init, chunk) over a leading run axis, kept per trainer so that repeated
    drivers (resume) reuse the compiled programs. Runs are vmapped on a GPU and mapped one at
    a time on a CPU (:func:`experts.sharding.map_local`; a leading axis placed over several
    devices by ``experts.sharding.shard_leading`` is split by GSPMD); ``chunk`` donates its
    state. The warm-up trajectories are an argument of ``init``'s program, bound here."""
    init = xla.jit(lambda d, k, r: map_local(lambda kk, rr: trainer.init(kk, rr, d), (k, r)))
    init = functools.partial(init, trainer.demos())
    chunk = xla.jit(trainer.run_chunks, donate_argnums=0)
    return init, chunk


@functools.lru_cache(maxsize=8)
def _chunk_executable(trainer: OnlineTrainer, state_shapes: tuple):
    """``compiled_programs(trainer)``'s chunk program compiled for states of
    ``state_shapes`` ((treedef, leaf ShapeDtypeStructs)) and an int32 ``iters``; kept per
    trainer and shapes, so that a resume in the same process reuses it."""
    tree, leaves = state_shapes
    _, chunk = compiled_programs(trainer)
    return chunk.lower(jax.tree.unflatten(tree, list(leaves)),
                       jax.ShapeDtypeStruct((), jnp.int32)).compile()


def chunk_program_ahead(trainer: OnlineTrainer, keys: jax.Array,
                        runs: RunInputs) -> Callable[[], Callable]:
    """Starts building the chunk program of ``trainer`` for the state that
    ``compiled_programs(trainer)``'s ``init(keys, runs)`` returns, on a background thread
    (init is traced for its shapes here first, a trace its call then reuses); returns a
    function that waits for it and returns the compiled program, called as
    ``chunk(state, iters)`` is (same donation, same results).

    The chunk program is most of a cold run's compile (about 70 s of a 141-s DuSkill run
    on the H100, README "Performance"). Built beside ``init``, its tracing, lowering and XLA
    compile overlap init's compile and warm-up instead of following them. On several
    devices, where ``run_online`` splits the runs over them, the returned function gives
    the jitted ``chunk`` itself: a compiled program would fix one placement of its input.
    """
    if jax.local_device_count() > 1:
        _, chunk = compiled_programs(trainer)
        return lambda: chunk

    # init's output shapes, traced here: jit keeps the trace, so the init call that follows
    # reuses it instead of tracing again beside the worker's (tracing holds the GIL)
    init, _ = compiled_programs(trainer)
    leaves, tree = jax.tree.flatten(jax.eval_shape(init, keys, runs)[0])
    shapes = (tree, tuple(jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=x.weak_type)
                          for x in leaves))
    return xla.in_background(_chunk_executable, trainer, shapes, name="chunk-compile")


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
    also holds ``warmup``, init's warm-up metrics (lists over runs), and ``run_wall_s``,
    the same clock at the end of the last call's evaluation: the whole run's seconds over
    all its calls. ``[]`` if stopped early.

    Raises:
      ValueError: a checkpoint of another identity, or keys/runs of different lengths.
    """
    import orbax.checkpoint as ocp

    R = keys.shape[0]
    if jax.tree.leaves(runs)[0].shape[0] != R:
        raise ValueError(f"run_online: {R} keys but {jax.tree.leaves(runs)[0].shape[0]} runs")
    sched = trainer.schedule
    init, _ = compiled_programs(trainer)
    n_dev = jax.local_device_count()
    if n_dev > 1 and R % n_dev == 0:  # several GPUs: each holds R / n_dev whole runs
        from duskill_base.lanes import shard_leading

        keys, runs = shard_leading((keys, runs))
    identity = jsonable(identity or {})
    # "chunk_program" 2: evaluations beside training (a checkpoint of 1, evaluations after
    # it, has another log layout); 3: SACState holds the run's SACHyper and bare Adam
    # moments (another leaf layout); 4: snapshots evaluated in the last call; 5: and the
    # policy before the warm-up; 6: every group from the same initial states, and
    # SACHyper's kl_to_warmup; 7: and its warmup_kl; 8: and its awac_beta (and the
    # update's awac_weight_max metric); 9: and its dense_reward; 10: and the
    # evaluations' eval_reached (another log layout); 11: and the update's policy_spread
    # and replay_gap; 12: and SACHyper's explore_noise
    identity = {**identity, "online": jsonable(dataclasses.asdict(trainer.config)), "runs": R,
                "chunk_program": 12}
    manager = _manager(checkpoint_dir) if checkpoint_dir else None
    t0 = time.perf_counter()

    def spread(v):  # median [min, max] over runs: runs (sweep variants) can differ a lot
        v = np.asarray(v)
        return f"{np.median(v):.3g} [{np.min(v):.3g}, {np.max(v):.3g}]"

    def learner(m, idx):
        m = {k: np.asarray(v)[idx] for k, v in m.items()}
        return (f"train {np.mean(m['train_score']):.2f} ({int(np.sum(m['train_episodes']))} "
                f"ep)  reward {spread(m['train_reward'])}  alpha {spread(m['alpha'])}  cost "
                f"{spread(m['cost'])}  critic {spread(m['critic_loss'])}  spread "
                f"{spread(m['policy_spread'])}  gap {spread(m['replay_gap'])}")

    def show(c, m, wall):
        log(f"chunk {c:>3d} env steps {int(np.max(m['env_steps'])):>8d}  "
            f"{learner(m, slice(None))}  [{wall:.1f} s]")
        for label, idx in groups:
            log(f"chunk {c:>3d} {label}: {learner(m, np.asarray(idx))}")

    def save(i, state, trains, logs):
        manager.save(i, args=ocp.args.Composite(
            state=ocp.args.StandardSave(_saveable(state)),
            meta=ocp.args.JsonSave({"identity": identity, "trains": jsonable(trains),
                                    "logs": jsonable(logs), "warmup": jsonable(warmup),
                                    "warm_s": warm_s})))

    # Calls 0 .. num_chunks - 1 train chunks 1 .. num_chunks (``trains``: their metrics and
    # wall times); call num_chunks evaluates every chunk edge's policy. A checkpoint's step
    # is the number of calls done.
    trains: list[dict] = []
    logs: list[dict] = []
    resume = manager is not None and manager.latest_step() is not None
    if resume:
        latest = manager.latest_step()
        target = jax.eval_shape(init, keys, runs)[0]
        restored = manager.restore(latest, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(_saveable(target)), meta=ocp.args.JsonRestore()))
        saved = dict(restored.meta["identity"])
        saved["online"] = upgraded_online(saved.get("online"))
        if json.dumps(saved, sort_keys=True) != json.dumps(identity, sort_keys=True):
            raise ValueError(f"checkpoint in {checkpoint_dir} was made by another run "
                             "(configs, methods or targets differ); use a new folder")
        state = as_fresh(_from_saveable(target, restored.state))
        trains, logs = restored.meta["trains"], restored.meta["logs"]
        warmup, warm_s = restored.meta["warmup"], restored.meta["warm_s"]
        # wall times go on from the checkpoint's (work lost after it is not counted)
        t0 = time.perf_counter() - (trains[-1]["wall_s"] if trains else warm_s)
        log(f"resumed after chunk {latest} from {checkpoint_dir}")
    # The chunk program compiles on a thread beside init, but only where a training call
    # may follow: a finished checkpoint needs no call, and its process would wait for the
    # compile at exit. (With stop_after_chunks=0, a last call still due compiles in it.)
    if not logs and stop_after_chunks != 0:
        chunk_ready = chunk_program_ahead(trainer, keys, runs)
    else:
        chunk_ready = lambda: compiled_programs(trainer)[1]  # noqa: E731
    if not resume:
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
        state, metrics = chunk_ready()(state, iters)
        m = {k: np.asarray(v).tolist() for k, v in metrics.items() if k not in EVAL_OUTPUTS}
        wall = time.perf_counter() - t0
        trains.append({**m, "wall_s": wall})
        show(len(trains), m, wall)
        done_here += 1
        if manager is not None and len(trains) % checkpoint_every == 0:
            save(len(trains), state, trains, [])
    if not logs and not stopped:
        state, metrics = chunk_ready()(state, jnp.int32(0))
        walls = [warm_s] + [t["wall_s"] for t in trains]
        stacked = {k: np.asarray([t[k] for t in trains]) for k in trains[0] if k != "wall_s"}
        rows = chunk_rows(stacked, {k: np.asarray(v) for k, v in metrics.items()})
        logs = [{"chunk": j, "wall_s": walls[j],
                 **{k: np.asarray(v[j]).tolist() for k, v in rows.items()}}
                for j in range(sched.num_chunks + 1)]
        logs[0]["warmup"] = warmup
        logs[0]["run_wall_s"] = time.perf_counter() - t0
        log("evaluation after each chunk (mean stages over runs, and reached in or out of "
            "the constraint): " + "  ".join(
            f"{int(np.max(r['env_steps']))}: {np.mean(r['eval_score']):.2f} "
            f"({np.mean(r['eval_reached']):.2f})" for r in logs)
            + f"; before the warm-up {np.mean(logs[0]['start_score']):.2f}"
            + f"  [{time.perf_counter() - t0:.1f} s]")
        if manager is not None:
            save(sched.num_chunks + 1, state, trains, logs)
    if manager is not None:
        manager.wait_until_finished()
        manager.close()
    return state, logs


# SACConfig fields added after online records and checkpoints were first written, with the
# value every run before them had: a saved config that lacks one gets it before it is
# compared, so that those runs still resume and their records still join a table
SAC_ADDED = {"critic_layer_norm": 0, "awac_beta": 0.0, "dense_reward": 1.0,
             "explore_noise": 0.0, "awac_value_samples": 1}


def upgraded_online(online):
    """A saved (JSON) OnlineConfig dict with the SAC_ADDED fields it lacks filled in;
    anything else is returned as it is (and then fails the comparison that reads it)."""
    if isinstance(online, dict) and isinstance(online.get("sac"), dict):
        return {**online, "sac": {**SAC_ADDED, **online["sac"]}}
    return online


# ---- CLI values of OnlineConfig and SACConfig --------------------------------------------

# SACConfig fields outside SWEEPABLE that --sac also sets: like the sizes, batch, discount
# and tau they shape the compiled program, so they are one value for all runs of a
# command and --sweep refuses them
STATIC_SAC = ("critic_layer_norm", "awac_value_samples")
# SACConfig's int fields (annotations are strings here: ``from __future__ import
# annotations``); every other --sac / --sweep value is a float
_INT_SAC = frozenset(f.name for f in dataclasses.fields(SACConfig) if f.type == "int")


def _sac_value(name: str, text: str, many: bool = False):
    """A --sac / --sweep (``many``) value of SACConfig field ``name`` (an int for its int
    fields, else a float); ValueError naming both if ``name`` is no setting of that flag
    or ``text`` no number."""
    known = SWEEPABLE if many else SWEEPABLE + STATIC_SAC
    if name not in known:
        extra = (f" ({name} is one value for every run: give it with --sac)"
                 if name in STATIC_SAC else "")
        raise ValueError(f"unknown SAC setting {name!r}{extra}; known: {', '.join(known)}")
    integer = name in _INT_SAC
    try:
        return int(text) if integer else float(text)
    except ValueError:
        kind = "an int" if integer else "a number"
        raise ValueError(f"{name}={text!r}: the value must be {kind}") from None


# Named bundles of SACConfig settings (``--sac-preset``; ``--sac`` items then override
# them). "paper": SACConfig's defaults, the paper's and SPiRL's SAC. "awac": the setting
# that held the warmed-up policies of Table 2 on the H100 in session 40 (the main README,
# "Table 2 on env v5 with the AWAC preset"), where the paper's let every method's fall:
# AWAC's actor update at a near-zero, fixed temperature (so the regularizer does not
# enter the critics' target), critics alone for the first 5,000 updates, a 10x smaller
# actor step, and the completions alone as the replayed reward.
SAC_PRESETS = {
    "paper": {},
    "awac": dict(awac_beta=0.1, init_alpha=1e-8, alpha_lr=0.0, actor_start=5000,
                 actor_lr=3e-5, dense_reward=0.0),
}


def sac_preset(name: str, base: SACConfig) -> SACConfig:
    """``base`` with the settings of :data:`SAC_PRESETS` ``name``; ValueError naming it
    if it is unknown."""
    if name not in SAC_PRESETS:
        raise ValueError(f"unknown SAC preset {name!r}; known: {', '.join(SAC_PRESETS)}")
    return dataclasses.replace(base, **SAC_PRESETS[name])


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
            out.append((name, tuple(_sac_value(name, t.strip(), True)
                                    for t in text.split(","))))
        else:
            out.append((name, _sac_value(name, text.strip())))
    return tuple(out)


__all__ = ["Lanes", "OnlineConfig", "OnlineState", "OnlineTrainer", "RunInputs", "Schedule",
           "SAC_ADDED", "SAC_PRESETS", "STATIC_SAC", "chunk_program_ahead", "compiled_programs",
           "make_train", "online_agent", "parse_assignments", "run_online", "sac_preset",
           "schedule", "upgraded_online", "warmup_config", "warmup_regularizer"]
