"""What online SAC acts with: an :class:`Agent`, at the action level or at the skill level.

The SAC core (:mod:`duskill_mjx.sac`) and the online trainer (:mod:`duskill_mjx.online`)
read nothing of a method but its Agent, which each method's file builds
(``Method.online_agent``). Two kinds exist, differing only in what the actor outputs and
what the temperature weighs:

* **action level** (BC+SAC, :func:`make_action_agent`): the actor is a tanh-squashed
  Gaussian over env actions, started from a BC policy; the regularizer is log pi(a | s)
  (maximum entropy).
* **skill level** (DuSkill, SPiRL-c; :func:`make_skill_agent`): the actor outputs a skill
  latent z every h env steps, which a frozen skill decoder turns into actions. The actor
  is a *residual* on the warmed-up policy (below): a Gaussian over offsets in the prior's
  standard deviations, regularized by their KL to the unit Gaussian, and the latent the
  decoder gets is bounded by a tanh (the latent bound, below). A pretrained skill model
  offers this through a :class:`SkillModel`.

**The residual actor** (skill level). With b(s) the warmed-up policy's latent choice
(its mode; frozen), sigma_p(s) the prior's per-dimension standard deviation and
u ~ N(m(s), exp(l(s))^2) the output of a new MLP (5 x 128, the paper's actor) whose last
layer starts at zero (m = 0, l = 0),

    x = b(s) + sigma_p(s) * u,   c(s) = KL(N(m, exp(l)^2) || N(0, I)),

and the latent is the bounded x. c(s) equals the KL of the latent's Gaussian to
N(b(s), sigma_p(s)^2), the prior's spread re-centred on the warm-up's choice (the KL is
invariant under that affine map), so it is SPiRL's divergence to a unit-Gaussian prior in
whitened coordinates. The actor starts as the warm-up, acting with the prior's spread,
at c = 0.

Why not a KL to a policy's own Gaussian (measured on an H200, DuSkill, speed, 6 targets x
2 seeds, 3e5 env steps; ``docs/results/records/2026-12-25_h200_df15ae6``): to the prior
(SPiRL's), the policy is pulled back to the prior, which scores little at Level 3 (its
training episodes there scored 0.11 and 0.03 stages in the last 5e4 env steps, for target
KLs of 0.5 and 0.1 nats per dimension); to the warmed-up policy, the KL reached 1e10
to 1e11 nats within 5e4 env steps, far beyond SPiRL's clamp, where the regularizer has
no gradient, and alpha rose past 1e3. A KL of that size for latent moves of order one
needs reference standard deviations near the log-std floor's e^-10: few-shot training on
one trajectory narrows some of the policy's latent dimensions that far. The evaluation
over all four settings fell from 2.60 stages at the warm-up to 0.47 at 5e4 env steps.

**The latent bound** (skill level; SPiRL bounds its latents with ``2 tanh(x)`` for a
unit-Gaussian prior). Per latent dimension i, with ``lo_i`` / ``hi_i`` the least /
greatest of mu_i(s) -/+ 2 sigma_i(s) of the prior over a set of the run's states
(:func:`latent_bound`; the online trainer takes the states of the run's warm-up
trajectory, or the training envs' first states without one): centre c = (lo + hi) / 2,
half-width w = (hi - lo) / 2, and

    z = c + w tanh((x - c) / w)   in (lo, hi).

The prior is trained to fit the pretraining posteriors, so mu +- 2 sigma spans the
posteriors the decoder was trained on at those states; for a unit-Gaussian prior the rule
gives SPiRL's bound (+-2). Unlike SPiRL's 2 tanh(x), which doubles small latents, this
map is the identity to first order at c, so the prior and the warmed-up policy act as
they did without the bound wherever their latents lie well inside it. The KL is taken on
the unsquashed latent, as SPiRL compares its prior on the unsquashed variable. The run's
bound (centre and half-width) is among the trainer's warm-up metrics, so it is in the
run's record.

**The offset bound** (skill level, ``SACConfig.offset_bound`` = B, ours; 0: none). The
latent bound spans the prior over all of a run's states, so at one state it admits latents
many of that state's prior standard deviations away. A narrow prior makes that a wide
region: DuSkill's residual went to KLs of 1e3 to 1e5 nats, past the clamp, and its score
fell, while SPiRL-c's (a broader prior, a 32-dimensional latent) stayed at 16 to 35 nats and
rose (docs/results/table2.md). With B > 0 the offset is bounded at each state,

    x = b(s) + sigma_p(s) * B tanh(u / B),

so the latent stays within B of that state's prior standard deviations of the warm-up's
choice in every dimension: SPiRL's 2 tanh in the whitened coordinates of the prior at that
state. Like the latent bound it is the identity to first order at u = 0, and c(s) stays
the KL of the unbounded u.

Shapes: B = batch, S = observation size, U = SAC action size (env action size A at the
action level; latent size Z at the skill level), A = env action size.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from duskill_mjx.nets import Gaussian, GaussianMLP, gaussian_log_prob, kl_diag_gaussian

Params = Any

# The prior's standard deviations on each side of its mean that the latent bound spans
# (SPiRL's 2 for its unit-Gaussian prior).
BOUND_STDS = 2.0


class Agent(NamedTuple):
    """What the SAC core and the online trainer need of a variant.

    Attributes:
      name: "action" or "skill".
      horizon: env steps per decision (1, or the skill length h).
      action_size: U, the SAC action's size.
      bind(params, obs (N, S), valid (N,) bool, offset_bound=0.0) -> (frozen, metrics
        dict): what the functions below read as ``frozen``, from the method's pretrained
        ``params`` and states of the run (the skill level's latent bound is taken at the
        valid ones; ``offset_bound``, a () float that may be traced, is the skill level's
        offset bound, ignored at the action level);
        metrics: arrays to record (the skill level's ``latent_center`` and
        ``latent_halfwidth``, (Z,) each; none at the action level).
      actor(policy, frozen, obs (N, S), key) -> (actor params, metrics dict of scalars):
        SAC's actor started from a method ``policy`` (BC's policy itself at the action
        level; at the skill level the residual actor on ``policy``, its offset net drawn
        with ``key``); metrics at the states ``obs`` (the skill level's
        ``warmup_shift``: the mean |b(s) - mu_p(s)| / sigma_p(s) of the policy's latent
        choice from the prior's mean, in prior standard deviations per dimension; none at
        the action level).
      sample(actor, frozen, obs (B, S), key) -> (u (B, U), c (B,)): a reparameterized
        action and the regularizer c(s) (log pi(u | s), or the residual's KL).
      mode(actor, frozen, obs (B, S)) -> u (B, U): the deterministic action (evaluation).
      low_level(frozen, obs (B, S), u (B, U), k () int32 step within the decision, key)
        -> a (B, A) in [-1, 1]: the env action at each of the ``horizon`` env steps.
    ``frozen`` holds the pretrained model the agent reads and never trains.
    """

    name: str
    horizon: int
    action_size: int
    bind: Callable[..., Any]
    actor: Callable[..., Any]
    sample: Callable[..., Any]
    mode: Callable[..., jax.Array]
    low_level: Callable[..., jax.Array]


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
    its params are the actor params (e.g. a BC policy's); actions are bounded to [-1, 1]
    by the tanh. Its SAC settings (the target entropy among them) are
    :func:`duskill_mjx.sac.sac_hyper`'s."""

    def bind(params, obs, valid, offset_bound=0.0):
        return params, {}

    def init_actor(policy, frozen, obs, key):
        return policy, {}

    def sample(actor_params, frozen, obs, key):
        return tanh_gaussian_sample(actor.apply({"params": actor_params}, obs), key)

    def mode(actor_params, frozen, obs):
        return jnp.tanh(actor.apply({"params": actor_params}, obs).mean)

    def low_level(frozen, obs, u, k, key):
        return u

    return Agent("action", 1, action_size, bind, init_actor, sample, mode, low_level)


# ---- skill level -----------------------------------------------------------------------

class SkillModel(NamedTuple):
    """The interface a pretrained skill model offers skill-level SAC (DuSkill's and SPiRL-c's
    method files implement it): Z = latent size of the high-level action, h = ``horizon``.
    Every latent here is unsquashed (the bound is :func:`make_skill_agent`'s).

    Attributes:
      horizon: h, env steps per skill.
      latent_size: Z.
      init_policy(skill_params) -> policy: the high-level policy, started from the prior.
      mode_policy(policy, skill_params, obs (B, S)) -> z (B, Z): pi's deterministic choice.
      decode(skill_params, obs (B, S), z (B, Z), k () int32 in [0, h), key) -> a (B, A) in
        [-1, 1]: the frozen decoder's action at step k of the skill, from the current state
        (closed-loop decoders ignore k; an open-loop one would index its action sequence).
      prior_moments(skill_params, obs (B, S)) -> (mean (B, Z), std (B, Z)): the prior's
        per-dimension mean and standard deviation at each state (a hierarchical prior's
        lower level at its upper level's mean), for the residual's scale and the bound.
    ``skill_params`` are never trained here (they sit behind ``stop_gradient``).
    """

    horizon: int
    latent_size: int
    init_policy: Callable[[Params], Params]
    mode_policy: Callable[..., jax.Array]
    decode: Callable[..., jax.Array]
    prior_moments: Callable[..., Any]


@struct.dataclass
class LatentBound:
    """The skill level's latent bound (module docstring): z = center + halfwidth *
    tanh((x - center) / halfwidth), every leaf (Z,)."""

    center: jax.Array
    halfwidth: jax.Array

    @property
    def low(self) -> jax.Array:
        return self.center - self.halfwidth

    @property
    def high(self) -> jax.Array:
        return self.center + self.halfwidth


@struct.dataclass
class SkillFrozen:
    """What the skill agent reads as ``frozen``: the pretrained skill model's params, the
    run's latent bound and its offset bound (() float32, 0: none)."""

    params: Any
    bound: LatentBound
    offset_bound: jax.Array


# the least half-width of a bound (a prior that is a point in some dimension)
_MIN_HALFWIDTH = 1e-6

# the residual actor's log-std range, in prior standard deviations (SAC's usual [-5, 2])
OFFSET_LOG_STD_MIN, OFFSET_LOG_STD_MAX = -5.0, 2.0


def latent_bound(mean: jax.Array, std: jax.Array, valid: jax.Array) -> LatentBound:
    """The bound of the module docstring from the prior's moments (N, Z) at N states, of
    which the ``valid`` (N,) ones count (at least one must be)."""
    v = valid[:, None]
    lo = jnp.min(jnp.where(v, mean - BOUND_STDS * std, jnp.inf), axis=0)
    hi = jnp.max(jnp.where(v, mean + BOUND_STDS * std, -jnp.inf), axis=0)
    return LatentBound(center=0.5 * (lo + hi),
                       halfwidth=jnp.maximum(0.5 * (hi - lo), _MIN_HALFWIDTH))


def squash(x: jax.Array, bound: LatentBound) -> jax.Array:
    """z (..., Z) inside the bound from the unsquashed latent x (..., Z)."""
    return bound.center + bound.halfwidth * jnp.tanh((x - bound.center) / bound.halfwidth)


def bound_offset(u: jax.Array, limit: jax.Array) -> jax.Array:
    """The offset u (..., Z) bounded to (-limit, limit) by limit * tanh(u / limit); u as it
    is where the () ``limit`` is 0 (the module docstring's offset bound)."""
    on = limit > 0
    scale = jnp.where(on, limit, 1.0)
    return jnp.where(on, scale * jnp.tanh(u / scale), u)


def last_layer(params) -> tuple[str, str]:
    """(module, layer): the names of the last Dense layer of MLP params (flax ``Dense_<i>``
    layers under one module, e.g. a GaussianMLP's)."""
    (mlp, layers), = params.items()
    return mlp, max(layers, key=lambda name: int(name.rsplit("_", 1)[1]))


def zero_last_layer(params):
    """MLP params with the last Dense layer's kernel and bias zero (:func:`last_layer`): a
    GaussianMLP that outputs mean 0 and log-std 0 everywhere."""
    mlp, last = last_layer(params)
    layers = params[mlp]
    return {mlp: {**layers, last: jax.tree.map(jnp.zeros_like, layers[last])}}


def make_skill_agent(skill_model: SkillModel, hidden: int = 128, depth: int = 5) -> Agent:
    """The skill-level agent over ``skill_model``: the residual actor of the module
    docstring (its offset net an MLP of ``depth`` x ``hidden``, the paper's actor), its
    latents bounded. Actor params: {"base": the method's policy (behind stop_gradient:
    never trained), "offset": the offset net}; ``frozen`` a :class:`SkillFrozen`. Its SAC
    settings (the target KL among them) are :func:`duskill_mjx.sac.sac_hyper`'s."""
    sg = jax.lax.stop_gradient
    Z = skill_model.latent_size
    net = GaussianMLP(hidden, depth, Z, OFFSET_LOG_STD_MIN, OFFSET_LOG_STD_MAX)

    def bind(params, obs, valid, offset_bound=0.0):
        mean, std = skill_model.prior_moments(sg(params), obs)
        bound = latent_bound(mean, std, valid)
        frozen = SkillFrozen(params, bound, jnp.asarray(offset_bound, jnp.float32))
        return frozen, {"latent_center": bound.center, "latent_halfwidth": bound.halfwidth}

    def init_actor(policy, frozen, obs, key):
        offset = zero_last_layer(net.init(key, obs[:1])["params"])
        mean, std = skill_model.prior_moments(sg(frozen.params), obs)
        b = skill_model.mode_policy(sg(policy), sg(frozen.params), obs)
        shift = jnp.mean(jnp.abs(b - mean) / jnp.maximum(std, _MIN_HALFWIDTH))
        return {"base": policy, "offset": offset}, {"warmup_shift": shift}

    def parts(actor, frozen, obs):
        """(b (B, Z), sigma_p (B, Z), offset Gaussian over u)."""
        b = sg(skill_model.mode_policy(sg(actor["base"]), sg(frozen.params), obs))
        std = sg(skill_model.prior_moments(sg(frozen.params), obs)[1])
        return b, std, net.apply({"params": actor["offset"]}, obs)

    def sample(actor, frozen, obs, key):
        b, std, d = parts(actor, frozen, obs)
        u = d.mean + jnp.exp(d.log_std) * jax.random.normal(key, d.mean.shape)
        x = b + std * bound_offset(u, frozen.offset_bound)
        return squash(x, frozen.bound), kl_diag_gaussian(d.mean, d.log_std, 0.0, 0.0)

    def mode(actor, frozen, obs):
        b, std, d = parts(actor, frozen, obs)
        return squash(b + std * bound_offset(d.mean, frozen.offset_bound), frozen.bound)

    def low_level(frozen, obs, z, k, key):
        return skill_model.decode(sg(frozen.params), obs, z, k, key)

    return Agent("skill", skill_model.horizon, Z, bind, init_actor, sample, mode, low_level)


__all__ = ["Agent", "BOUND_STDS", "LatentBound", "SkillFrozen", "SkillModel", "bound_offset",
           "last_layer", "latent_bound", "make_action_agent", "make_skill_agent", "squash",
           "tanh_gaussian_actor", "tanh_gaussian_log_prob", "tanh_gaussian_sample",
           "zero_last_layer"]
