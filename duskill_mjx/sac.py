"""Soft actor-critic in pure JAX over an :class:`duskill_mjx.agent.Agent`.

One SAC core (twin critics with Polyak-averaged targets, an actor, a temperature tuned
towards a target) serves both agent levels of :mod:`duskill_mjx.agent`: at the action
level (BC+SAC) the regularizer is log pi(a | s) and alpha is tuned towards
-target_entropy; at the skill level (DuSkill, SPiRL-c) it is the residual actor's KL (to
the prior's spread re-centred on the warmed-up policy's choice; :mod:`duskill_mjx.agent`),
as SPiRL's KL to its prior, and alpha is tuned towards a target divergence.

**Asymmetric actor-critic.** The critics read the policy's observation s and the env's
privileged state s+ (``envs.MultiStageEnv.privileged_state``: the stage's time used, the
speed-breach latch, the energy spent, the omega, the wind, ...), which together are
Markov for the reward; the actor reads s alone, as the datasets and the warm-up do.

**KL-regularized SAC as SPiRL does it** (clvrai/spirl, ``prior_policies.py``,
``ac_agent.py``, ``prior_sac_agent.py``), the same settings for every method: the
regularizer is clamped, cc(s) = clip(c(s), -max_divergence, max_divergence), with zero
gradient beyond the clamp, wherever it enters (critic target, actor, temperature); log
alpha starts at 0 (alpha 1); the skill level's target divergence is
``target_kl_per_dim`` x Z (SPiRL: 5 nats for its 10-dimensional latent), the action
level's target entropy -A (SAC's -1 per action dimension). The latents are bounded by the
skill agent's tanh (:mod:`duskill_mjx.agent`).

With alpha = exp(log_alpha) and (s, s+, u, r, terminal, s', s'+, g) a replayed transition
(g its bootstrap's discount: gamma for one decision, below for n):

    critic: y = r + g (1 - terminal) [min_i Q'_i(s', s'+, u') - alpha cc(s')],
            u' ~ pi(. | s');   L_Q = sum_i mean (Q_i(s, s+, u) - y)^2
    actor:  L_pi = mean [alpha cc(s) - min_i Q_i(s, s+, u)],  u ~ pi(. | s) (reparameterized)
    alpha:  L_alpha = mean [log_alpha * sg(c_target - cc(s))]
            (alpha grows while cc exceeds c_target: the entropy is below its target, or the
            KL is above the target divergence)
    target: Q' <- tau Q + (1 - tau) Q'

``terminal`` is 1 only where the episode truly ended (the env's ``done`` without its
``truncation``); a time limit is bootstrapped through (the online trainer sets it).

**n-step targets** (``n_step``, ours; 1 is SPiRL's one-step target). With n > 1 a replayed
row is the env's next m <= n decisions (:func:`nstep_transitions`: m stops early at the
episode's end or the newest row): r = sum_{k<m} gamma^k r_k, g = gamma^m, and s', s'+ and
terminal are the m-th decision's. The regularizer enters at the bootstrap only (the
intermediate decisions' rewards are summed as they were collected). Why: with one-step
targets the critics lag the returns they are trained towards. A stage's +1 is some 70
decisions away, and each decision of it reaches the critic through the Polyak target
(tau 0.005) of one more backup. Measured on an H200 (DuSkill, speed Level 3, 1e5 env
steps, ``benchmarks/critic_check.py``, docs/results/critic_check.md): on replayed rows
whose realized discounted return was 0.79 to 1.02, mean Q was -0.00 to 0.16 with one-step
targets and 0.51 to 0.70 with 30-step ones.

Adam for all three, each with its own step size. The settings an update reads
(:class:`SACHyper`: step sizes, c_target, the clamp, dense_reward) live in the learner
state, one value per run, so that vmapped runs can differ in them without recompiling
(``duskill-mjx online --sweep``).

Shapes: B = batch, S = observation size, P = privileged-state size, U = SAC action size
(env action size A at the action level; latent size Z at the skill level).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from duskill_mjx.agent import Agent
from duskill_mjx.config import is_number, is_positive_int
from duskill_mjx.nets import MLP


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """SAC hyperparameters (paper: the appendix's BC+SAC table, shared by SPiRL and DuSkill;
    SPiRL: its reference implementation's prior-regularized SAC).

    Raises (from ``__post_init__``): ValueError naming the field for a non-positive size or
    rate, discount outside (0, 1], tau outside (0, 1], a negative target divergence or a
    non-positive clamp.
    """

    lr: float = 3e-4  # paper: learning rate 3e-4 (Adam for actor, critics and alpha: ours)
    actor_lr: Optional[float] = None  # ours: the actor's step size; None: lr
    alpha_lr: Optional[float] = None  # ours: the temperature's step size; None: lr; 0: a
    #   fixed temperature (init_alpha)
    batch_size: int = 64  # paper: batch size 64
    hidden: int = 128  # paper: critic "5 layers of 128 size MLP"
    depth: int = 5  # paper: 5 layers; ours: 5 hidden Dense layers + a linear output
    discount: float = 0.99  # ours (SAC's and SPiRL's default), per decision: per env step at
    #   the action level, per h-step skill at the skill level (as SPiRL)
    tau: float = 0.005  # ours: Polyak rate of the target critics (the SAC paper's)
    init_alpha: float = 1.0  # SPiRL: log alpha starts at 0
    target_entropy: Optional[float] = None  # action level; None: -A (the SAC paper's, -1 per
    #   action dimension)
    target_kl_per_dim: float = 0.5  # skill level: target KL of the residual per latent dimension
    #   in nats, times Z (SPiRL: 5 nats for 10 dimensions)
    max_divergence: float = 100.0  # SPiRL's max_divergence_range: the regularizer c(s) is
    #   clamped to +-this, with zero gradient beyond (both levels)
    n_step: int = 1  # ours: decisions per critic target (1: SPiRL's one-step target; see the
    #   module docstring)
    offset_bound: float = 0.0  # ours, skill level: the residual's offset bounded to +-this
    #   many prior standard deviations per latent dimension by a tanh, at each state
    #   (duskill_mjx.agent: the offset bound); 0, no such bound
    dense_reward: float = 1.0  # ours: weight of the env's shaping reward (its metric
    #   reward_dense) in a transition's reward, beside the +1 per completed stage
    #   (reward_stage); 1, the env's reward; 0, the completions alone (sparse, as SPiRL's
    #   +1 per sub-task). The online trainer composes it while collecting

    def __post_init__(self):
        def fail(name, why):
            raise ValueError(f"SACConfig.{name} {why}, got {getattr(self, name)!r}")

        for name in ("batch_size", "hidden", "depth", "n_step"):
            v = getattr(self, name)
            if not is_positive_int(v):
                fail(name, "must be an int >= 1")
        for name in ("lr", "init_alpha", "max_divergence"):
            if not is_number(getattr(self, name)) or getattr(self, name) <= 0:
                fail(name, "must be a finite number > 0")
        if self.actor_lr is not None and (not is_number(self.actor_lr) or self.actor_lr <= 0):
            fail("actor_lr", "must be None or a finite number > 0")
        if self.alpha_lr is not None and (not is_number(self.alpha_lr) or self.alpha_lr < 0):
            fail("alpha_lr", "must be None or a finite number >= 0")
        for name in ("discount", "tau"):
            v = getattr(self, name)
            if not is_number(v) or not 0.0 < v <= 1.0:
                fail(name, "must be in (0, 1]")
        for name in ("target_kl_per_dim", "dense_reward", "offset_bound"):
            if not is_number(getattr(self, name)) or getattr(self, name) < 0:
                fail(name, "must be a finite number >= 0")
        if self.target_entropy is not None and not is_number(self.target_entropy):
            fail("target_entropy", "must be None or a finite number")


@struct.dataclass
class Transition:
    """Rows of the replay buffer (leading batch dims ... on every leaf).

    Attributes:
      obs: (..., S) the policy's observation the decision was made in.
      privileged: (..., P) the env's privileged state there (critics only).
      action: (..., U) the SAC action (env action, or bounded skill latent).
      reward: (...) summed env reward over the decision's env steps.
      terminal: (...) 1.0 where the episode truly ended (no bootstrap), else 0.0; an
        episode cut by a time limit is not terminal.
      next_obs: (..., S) the observation after the decision's env steps.
      next_privileged: (..., P) the privileged state there.
      last: (...) 1.0 where the episode ended with this decision (truly, by a time limit or
        at the trainer's step cap), else 0.0: the env's next row starts a new episode.
      discount: (...) the bootstrap's discount g: gamma for one decision (as collected),
        gamma^m for a row of m decisions (:func:`nstep_transitions`).
    """

    obs: jax.Array
    privileged: jax.Array
    action: jax.Array
    reward: jax.Array
    terminal: jax.Array
    next_obs: jax.Array
    next_privileged: jax.Array
    last: jax.Array
    discount: jax.Array


def nstep_transitions(rows: Transition, valid: jax.Array, n) -> Transition:
    """Rows of up to ``n`` decisions from windows of one env's consecutive rows.

    Args:
      rows: Transition with (B, W, ...) leaves: row k of a window is the env's k-th row
        after row 0 (``duskill_mjx.replay.sample_windows`` with the envs as its stride).
      valid: (B, W) bool, the rows that exist (row 0 always counts).
      n: () int, the most decisions a row sums (may be traced; at most W count).

    Returns a Transition with (B, ...) leaves: row 0's obs, privileged and action; the m
    rows' discounted reward sum_{k<m} gamma^k r_k (gamma^k the product of the rows'
    discounts before k); the m-th row's terminal, next_obs, next_privileged and last; and
    discount g = gamma^m. m counts the rows k < n that are valid and follow no row ending
    its episode. With W = 1 the rows are row 0's as they are.
    """
    if rows.reward.shape[1] == 1:
        return jax.tree.map(lambda x: x[:, 0], rows)
    W = rows.reward.shape[1]
    k = jnp.arange(W)
    ended = jnp.cumsum(rows.last, axis=1) - rows.last > 0  # an earlier row ended it
    use = (valid & (k < n) & ~ended) | (k == 0)
    use = jnp.cumprod(use, axis=1).astype(bool)  # contiguous from row 0
    m = jnp.sum(use, axis=1)  # (B,) >= 1
    through = jnp.cumprod(rows.discount, axis=1)  # gamma^(k + 1)
    before = jnp.concatenate([jnp.ones_like(through[:, :1]), through[:, :-1]], axis=1)
    reward = jnp.sum(jnp.where(use, before * rows.reward, 0.0), axis=1)
    end = m - 1
    at_end = lambda x: jnp.take_along_axis(  # noqa: E731
        x, end.reshape((-1,) + (1,) * (x.ndim - 1)), axis=1)[:, 0]
    return Transition(obs=rows.obs[:, 0], privileged=rows.privileged[:, 0],
                      action=rows.action[:, 0], reward=reward,
                      terminal=at_end(rows.terminal), next_obs=at_end(rows.next_obs),
                      next_privileged=at_end(rows.next_privileged), last=at_end(rows.last),
                      discount=at_end(through))


# SACConfig fields that SACHyper carries, so vmapped runs may differ in them (the others
# set shapes or the program: sizes, batch, discount, tau).
SWEEPABLE = ("lr", "actor_lr", "alpha_lr", "init_alpha", "target_kl_per_dim",
             "target_entropy", "max_divergence", "n_step", "dense_reward", "offset_bound")


@struct.dataclass
class SACHyper:
    """The settings one run reads (every leaf a () array; (R,) once stacked).

    Attributes:
      init_alpha: float32 the temperature at init.
      critic_lr, actor_lr, alpha_lr: float32 Adam step sizes (alpha_lr 0: fixed temperature).
      cost_target: float32 c_target: -target_entropy at the action level, the target
        KL, target_kl_per_dim x Z, at the skill level.
      max_divergence: float32 the regularizer's clamp.
      n_step: int32 decisions per critic target (read by the online trainer's replay
        sampling, :func:`nstep_transitions`, not by the update).
      dense_reward: float32 weight of the env's shaping reward in the transitions' rewards
        (read by the online trainer's collection, not by the update).
      offset_bound: float32 the skill level's offset bound (0: none; read by the online
        trainer, which binds it into the agent's ``frozen``, not by the update).
    """

    init_alpha: jax.Array
    critic_lr: jax.Array
    actor_lr: jax.Array
    alpha_lr: jax.Array
    cost_target: jax.Array
    max_divergence: jax.Array
    n_step: jax.Array
    dense_reward: jax.Array
    offset_bound: jax.Array


def sac_hyper(agent: Agent, config: SACConfig) -> SACHyper:
    """The :class:`SACHyper` of ``config`` for ``agent`` (c_target: -target_entropy, by
    default the action size, at the action level; target_kl_per_dim x the latent size at
    the skill level)."""
    if agent.name == "action":
        cost = (float(agent.action_size) if config.target_entropy is None
                else -float(config.target_entropy))
    else:
        cost = float(config.target_kl_per_dim) * agent.action_size
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return SACHyper(
        init_alpha=f32(config.init_alpha), critic_lr=f32(config.lr),
        actor_lr=f32(config.lr if config.actor_lr is None else config.actor_lr),
        alpha_lr=f32(config.lr if config.alpha_lr is None else config.alpha_lr),
        cost_target=f32(cost), max_divergence=f32(config.max_divergence),
        n_step=jnp.asarray(config.n_step, jnp.int32), dense_reward=f32(config.dense_reward),
        offset_bound=f32(config.offset_bound))


def clamp_divergence(c: jax.Array, max_divergence) -> jax.Array:
    """c clipped to [-max_divergence, max_divergence]: its gradient is 1 inside, 0 beyond
    (SPiRL's ``clamp_divergence``)."""
    return jnp.clip(c, -max_divergence, max_divergence)


@struct.dataclass
class SACState:
    """Learner state of one run.

    Attributes:
      actor: actor params (the agent's policy).
      critic: twin critic params, every leaf (2, ...).
      target_critic: Polyak average of ``critic``.
      log_alpha: () float32 log temperature.
      actor_opt, critic_opt, alpha_opt: Adam moment states (optax.scale_by_adam).
      steps: () int32 gradient updates done.
      hyper: the run's SACHyper.
    """

    actor: Any
    critic: Any
    target_critic: Any
    log_alpha: jax.Array
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    steps: jax.Array
    hyper: SACHyper


class SAC(NamedTuple):
    """Pure functions of SAC (see :func:`make_sac`)."""

    agent: Agent
    config: SACConfig
    init: Callable[..., SACState]
    update: Callable[..., Any]
    q_values: Callable[..., jax.Array]


def make_sac(agent: Agent, obs_size: int, config: SACConfig = SACConfig(), *,
             privileged_size: int = 0) -> SAC:
    """SAC for ``agent`` on observations of ``obs_size`` and, for the critics, privileged
    states of ``privileged_size``.

    Returns a SAC of pure, jittable (and vmappable) functions:
      init(key, actor_params, hyper=None) -> SACState: fresh twin critics (MLP ``depth`` x
        ``hidden`` on [s, s+, u] -> 1), targets equal to them, log_alpha =
        log(hyper.init_alpha); ``hyper`` (a SACHyper, may be traced: a run's own settings)
        defaults to ``config``'s (:func:`sac_hyper`).
      update(state, frozen, batch: Transition with (B, ...) leaves, key) -> (state, metrics
        dict of scalars): one gradient step of the critics, the actor and the temperature
        (all computed from the state before the step), then the Polyak update; settings
        from ``state.hyper``. Metrics: critic_loss, actor_loss, alpha, cost (mean c(s),
        before the clamp), clamped (the share of rows with |c(s)| beyond the clamp: no
        gradient there), q, target_q, alpha_loss, policy_spread (mean |u - mode(s)| of
        the policy's samples) and replay_gap (mean |u_D - mode(s)| of the replayed
        actions), per action dim, the policy's before the step.
      q_values(critic, obs (B, S), privileged (B, P), u (B, U)) -> (2, B).
    """
    critic_mod = MLP(config.hidden, config.depth, 1, nn.relu)
    # Adam's moments; each learner scales them by its own (traced, per-run) step size, as
    # optax.adam(lr) would with a constant one
    tx = optax.scale_by_adam()
    sg = jax.lax.stop_gradient

    def step(params, grads, opt_state, lr):
        upd, opt_state = tx.update(grads, opt_state, params)
        return jax.tree.map(lambda p, u: p + (-lr) * u, params, upd), opt_state

    def q_values(critic, obs, privileged, u):
        x = jnp.concatenate([obs, privileged, u], axis=-1)
        return jax.vmap(lambda p: critic_mod.apply({"params": p}, x)[..., 0])(critic)

    def init(key, actor_params, hyper: Optional[SACHyper] = None) -> SACState:
        hyper = sac_hyper(agent, config) if hyper is None else hyper
        dummy = jnp.zeros((1, obs_size + privileged_size + agent.action_size))
        critic = jax.vmap(lambda k: critic_mod.init(k, dummy)["params"])(jax.random.split(key))
        log_alpha = jnp.log(hyper.init_alpha)
        return SACState(actor=actor_params, critic=critic, target_critic=critic,
                        log_alpha=log_alpha, actor_opt=tx.init(actor_params),
                        critic_opt=tx.init(critic), alpha_opt=tx.init(log_alpha),
                        steps=jnp.int32(0), hyper=hyper)

    def update(state: SACState, frozen, batch: Transition, key):
        hp = state.hyper
        k_next, k_pi = jax.random.split(key)
        alpha = jnp.exp(state.log_alpha)
        clamp = lambda c: clamp_divergence(c, hp.max_divergence)  # noqa: E731

        u_next, c_next = agent.sample(state.actor, frozen, batch.next_obs, k_next)
        q_next = jnp.min(q_values(state.target_critic, batch.next_obs, batch.next_privileged,
                                  u_next), axis=0)
        y = sg(batch.reward
               + batch.discount * (1.0 - batch.terminal) * (q_next - alpha * clamp(c_next)))

        def critic_loss(critic):
            q = q_values(critic, batch.obs, batch.privileged, batch.action)  # (2, B)
            return jnp.sum(jnp.mean((q - y) ** 2, axis=-1)), q

        (l_q, q), g_q = jax.value_and_grad(critic_loss, has_aux=True)(state.critic)

        def actor_loss(actor):
            u, c = agent.sample(actor, frozen, batch.obs, k_pi)
            q_pi = jnp.min(q_values(sg(state.critic), batch.obs, batch.privileged, u), axis=0)
            return jnp.mean(sg(alpha) * clamp(c) - q_pi), (c, u)

        (l_pi, (c, u_pi)), g_pi = jax.value_and_grad(actor_loss, has_aux=True)(
            state.actor)
        c = sg(c)
        # The policy's reach, per action dim: its samples' spread about its mode, and the
        # replayed actions' distance from that mode
        mode = sg(agent.mode(state.actor, frozen, batch.obs))
        spread = jnp.mean(jnp.abs(sg(u_pi) - mode))
        gap = jnp.mean(jnp.abs(batch.action - mode))

        def alpha_loss(log_alpha):
            return jnp.mean(log_alpha * sg(hp.cost_target - clamp(c)))

        l_alpha, g_alpha = jax.value_and_grad(alpha_loss)(state.log_alpha)

        critic, critic_opt = step(state.critic, g_q, state.critic_opt, hp.critic_lr)
        actor, actor_opt = step(state.actor, g_pi, state.actor_opt, hp.actor_lr)
        log_alpha, alpha_opt = step(state.log_alpha, g_alpha, state.alpha_opt, hp.alpha_lr)
        target = jax.tree.map(lambda t, p: (1.0 - config.tau) * t + config.tau * p,
                              state.target_critic, critic)
        new = SACState(actor=actor, critic=critic, target_critic=target, log_alpha=log_alpha,
                       actor_opt=actor_opt, critic_opt=critic_opt, alpha_opt=alpha_opt,
                       steps=state.steps + 1, hyper=hp)
        metrics = {"critic_loss": l_q, "actor_loss": l_pi, "alpha": alpha, "cost": jnp.mean(c),
                   "clamped": jnp.mean((jnp.abs(c) > hp.max_divergence).astype(jnp.float32)),
                   "q": jnp.mean(q), "target_q": jnp.mean(y), "alpha_loss": l_alpha,
                   "policy_spread": spread, "replay_gap": gap}
        return new, metrics

    return SAC(agent, config, init, update, q_values)


__all__ = ["SAC", "SACConfig", "SACHyper", "SACState", "SWEEPABLE", "Transition",
           "clamp_divergence", "make_sac", "nstep_transitions", "sac_hyper"]
