"""Soft actor-critic in pure JAX, at the action level and at the skill level (SPiRL).

One SAC core (twin critics with Polyak-averaged targets, an actor, a temperature tuned
towards a target) is shared by two variants, which differ only in what the actor
outputs and what the temperature weighs; both are an :class:`Agent`:

* **action level** (the baseline BC+SAC, :func:`make_action_agent`): the actor is a
  tanh-squashed Gaussian over env actions, started from a BC policy; the regularizer is
  log pi(a | s) (maximum entropy) and alpha is tuned towards -target_entropy.
* **skill level** (DuSkill, SPiRL-c; :func:`make_skill_agent`): the actor outputs a skill
  latent z every h env steps, which a frozen skill decoder turns into actions; as in SPiRL
  the entropy term is replaced by KL(pi(z | s) || p(z | s)) with the learned prior, and
  alpha is tuned towards a target divergence. The policy starts from the prior.

With ``c(s)`` the agent's regularizer (log pi or KL to the prior) and alpha = exp(log_alpha):

    critic: y = r + gamma (1 - terminal) [min_i Q'_i(s', u') - alpha c(s')],  u' ~ pi(. | s')
            L_Q = sum_i mean (Q_i(s, u) - y)^2
    actor:  L_pi = mean [alpha c(s) - min_i Q_i(s, u)],  u ~ pi(. | s) (reparameterized)
            or, with awac_beta > 0 (ours, AWAC's advantage-weighted regression), on the
            replayed actions u_D:
            L_pi = mean [alpha c(s) - w log pi(u_D | s)],
            w = B softmax_batch(A / awac_beta),  A = min_i Q_i(s, u_D) - V(s),
            V(s) = mean_j min_i Q_i(s, u_j),  u_1 = u, u_2 .. u_n ~ pi(. | s)
            (n = awac_value_samples, 1 by default)
    alpha:  L_alpha = mean [log_alpha * sg(c_target - c(s))]
            (alpha grows while c exceeds c_target: the entropy is below its target, or the
            KL is above the target divergence)
    target: Q' <- tau Q + (1 - tau) Q'

Adam for all three, each with its own step size. For the first ``actor_start`` updates
only the critics learn (the actor, the temperature and their Adam states stay as they
are), so that a pretrained actor is not moved along the gradient of untrained critics.
The settings an update reads (:class:`SACHyper`: step sizes, reward scale, c_target,
actor_start) live in the learner state, one value per run, so that vmapped runs can
differ in them without recompiling (``duskill-mjx online --sweep``).

**The skill-model interface** (:class:`SkillModel`) is all the skill-level variant needs
of a pretrained skill model; SPiRL-c (non-hierarchical prior p(z | s), closed-loop decoder
a = dec(s, z)) plugs in by providing one (``init_policy`` = copy of its prior,
``sample_policy`` returning the closed-form Gaussian KL, ``decode`` ignoring ``k``).
:func:`make_duskill_skill_model` is DuSkill's: the hierarchical policy
pi_rho(z_rho | s) pi_sigma(z_sigma | z_rho), started from the priors, against the
hierarchical prior p_rho(z_rho | s) p_sigma(z_sigma | z_rho):

    KL(pi || p)(s) = KL(pi_rho || p_rho)(s) + E_{z_rho ~ pi_rho}[KL(pi_sigma || p_sigma)(z_rho)]

closed form per level, the outer expectation with the single z_rho the action uses.

**Which actor update** (``SACConfig.awac_beta``, per run): 0, SAC's reparameterized one,
which follows the critics' gradient in u wherever it leads, also to latents no replayed
transition has (at Level 3 the actor left the warm-up's latents within 50k env steps,
session 36); > 0 (ours), AWAC's (Nair et al. 2020) weighted log-likelihood of the replayed
latents, weighted by their advantage over the policy's own (V(s) from
``awac_value_samples`` policy samples, one by default): the actor
only moves towards latents that were tried, so the decoder never sees a latent far from
the ones it already decoded. The weights are normalized over the batch (mean 1), as CRR and
AWAC's implementations do, so that a large advantage cannot overflow exp.

**Which policy the KL pulls towards** (``SACConfig.kl_to_warmup``, per run): 0, the
learned priors, as in SPiRL and the paper; 1 (ours), the policy SAC starts from, i.e. a
frozen copy of the few-shot warmed-up policy, through ``Agent.anchor``, which puts that
policy in the priors' place in the frozen skill parameters (the decoder is untouched). The
priors know no omega (p_sigma(z_sigma | z_rho)), so at a target far from the source
domains they pull the policy away from what the warm-up taught it; the warmed-up policy
is the target's own.

**How far collection explores** (``SACConfig.explore_noise``, per run; ours): the online
loop adds Gaussian noise of this std to the training lanes' sampled actions (:func:`explore`)
and replays the noisy ones. With AWAC the policy moves only towards replayed actions, and on
the CPU's seed 2 a warmed-up policy's own samples stayed 0.07 per latent dim from its mode
(session 40). On the GPU's seeds they lay 0.27 from it, and noise of 0.1 and 0.3 lowered
the score: AWAC's likelihood of the noisy latents widened the policy (session 41).

Shapes: B = batch, S = observation size, U = SAC action size (env action size A at the
action level; latent size Z at the skill level), A = env action size.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from duskill_mjx.config import DuSkillConfig, is_int, is_number, is_positive_int
from duskill_mjx.duskill import DuSkill, make_duskill
from duskill_mjx.nets import MLP, Gaussian, GaussianMLP, gaussian_log_prob, kl_diag_gaussian

Params = Any


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """SAC hyperparameters (paper: the appendix's BC+SAC table, shared by SPiRL and DuSkill).

    Raises (from ``__post_init__``): ValueError naming the field for a non-positive size or
    rate, discount outside (0, 1], tau outside (0, 1], or a negative target divergence.
    """

    lr: float = 3e-4  # paper: learning rate 3e-4 (Adam for actor, critics and alpha: ours)
    actor_lr: Optional[float] = None  # ours: the actor's step size; None: lr
    alpha_lr: Optional[float] = None  # ours: the temperature's step size; None: lr; 0: a
    #   fixed temperature (init_alpha)
    actor_start: int = 0  # ours: updates during which only the critics learn (actor and
    #   temperature frozen); 0: from the first update, as in SAC and SPiRL
    batch_size: int = 64  # paper: batch size 64
    hidden: int = 128  # paper: critic "5 layers of 128 size MLP"
    depth: int = 5  # paper: 5 layers; ours: 5 hidden Dense layers + a linear output
    critic_layer_norm: int = 0  # ours: 1, a LayerNorm before each hidden activation of the
    #   critics (RLPD's remedy for Q extrapolating to actions off the data); 0, plain MLPs
    discount: float = 0.99  # ours (SAC's and SPiRL's default), per decision: per env step at
    #   the action level, per h-step skill at the skill level (as SPiRL)
    tau: float = 0.005  # ours: Polyak rate of the target critics (the SAC paper's)
    init_alpha: float = 0.1  # ours: initial temperature (small, so that the pretrained
    #   actor is not washed out before the critics have learned anything)
    target_entropy: Optional[float] = None  # action level; None: -A (the SAC paper's)
    target_kl: float = 5.0  # skill level: target KL(pi || prior) in nats (ours; SPiRL tunes
    #   alpha towards a target divergence of this order)
    reward_scale: float = 1.0  # ours: rewards as the env gives them
    explore_noise: float = 0.0  # ours: std of Gaussian noise added, per dim, to the
    #   training lanes' sampled actions in collection (clipped to [-1, 1] at the action
    #   level), so that the replay holds actions farther from the policy's mode than its
    #   own std reaches; 0, the policy's samples as they are (SAC, SPiRL). The updates do
    #   not read it: the actor's samples and c(s) are the policy's own
    dense_reward: float = 1.0  # ours: weight of the env's shaping reward (its metric
    #   reward_dense) in a transition's reward, beside the +1 per completed stage
    #   (reward_stage); 1, the env's reward; 0, the completions alone (sparse, as SPiRL's
    #   +1 per sub-task). The online loop composes it while collecting
    awac_beta: float = 0.0  # ours: 0, SAC's reparameterized actor update; > 0, AWAC's
    #   advantage-weighted regression onto the replayed actions with this temperature
    #   (smaller: weights more peaked on the best replayed actions)
    awac_value_samples: int = 1  # ours: policy samples whose mean min_i Q_i(s, u) is
    #   AWAC's V(s) in the advantage (1: the reparameterized update's own sample, as
    #   before this field); more lower the advantage's variance. Shapes the program: one
    #   value for all runs of a command
    kl_to_warmup: int = 0  # skill level: 1, KL(pi || the warmed-up policy) instead of
    #   KL(pi || prior) (ours); 0, the priors (SPiRL, the paper). The action level has no
    #   prior (its regularizer is log pi): 1 is refused there (sac_hyper)
    warmup_kl: float = 0.0  # skill level (ours): the warm-up minimizes L_rec + warmup_kl x
    #   KL(pi || prior); 0, L_rec alone (the paper's few-shot loss), which on one target
    #   trajectory put the policy 465 nats from the priors (H200, session 15) against the
    #   5-nat target_kl. Refused (> 0) at the action level, as kl_to_warmup

    def __post_init__(self):
        def fail(name, why):
            raise ValueError(f"SACConfig.{name} {why}, got {getattr(self, name)!r}")

        for name in ("batch_size", "hidden", "depth", "awac_value_samples"):
            v = getattr(self, name)
            if not is_positive_int(v):
                fail(name, "must be an int >= 1")
        if not (is_int(self.actor_start) and self.actor_start >= 0):  # 0.0 too is refused
            fail("actor_start", "must be an int >= 0")
        for name in ("kl_to_warmup", "critic_layer_norm"):
            v = getattr(self, name)
            if v not in (0, 1) or isinstance(v, (bool, float)):
                fail(name, "must be the int 0 or 1")
        for name in ("lr", "init_alpha", "reward_scale"):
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
        for name in ("target_kl", "warmup_kl", "awac_beta", "dense_reward", "explore_noise"):
            if not is_number(getattr(self, name)) or getattr(self, name) < 0:
                fail(name, "must be a finite number >= 0")
        if self.target_entropy is not None and not is_number(self.target_entropy):
            fail("target_entropy", "must be None or a finite number")


@struct.dataclass
class Transition:
    """Rows of the replay buffer (leading batch dims ... on every leaf).

    Attributes:
      obs: (..., S) the state the decision was made in.
      action: (..., U) the SAC action (env action, or skill latent).
      reward: (...) summed env reward over the decision's env steps.
      terminal: (...) 1.0 where the episode ended for good (no bootstrap), else 0.0; an
        episode cut by a time limit is not terminal.
      next_obs: (..., S) the state after the decision's env steps.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    terminal: jax.Array
    next_obs: jax.Array


class Agent(NamedTuple):
    """What the SAC core and the online loop need of a variant.

    Attributes:
      name: "action" or "skill".
      horizon: env steps per decision (1, or the skill length h).
      action_size: U, the SAC action's size.
      sample(actor, frozen, obs (B, S), key) -> (u (B, U), c (B,)): a reparameterized
        action and the regularizer c(s) (log pi(u | s), or KL(pi || prior)(s)).
      mode(actor, frozen, obs (B, S)) -> u (B, U): the deterministic action (evaluation).
      log_prob(actor, frozen, obs (B, S), u (B, U)) -> (B,): log pi(u | s) of given actions
        (the replayed ones, for the advantage-weighted actor update).
      low_level(frozen, obs (B, S), u (B, U), k () int32 step within the decision, key)
        -> a (B, A) in [-1, 1]: the env action at each of the ``horizon`` env steps.
      anchor(frozen, actor) -> frozen: the frozen model whose regularizer pulls towards
        ``actor`` (the skill level: ``actor`` in the prior's place; the action level: as
        it is, None).
      bound: the bound b of the SAC action's box [-b, b] (1.0 at the action level, whose
        actions are tanh-squashed), or None where it is unbounded (skill latents); the
        collection's exploration noise (``SACConfig.explore_noise``) is clipped to it.
    ``frozen`` is the pretrained model the agent reads and never trains (None at the
    action level).
    """

    name: str
    horizon: int
    action_size: int
    sample: Callable[..., Any]
    mode: Callable[..., jax.Array]
    low_level: Callable[..., jax.Array]
    anchor: Callable[..., Any]
    log_prob: Callable[..., jax.Array]
    bound: Optional[float] = None


def explore(agent: Agent, u: jax.Array, noise_std: jax.Array, key: jax.Array) -> jax.Array:
    """Actions u (B, U) of ``agent`` with N(0, noise_std^2) added per dim (noise_std: a ()
    float, a run's ``explore_noise``), clipped to the agent's bound; u exactly where
    noise_std is 0 (the clip is a no-op on the policy's own samples)."""
    u = u + noise_std * jax.random.normal(key, u.shape, u.dtype)
    return u if agent.bound is None else jnp.clip(u, -agent.bound, agent.bound)


# ---- action level ----------------------------------------------------------------------

def tanh_gaussian_actor(action_size: int, hidden: int = 128, depth: int = 5,
                        log_std_min: float = -5.0, log_std_max: float = 2.0) -> GaussianMLP:
    """The action-level actor (and BC's policy): an MLP to a Gaussian over pre-tanh
    actions, (..., S) -> Gaussian((..., A), (..., A)); a = tanh(x), x ~ N(mean, std)."""
    return GaussianMLP(hidden, depth, action_size, log_std_min, log_std_max)


def _log1m_tanh_sq(x: jax.Array) -> jax.Array:
    """log(1 - tanh(x)^2), stable for large |x|: 2 (log 2 - x - softplus(-2x))."""
    return 2.0 * (math.log(2.0) - x - jax.nn.softplus(-2.0 * x))


def tanh_gaussian_sample(dist: Gaussian, key: jax.Array):
    """(a (..., A) = tanh(x), log pi(a) (...)) for x ~ dist, reparameterized."""
    x = dist.mean + jnp.exp(dist.log_std) * jax.random.normal(key, dist.mean.shape)
    logp = gaussian_log_prob(dist, x) - jnp.sum(_log1m_tanh_sq(x), axis=-1)
    return jnp.tanh(x), logp


def tanh_gaussian_log_prob(dist: Gaussian, a: jax.Array, clip: float = 0.999) -> jax.Array:
    """log pi(a) (...) of actions a (..., A) in [-1, 1] under tanh(N(mean, std)); a is
    clipped to [-clip, clip] first, since saturated actions (+-1) have x = +-inf."""
    a = jnp.clip(a, -clip, clip)
    x = jnp.arctanh(a)
    return gaussian_log_prob(dist, x) - jnp.sum(_log1m_tanh_sq(x), axis=-1)


def make_action_agent(actor: GaussianMLP, action_size: int) -> Agent:
    """The action-level (maximum-entropy) agent with the tanh-Gaussian ``actor`` module;
    its params are the actor params (e.g. a BC policy's). Its SAC settings (the target
    entropy among them) are :func:`sac_hyper`'s."""

    def sample(actor_params, frozen, obs, key):
        return tanh_gaussian_sample(actor.apply({"params": actor_params}, obs), key)

    def mode(actor_params, frozen, obs):
        return jnp.tanh(actor.apply({"params": actor_params}, obs).mean)

    def low_level(frozen, obs, u, k, key):
        return u

    def log_prob(actor_params, frozen, obs, u):
        return tanh_gaussian_log_prob(actor.apply({"params": actor_params}, obs), u)

    return Agent("action", 1, action_size, sample, mode, low_level,
                 lambda frozen, actor: frozen, log_prob, bound=1.0)


# ---- skill level -----------------------------------------------------------------------

class SkillModel(NamedTuple):
    """The interface a pretrained skill model offers skill-level SAC (and SPiRL-c's file
    implements): Z = latent size of the high-level action, h = ``horizon``.

    Attributes:
      horizon: h, env steps per skill.
      latent_size: Z.
      init_policy(skill_params) -> policy: the high-level policy, started from the prior.
      sample_policy(policy, skill_params, obs (B, S), key) -> (z (B, Z), kl (B,)): a
        reparameterized latent of pi(z | s) and KL(pi(. | s) || prior(. | s)) (closed form
        where it exists, else an unbiased single-sample estimate using that z).
      mode_policy(policy, skill_params, obs (B, S)) -> z (B, Z): pi's deterministic choice.
      decode(skill_params, obs (B, S), z (B, Z), k () int32 in [0, h), key) -> a (B, A) in
        [-1, 1]: the frozen decoder's action at step k of the skill, from the current state
        (closed-loop decoders ignore k; an open-loop one would index its action sequence).
      anchor(skill_params, policy) -> skill_params: ``policy`` in the prior's place (the
        inverse of ``init_policy``), so that ``sample_policy``'s KL is to ``policy``.
      log_prob_policy(policy, skill_params, obs (B, S), z (B, Z)) -> (B,): log pi(z | s).
    ``skill_params`` are never trained here (they sit behind ``stop_gradient``).
    """

    horizon: int
    latent_size: int
    init_policy: Callable[[Params], Params]
    sample_policy: Callable[..., Any]
    mode_policy: Callable[..., jax.Array]
    decode: Callable[..., jax.Array]
    anchor: Callable[[Params, Params], Params]
    log_prob_policy: Callable[..., jax.Array]


def make_skill_agent(skill_model: SkillModel) -> Agent:
    """The skill-level (prior-regularized, SPiRL) agent over ``skill_model``; its actor params
    are the skill model's policy (from ``init_policy`` / few-shot warm-up). Its SAC settings
    (the target KL among them) are :func:`sac_hyper`'s."""
    sg = jax.lax.stop_gradient

    def sample(policy, skill_params, obs, key):
        return skill_model.sample_policy(policy, sg(skill_params), obs, key)

    def mode(policy, skill_params, obs):
        return skill_model.mode_policy(policy, sg(skill_params), obs)

    def low_level(skill_params, obs, z, k, key):
        return skill_model.decode(sg(skill_params), obs, z, k, key)

    def log_prob(policy, skill_params, obs, z):
        return skill_model.log_prob_policy(policy, sg(skill_params), obs, z)

    return Agent("skill", skill_model.horizon, skill_model.latent_size, sample, mode,
                 low_level, skill_model.anchor, log_prob)


def make_duskill_skill_model(config: DuSkillConfig, model: Optional[DuSkill] = None, *,
                             sample_steps: Optional[int] = None) -> SkillModel:
    """DuSkill's :class:`SkillModel`: z = [z_rho, z_sigma] (Z = latent_rho + latent_sigma).

    The policy {"pi_rho", "pi_sigma"} has the priors' architecture and starts as a copy of
    them (the same layout as :mod:`duskill_mjx.fewshot`, so its warm-up applies as is);
    ``decode`` is the guided diffusion decoder (``sample_steps``: static override of the
    sampler's steps; None: ``config.sample_steps``, the full K-step DDPM).
    """
    model = make_duskill(config) if model is None else model
    lr = config.latent_rho
    rho_mod, sigma_mod = model.modules["prior_rho"], model.modules["prior_sigma"]

    def init_policy(skill_params):
        return {"pi_rho": skill_params["prior_rho"], "pi_sigma": skill_params["prior_sigma"]}

    def sample_policy(policy, skill_params, obs, key):
        k_rho, k_sigma = jax.random.split(key)
        pi_rho = rho_mod.apply({"params": policy["pi_rho"]}, obs)
        z_rho = pi_rho.mean + jnp.exp(pi_rho.log_std) * jax.random.normal(k_rho, pi_rho.mean.shape)
        pi_sigma = sigma_mod.apply({"params": policy["pi_sigma"]}, z_rho)
        z_sigma = pi_sigma.mean + jnp.exp(pi_sigma.log_std) * jax.random.normal(
            k_sigma, pi_sigma.mean.shape)
        p_rho = rho_mod.apply({"params": skill_params["prior_rho"]}, obs)
        p_sigma = sigma_mod.apply({"params": skill_params["prior_sigma"]}, z_rho)
        kl = (kl_diag_gaussian(pi_rho.mean, pi_rho.log_std, p_rho.mean, p_rho.log_std)
              + kl_diag_gaussian(pi_sigma.mean, pi_sigma.log_std, p_sigma.mean, p_sigma.log_std))
        return jnp.concatenate([z_rho, z_sigma], axis=-1), kl

    def mode_policy(policy, skill_params, obs):
        z_rho = rho_mod.apply({"params": policy["pi_rho"]}, obs).mean
        z_sigma = sigma_mod.apply({"params": policy["pi_sigma"]}, z_rho).mean
        return jnp.concatenate([z_rho, z_sigma], axis=-1)

    def decode(skill_params, obs, z, k, key):
        return model.decode(skill_params, obs, z[..., :lr], z[..., lr:], key, steps=sample_steps)

    def anchor(skill_params, policy):
        return {**skill_params, "prior_rho": policy["pi_rho"], "prior_sigma": policy["pi_sigma"]}

    def log_prob_policy(policy, skill_params, obs, z):
        z_rho = z[..., :lr]
        pi_rho = rho_mod.apply({"params": policy["pi_rho"]}, obs)
        pi_sigma = sigma_mod.apply({"params": policy["pi_sigma"]}, z_rho)
        return gaussian_log_prob(pi_rho, z_rho) + gaussian_log_prob(pi_sigma, z[..., lr:])

    return SkillModel(config.horizon, config.latent_rho + config.latent_sigma, init_policy,
                      sample_policy, mode_policy, decode, anchor, log_prob_policy)


# ---- the SAC core ----------------------------------------------------------------------

# SACConfig fields that SACHyper carries, so vmapped runs may differ in them (the others
# set shapes or the program: sizes, batch, discount, tau).
SWEEPABLE = ("lr", "actor_lr", "alpha_lr", "init_alpha", "target_kl", "target_entropy",
             "reward_scale", "actor_start", "kl_to_warmup", "warmup_kl", "awac_beta",
             "dense_reward", "explore_noise")


@struct.dataclass
class SACHyper:
    """The settings one run reads (every leaf a () array; (R,) once stacked).

    Attributes:
      init_alpha: float32 the temperature at init.
      critic_lr, actor_lr, alpha_lr: float32 Adam step sizes (alpha_lr 0: fixed temperature).
      reward_scale: float32 factor on the rewards in the critic target.
      cost_target: float32 c_target: -target_entropy at the action level, the target
        KL(pi || prior) at the skill level.
      actor_start: int32 updates before the actor and the temperature move.
      kl_to_warmup: int32 1: the regularizer pulls towards the warmed-up policy (read by
        the online loop's init, which anchors the run's frozen model; not by the update).
      warmup_kl: float32 weight of KL(pi || prior) in the warm-up's loss (read by the
        online loop's init).
      awac_beta: float32 0: the reparameterized actor update; > 0: the advantage-weighted
        one with this temperature.
      dense_reward: float32 weight of the env's shaping reward in the transitions' rewards
        (read by the online loop's collection, not by the update).
      explore_noise: float32 std of the noise on the training lanes' actions (read by the
        online loop's collection, not by the update).
    """

    init_alpha: jax.Array
    critic_lr: jax.Array
    actor_lr: jax.Array
    alpha_lr: jax.Array
    reward_scale: jax.Array
    cost_target: jax.Array
    actor_start: jax.Array
    kl_to_warmup: jax.Array
    warmup_kl: jax.Array
    awac_beta: jax.Array
    dense_reward: jax.Array
    explore_noise: jax.Array


def check_level(level: str, config: SACConfig) -> None:
    """Refuses settings that the regularizer of a ``level`` ("action" or "skill", an
    Agent's name) agent does not have, before anything is traced or trained.

    Raises:
      ValueError: ``kl_to_warmup`` 1 or ``warmup_kl`` > 0 for the action level (its
        regularizer has no prior).
    """
    if level == "action" and config.kl_to_warmup:
        raise ValueError("SACConfig.kl_to_warmup=1 needs a skill-level agent (DuSkill, "
                         "SPiRL-c); the action level (BC+SAC) regularizes with log pi")
    if level == "action" and config.warmup_kl:
        raise ValueError(f"SACConfig.warmup_kl={config.warmup_kl} needs a skill-level agent "
                         "(DuSkill, SPiRL-c); the action level (BC+SAC) has no prior")


def sac_hyper(agent: Agent, config: SACConfig) -> SACHyper:
    """The :class:`SACHyper` of ``config`` for ``agent`` (c_target: -target_entropy, by
    default the action size, at the action level; target_kl at the skill level).

    Raises:
      ValueError: from :func:`check_level`.
    """
    check_level(agent.name, config)
    if agent.name == "action":
        cost = (float(agent.action_size) if config.target_entropy is None
                else -float(config.target_entropy))
    else:
        cost = float(config.target_kl)
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    return SACHyper(
        init_alpha=f32(config.init_alpha), critic_lr=f32(config.lr),
        actor_lr=f32(config.lr if config.actor_lr is None else config.actor_lr),
        alpha_lr=f32(config.lr if config.alpha_lr is None else config.alpha_lr),
        reward_scale=f32(config.reward_scale), cost_target=f32(cost),
        actor_start=jnp.asarray(config.actor_start, jnp.int32),
        kl_to_warmup=jnp.asarray(config.kl_to_warmup, jnp.int32),
        warmup_kl=f32(config.warmup_kl), awac_beta=f32(config.awac_beta),
        dense_reward=f32(config.dense_reward), explore_noise=f32(config.explore_noise))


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


def make_sac(agent: Agent, obs_size: int, config: SACConfig = SACConfig()) -> SAC:
    """SAC for ``agent`` on observations of ``obs_size``.

    Returns a SAC of pure, jittable (and vmappable) functions:
      init(key, actor_params, hyper=None) -> SACState: fresh twin critics (MLP ``depth`` x
        ``hidden`` on [s, u] -> 1, LayerNorm'd with ``critic_layer_norm``), targets equal
        to them, log_alpha = log(hyper.init_alpha); ``hyper`` (a SACHyper, may be traced:
        a run's own settings) defaults to ``config``'s (:func:`sac_hyper`).
      update(state, frozen, batch: Transition with (B, ...) leaves, key) -> (state, metrics
        dict of scalars): one gradient step of the critics and, from update
        ``state.hyper.actor_start`` on, of the actor and temperature (all computed from the
        state before the step), then the Polyak update; settings from ``state.hyper``.
        Metrics: critic_loss, actor_loss, alpha, cost (mean c(s)), q, target_q, alpha_loss,
        actor_on, awac_weight_max (0 without AWAC), policy_spread (mean |u - mode(s)| of
        the policy's samples) and replay_gap (mean |u_D - mode(s)| of the replayed
        actions), per action dim, the policy's before the step.
      q_values(critic, obs (B, S), u (B, U)) -> (2, B).
    """
    critic_mod = MLP(config.hidden, config.depth, 1, nn.relu,
                     layer_norm=bool(config.critic_layer_norm))
    # Adam's moments; each learner scales them by its own (traced, per-run) step size, as
    # optax.adam(lr) would with a constant one
    tx = optax.scale_by_adam()
    sg = jax.lax.stop_gradient

    def step(params, grads, opt_state, lr):
        upd, opt_state = tx.update(grads, opt_state, params)
        return jax.tree.map(lambda p, u: p + (-lr) * u, params, upd), opt_state

    def q_values(critic, obs, u):
        x = jnp.concatenate([obs, u], axis=-1)
        return jax.vmap(lambda p: critic_mod.apply({"params": p}, x)[..., 0])(critic)

    def init(key, actor_params, hyper: Optional[SACHyper] = None) -> SACState:
        hyper = sac_hyper(agent, config) if hyper is None else hyper
        dummy = jnp.zeros((1, obs_size + agent.action_size))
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

        u_next, c_next = agent.sample(state.actor, frozen, batch.next_obs, k_next)
        q_next = jnp.min(q_values(state.target_critic, batch.next_obs, u_next), axis=0)
        y = sg(hp.reward_scale * batch.reward
               + config.discount * (1.0 - batch.terminal) * (q_next - alpha * c_next))

        def critic_loss(critic):
            q = q_values(critic, batch.obs, batch.action)  # (2, B)
            return jnp.sum(jnp.mean((q - y) ** 2, axis=-1)), q

        (l_q, q), g_q = jax.value_and_grad(critic_loss, has_aux=True)(state.critic)

        awac = hp.awac_beta > 0
        beta = jnp.where(awac, hp.awac_beta, 1.0)  # no 0 divisor in the unused branch

        n_v = config.awac_value_samples

        def actor_loss(actor):
            u, c = agent.sample(actor, frozen, batch.obs, k_pi)
            q_pi = jnp.min(q_values(sg(state.critic), batch.obs, u), axis=0)
            reparam = jnp.mean(sg(alpha) * c - q_pi)
            # AWAC: advantage of the replayed action over V(s), the mean over the
            # policy's sample u and n_v - 1 more (keys folded from k_pi: u as with n_v 1)
            v = q_pi
            if n_v > 1:
                more = jax.vmap(lambda j: jnp.min(q_values(
                    sg(state.critic), batch.obs,
                    agent.sample(actor, frozen, batch.obs, jax.random.fold_in(k_pi, j))[0]),
                    axis=0))(jnp.arange(1, n_v))  # (n_v - 1, B)
                v = (q_pi + jnp.sum(more, axis=0)) / n_v
            adv = sg(jnp.min(q, axis=0) - v)
            w = sg(adv.shape[0] * jax.nn.softmax(adv / beta))  # (B,), mean 1
            logp = agent.log_prob(actor, frozen, batch.obs, batch.action)
            weighted = jnp.mean(sg(alpha) * c - w * logp)
            return jnp.where(awac, weighted, reparam), (c, jnp.max(w), u)

        (l_pi, (c, w_max, u_pi)), g_pi = jax.value_and_grad(actor_loss, has_aux=True)(
            state.actor)
        # The policy's reach, per action dim: its samples' spread about its mode, and the
        # replayed actions' distance from that mode (AWAC moves the mode only towards
        # replayed actions, so a narrow policy explores and moves little)
        mode = sg(agent.mode(state.actor, frozen, batch.obs))
        spread = jnp.mean(jnp.abs(sg(u_pi) - mode))
        gap = jnp.mean(jnp.abs(batch.action - mode))

        def alpha_loss(log_alpha):
            return jnp.mean(log_alpha * sg(hp.cost_target - c))

        l_alpha, g_alpha = jax.value_and_grad(alpha_loss)(state.log_alpha)

        critic, critic_opt = step(state.critic, g_q, state.critic_opt, hp.critic_lr)
        moved = step(state.actor, g_pi, state.actor_opt, hp.actor_lr) + step(
            state.log_alpha, g_alpha, state.alpha_opt, hp.alpha_lr)
        kept = (state.actor, state.actor_opt, state.log_alpha, state.alpha_opt)
        on = state.steps >= hp.actor_start  # before: the critics learn alone
        actor, actor_opt, log_alpha, alpha_opt = jax.tree.map(
            lambda a, b: jnp.where(on, a, b), moved, kept)
        target = jax.tree.map(lambda t, p: (1.0 - config.tau) * t + config.tau * p,
                              state.target_critic, critic)
        new = SACState(actor=actor, critic=critic, target_critic=target, log_alpha=log_alpha,
                       actor_opt=actor_opt, critic_opt=critic_opt, alpha_opt=alpha_opt,
                       steps=state.steps + 1, hyper=hp)
        metrics = {"critic_loss": l_q, "actor_loss": l_pi, "alpha": alpha, "cost": jnp.mean(c),
                   "q": jnp.mean(q), "target_q": jnp.mean(y), "alpha_loss": l_alpha,
                   "actor_on": on.astype(jnp.float32),
                   "awac_weight_max": jnp.where(awac, w_max, 0.0),
                   "policy_spread": spread, "replay_gap": gap}
        return new, metrics

    return SAC(agent, config, init, update, q_values)


__all__ = ["Agent", "SAC", "SACConfig", "SACHyper", "SACState", "SWEEPABLE", "SkillModel",
           "Transition", "explore", "make_action_agent", "make_duskill_skill_model", "make_sac",
           "make_skill_agent", "sac_hyper", "tanh_gaussian_actor", "tanh_gaussian_log_prob",
           "tanh_gaussian_sample"]
