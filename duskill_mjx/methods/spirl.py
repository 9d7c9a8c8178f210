"""SPiRL (Pertsch et al. 2020) and SPiRL-c (closed-loop decoder, as in SkiLD), each with a
"*" variant that also fine-tunes the decoder on the few-shot set (DuSkill paper, appendix
"SPiRL").

Model (params dict with one entry per module; every net an MLP of ``depth`` ReLU layers of
``hidden`` units, the appendix's "5 layers of 128 size MLP"):

* ``enc``    q(z | s, a): a diagonal Gaussian over the flattened window. With
  ``encoder_input="states_actions"`` (default) it reads [s_t..s_{t+h-1}, a_t..a_{t+h-1}],
  the same input as DuSkill's enc_rho, so the comparison isolates the decoder; with
  ``"actions"`` only the actions, as in SPiRL's paper.
* ``prior``  p(z | s_t): diagonal Gaussian, the high-level policy's initialization.
* ``dec``    open loop (SPiRL): dec(z) -> (a_t..a_{t+h-1}), h actions from z alone; closed
  loop (SPiRL-c): dec(s_t, z) -> a_t, applied at every step of the window.

Pretraining loss per window batch (means over the batch):

  L = L_rec + beta KL(q || N(0, I)) + KL(sg(q) || p(. | s_t)),

with L_rec = sum over the h steps and action dims of (dec - a)^2, z ~ q reparameterized.
That is the Gaussian NLL of a fixed-variance (sigma^2 = 1/2) decoder up to a constant, the
same scale as DuSkill's noise-prediction L_rec, so beta means the same in both. The
stop-gradient keeps the prior's KL off the encoder (SPiRL's sg).

Few-shot: the policy pi(z | s_t) starts from the prior and is trained with L_rec of the
demo windows, z ~ pi(. | s_t) reparameterized, through the frozen decoder (as DuSkill's
few-shot does); the "*" variants put a copy of the decoder in
the policy and train it too. Acting: every h steps (t % h == 0) z ~ pi(. | s_t); the open
loop plays action t % h of the window decoded from z, the closed loop decodes a_t =
dec(s_t, z) at every step (the decoder's mean, clipped to [-1, 1]).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, NamedTuple, Optional, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from duskill_mjx.agent import SkillModel, make_skill_agent
from duskill_mjx.config import is_number, is_positive_int
from duskill_mjx.method import Method
from duskill_mjx.nets import (MLP, Gaussian, GaussianMLP, gaussian_sample,
                             kl_diag_gaussian)

Params = Dict[str, Any]
ENCODER_INPUTS = ("states_actions", "actions")


@dataclasses.dataclass(frozen=True)
class SPiRLConfig:
    """Hyperparameters of SPiRL / SPiRL-c (appendix Table "Hyperparameter settings for SPiRL").

    Raises (from ``__post_init__``):
      ValueError: naming the field, for a non-positive size / step count / rate, a negative
        beta, log_std_min >= log_std_max or an unknown encoder_input.
    """

    lr: float = 1e-3  # paper: learning rate 1e-3 (Adam: ours, as DuSkill's)
    batch_size: int = 128  # paper: batch size 128
    num_steps: int = 100_000  # paper: timestep 1e5 (gradient steps)
    hidden: int = 128  # paper: encoder / prior / decoder "5 layers of 128 size MLP"
    depth: int = 5  # paper: 5 layers; ours: 5 hidden Dense layers + a linear output (as DuSkill)
    horizon: int = 10  # paper: skill length h = 10
    latent: int = 32  # paper: latent size 32
    beta: float = 5e-4  # paper: regularization term beta
    obs_size: int = 80  # ours: envs.OBS_SIZE
    action_size: int = 4  # ours: envs.ACTION_SIZE
    log_std_min: float = -10.0  # ours: as DuSkillConfig
    log_std_max: float = 2.0  # ours: as DuSkillConfig
    encoder_input: str = "states_actions"  # ours: DuSkill's enc_rho input (see module doc)

    def __post_init__(self):
        name = type(self).__name__

        def fail(field, why):
            raise ValueError(f"{name}.{field} {why}, got {getattr(self, field)!r}")

        for field in ("batch_size", "num_steps", "hidden", "depth", "horizon", "latent",
                      "obs_size", "action_size"):
            v = getattr(self, field)
            if not is_positive_int(v):
                fail(field, "must be an int >= 1")
        if not is_number(self.lr) or self.lr <= 0:
            fail("lr", "must be a finite number > 0")
        if not is_number(self.beta) or self.beta < 0:
            fail("beta", "must be a finite number >= 0")
        for field in ("log_std_min", "log_std_max"):
            if not is_number(getattr(self, field)):
                fail(field, "must be a finite number")
        if not self.log_std_min < self.log_std_max:
            fail("log_std_min", f"must be < log_std_max={self.log_std_max!r}")
        if self.encoder_input not in ENCODER_INPUTS:
            fail("encoder_input", f"must be one of {ENCODER_INPUTS}")


class SPiRL(NamedTuple):
    """Pure functions of a SPiRL / SPiRL-c model (see :func:`make_spirl`)."""

    config: SPiRLConfig
    closed_loop: bool
    modules: Dict[str, nn.Module]
    init: Callable[..., Params]
    encode: Callable[..., Tuple[jax.Array, Gaussian]]
    prior: Callable[..., Gaussian]
    decode: Callable[..., jax.Array]
    decode_window: Callable[..., jax.Array]
    rec_loss: Callable[..., jax.Array]
    vae_loss: Callable[..., Tuple[jax.Array, Dict[str, jax.Array], Gaussian]]
    loss: Callable[..., Tuple[jax.Array, Dict[str, jax.Array]]]


def make_spirl(config: SPiRLConfig, closed_loop: bool) -> SPiRL:
    """Builds a SPiRL (``closed_loop`` False) or SPiRL-c (True) model; pure, jittable functions.

    B... = any leading batch dims, h = config.horizon, S = obs_size, A = action_size,
    L = latent.

      init(key) -> params {"enc", "prior", "dec"}.
      encode(params, obs_window (B..., h, S), act_window (B..., h, A), key) ->
        (z (B..., L) reparameterized sample, q Gaussian of (B..., L)).
      prior(params, s_t (B..., S)) -> p(z | s_t), Gaussian of (B..., L).
      decode(params, s_t (B..., S), z (B..., L)) -> closed loop: a_t (B..., A); open loop:
        the window (B..., h, A), s_t unused. The decoder's mean, not clipped.
      decode_window(params, obs_window (B..., h, S), z (B..., L)) -> (B..., h, A): the
        decoded actions of a window (open loop ignores obs_window).
      rec_loss(params, window, z (B, L)) -> scalar: mean over B of the summed squared error
        of decode_window against window.actions.
      vae_loss(params, window, key) -> (L_rec + beta KL(q || N(0, I)), metrics, q).
      loss(params, window, key) -> (vae loss + KL(sg(q) || p(. | s_t)), metrics).
    ``window`` is a data.Window (obs (B, h, S), actions (B, h, A)).

    Raises:
      ValueError: ``closed_loop`` not a bool.
    """
    if not isinstance(closed_loop, bool):
        raise ValueError(f"make_spirl: closed_loop must be a bool, got {closed_loop!r}")
    cfg = config
    h, S, A, L = cfg.horizon, cfg.obs_size, cfg.action_size, cfg.latent
    gauss = GaussianMLP(cfg.hidden, cfg.depth, L, cfg.log_std_min, cfg.log_std_max)
    dec_out = A if closed_loop else h * A
    modules = {"enc": gauss, "prior": gauss, "dec": MLP(cfg.hidden, cfg.depth, dec_out, nn.relu)}
    enc_in = h * A + (h * S if cfg.encoder_input == "states_actions" else 0)

    def apply(params, name, x):
        return modules[name].apply({"params": params[name]}, x)

    def init(key: jax.Array) -> Params:
        k_enc, k_prior, k_dec = jax.random.split(key, 3)
        return {
            "enc": modules["enc"].init(k_enc, jnp.zeros((1, enc_in)))["params"],
            "prior": modules["prior"].init(k_prior, jnp.zeros((1, S)))["params"],
            "dec": modules["dec"].init(k_dec, jnp.zeros((1, L + (S if closed_loop else 0)))
                                       )["params"],
        }

    def encode(params, obs_window, act_window, key):
        lead = act_window.shape[:-2]
        parts = [act_window.reshape(lead + (-1,))]
        if cfg.encoder_input == "states_actions":
            parts.insert(0, obs_window.reshape(lead + (-1,)))
        q = apply(params, "enc", jnp.concatenate(parts, axis=-1))
        return gaussian_sample(key, q), q

    def prior(params, s_t):
        return apply(params, "prior", s_t)

    def decode(params, s_t, z):
        if closed_loop:
            return apply(params, "dec", jnp.concatenate([s_t, z], axis=-1))
        out = apply(params, "dec", z)
        return out.reshape(out.shape[:-1] + (h, A))

    def decode_window(params, obs_window, z):
        if not closed_loop:
            return decode(params, None, z)
        zs = jnp.broadcast_to(z[..., None, :], obs_window.shape[:-1] + z.shape[-1:])
        return decode(params, obs_window, zs)

    def rec_loss(params, window, z):
        err = (decode_window(params, window.obs, z) - window.actions) ** 2  # (B, h, A)
        return jnp.mean(jnp.sum(err, axis=(-2, -1)))

    def vae_loss(params, window, key):
        z, q = encode(params, window.obs, window.actions, key)
        rec = rec_loss(params, window, z)
        kl = jnp.mean(kl_diag_gaussian(q.mean, q.log_std, 0.0, 0.0))
        total = rec + cfg.beta * kl
        return total, {"vae": total, "rec": rec, "kl": kl,
                       "q_std": jnp.mean(jnp.exp(q.log_std))}, q

    def loss(params, window, key):
        vae, metrics, q = vae_loss(params, window, key)
        q = jax.tree.map(jax.lax.stop_gradient, q)
        p = prior(params, window.obs[..., 0, :])
        prior_kl = jnp.mean(kl_diag_gaussian(q.mean, q.log_std, p.mean, p.log_std))
        total = vae + prior_kl
        return total, {**metrics, "loss": total, "prior": prior_kl}

    return SPiRL(cfg, closed_loop, modules, init, encode, prior, decode, decode_window,
                 rec_loss, vae_loss, loss)


def merge_policy(params: Params, policy: Params) -> Params:
    """The skill params a policy acts with: the pretrained ``params`` (behind stop_gradient)
    with the policy's prior ("pi") and, for the "*" variants, its decoder ("dec")."""
    merged = {**jax.lax.stop_gradient(params), "prior": policy["pi"]}
    if "dec" in policy:
        merged["dec"] = policy["dec"]
    return merged


def method_name(closed_loop: bool, finetune_decoder: bool) -> str:
    """The table name: "SPiRL", "SPiRL*", "SPiRL-c" or "SPiRL-c*"."""
    return "SPiRL" + ("-c" if closed_loop else "") + ("*" if finetune_decoder else "")


def make_spirl_skill_model(config: SPiRLConfig = SPiRLConfig()) -> SkillModel:
    """SPiRL-c's :class:`duskill_mjx.agent.SkillModel` for skill-level SAC (Table 2).

    The high-level policy {"pi"} has the prior's architecture and starts as its copy (the
    layout of this file's few-shot policy, so the warm-up applies as is); the residual
    actor's base is its mean, its scale the prior's std; the frozen closed-loop decoder's
    mean action is clipped to [-1, 1].
    """
    model = make_spirl(config, closed_loop=True)

    def init_policy(skill_params):
        return {"pi": skill_params["prior"]}

    def mode_policy(policy, skill_params, obs):
        return model.prior(merge_policy(skill_params, policy), obs).mean

    def decode(skill_params, obs, z, k, key):
        return jnp.clip(model.decode(skill_params, obs, z), -1.0, 1.0)

    def prior_moments(skill_params, obs):
        prior = model.prior(jax.lax.stop_gradient(skill_params), obs)
        return prior.mean, jnp.exp(prior.log_std)

    return SkillModel(config.horizon, config.latent, init_policy, mode_policy, decode,
                      prior_moments)


def make_spirl_method(config: SPiRLConfig = SPiRLConfig(), *, closed_loop: bool,
                      finetune_decoder: bool, name: Optional[str] = None,
                      fewshot_lr: Optional[float] = None) -> Method:
    """SPiRL (open loop) or SPiRL-c (closed loop) as a Method; ``finetune_decoder`` makes the
    "*" variant. ``name`` defaults to :func:`method_name`.

    Policy: {"pi": prior params} (+ {"dec": decoder params} with ``finetune_decoder``).
    Carry: (z (L,), plan (h, A)) open loop, (z (L,),) closed loop.

    Raises:
      ValueError: config not a SPiRLConfig, or a flag not a bool.
    """
    if not isinstance(config, SPiRLConfig):
        raise ValueError(f"make_spirl_method: config must be a SPiRLConfig, got "
                         f"{type(config).__name__}")
    if not isinstance(finetune_decoder, bool):
        raise ValueError(f"make_spirl_method: finetune_decoder must be a bool, got "
                         f"{finetune_decoder!r}")
    model = make_spirl(config, closed_loop)
    h, A, L = config.horizon, config.action_size, config.latent

    def init_policy(params, demos=None, source=None):
        policy = {"pi": params["prior"]}
        if finetune_decoder:
            policy["dec"] = params["dec"]
        return policy

    def fewshot_loss(policy, params, window, key):
        merged = merge_policy(params, policy)
        pi = model.prior(merged, window.obs[..., 0, :])
        rec = model.rec_loss(merged, window, gaussian_sample(key, pi))
        return rec, {"rec": rec, "pi_std": jnp.mean(jnp.exp(pi.log_std))}

    def init_carry():
        z = jnp.zeros((L,), jnp.float32)
        return (z,) if closed_loop else (z, jnp.zeros((h, A), jnp.float32))

    def act(params, policy, obs, t, carry, key):
        merged = merge_policy(params, policy)
        pick = (t % h) == 0
        z = jnp.where(pick, gaussian_sample(key, model.prior(merged, obs)), carry[0])
        if closed_loop:
            return jnp.clip(model.decode(merged, obs, z), -1.0, 1.0), (z,)
        plan = jnp.where(pick, model.decode(merged, obs, z), carry[1])  # (h, A)
        return jnp.clip(plan[t % h], -1.0, 1.0), (z, plan)

    def online_agent(sample_steps=None):  # SPiRL-c: skill level over its prior and decoder
        return make_skill_agent(make_spirl_skill_model(config))

    return Method(name=name or method_name(closed_loop, finetune_decoder), config=config,
                  horizon=h, init=model.init, pretrain_loss=model.loss,
                  init_policy=init_policy, fewshot_loss=fewshot_loss,
                  init_carry=init_carry, act=act, fewshot_lr=fewshot_lr,
                  # the "*" variants pretrain exactly as the plain ones (registry names)
                  pretrain_name="spirl-c" if closed_loop else "spirl",
                  # SPiRL-c alone: the skill agent's actor is the policy {"pi"}
                  online_agent=online_agent if closed_loop and not finetune_decoder else None)


__all__ = ["ENCODER_INPUTS", "SPiRL", "SPiRLConfig", "make_spirl", "make_spirl_method",
           "make_spirl_skill_model", "merge_policy", "method_name"]

