"""BC (the paper's baseline "BC") as a :class:`duskill_mjx.method.Method`.

A flat policy (horizon 1) pretrained by supervised behaviour cloning on the source
datasets and fine-tuned as a whole on the few-shot set (paper, appendix "BC": "We pretrain
BC model with the expert datasets from source domains, and fine-tune it with few-shot
datasets"). The policy is a tanh-squashed Gaussian, pi(a | s) = tanh(N(mu(s), sigma(s))),
trained by maximum likelihood; acting takes its mode tanh(mu(s)). So the same network and
parameters are the actor of BC+SAC (:func:`duskill_mjx.agent.tanh_gaussian_actor`,
:func:`bc_actor`): the SAC actor is initialized with the pretrained BC model, as the
paper's BC+SAC (``online_agent``: the action level).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from duskill_mjx.agent import make_action_agent, tanh_gaussian_actor, tanh_gaussian_log_prob
from duskill_mjx.config import is_number, is_positive_int
from duskill_mjx.method import Method
from duskill_mjx.nets import GaussianMLP


@dataclasses.dataclass(frozen=True)
class BCConfig:
    """BC hyperparameters ("paper" = the appendix's BC table).

    Raises (from ``__post_init__``): ValueError naming the field for a non-positive size,
    step count or rate, horizon != 1, log_std_min >= log_std_max, or action_clip outside
    (0, 1).
    """

    lr: float = 1e-4  # paper: learning rate 1e-4 (Adam: ours)
    batch_size: int = 128  # paper: batch size 128
    num_steps: int = 100_000  # paper: timestep 1e5 (gradient steps)
    horizon: int = 1  # a flat policy: one (s_t, a_t) pair per training window
    hidden: int = 128  # paper: actor "5 layers of 128 size MLP"
    depth: int = 5  # paper: 5 layers; ours: 5 hidden Dense layers + a linear output
    obs_size: int = 80  # ours: envs.OBS_SIZE
    action_size: int = 4  # ours: envs.ACTION_SIZE
    log_std_min: float = -5.0  # ours: keeps the likelihood's gradients bounded
    log_std_max: float = 2.0  # ours
    action_clip: float = 0.999  # ours: expert actions saturate at +-1, where atanh is
    #   infinite; the likelihood is taken at the action clipped to this

    def __post_init__(self):
        def fail(name, why):
            raise ValueError(f"BCConfig.{name} {why}, got {getattr(self, name)!r}")

        for name in ("batch_size", "num_steps", "hidden", "depth", "obs_size", "action_size"):
            v = getattr(self, name)
            if not is_positive_int(v):
                fail(name, "must be an int >= 1")
        if self.horizon != 1:
            fail("horizon", "must be 1 (BC is a flat policy)")
        if not is_number(self.lr) or self.lr <= 0:
            fail("lr", "must be a finite number > 0")
        for name in ("log_std_min", "log_std_max"):
            if not is_number(getattr(self, name)):
                fail(name, "must be a finite number")
        if not self.log_std_min < self.log_std_max:
            fail("log_std_min", f"must be < log_std_max={self.log_std_max!r}")
        if not is_number(self.action_clip) or not 0.0 < self.action_clip < 1.0:
            fail("action_clip", "must be in (0, 1)")


def bc_actor(config: BCConfig = BCConfig()) -> GaussianMLP:
    """The BC policy's module, (..., S) -> Gaussian over pre-tanh actions (..., A); its
    params are BC's ``policy`` and the BC+SAC actor."""
    return tanh_gaussian_actor(config.action_size, config.hidden, config.depth,
                               config.log_std_min, config.log_std_max)


def make_bc_method(config: BCConfig = BCConfig(), *, name: str = "BC") -> Method:
    """BC's Method: params = {"policy": actor params}; policy = those params.

    Losses (pretraining on the source windows and few-shot fine-tuning alike): the mean
    negative log-likelihood -log pi(a_t | s_t) of the window's actions (B, 1, A); metrics
    add ``mse`` of the mode tanh(mu) against the actions.
    """
    actor = bc_actor(config)

    def init(key):
        return {"policy": actor.init(key, jnp.zeros((1, config.obs_size)))["params"]}

    def _loss(policy, window):
        obs, actions = window.obs[:, 0], window.actions[:, 0]  # (B, S), (B, A)
        dist = actor.apply({"params": policy}, obs)
        nll = -jnp.mean(tanh_gaussian_log_prob(dist, actions, config.action_clip))
        mse = jnp.mean(jnp.sum((jnp.tanh(dist.mean) - actions) ** 2, axis=-1))
        return nll, {"loss": nll, "nll": nll, "mse": mse,
                     "std": jnp.mean(jnp.exp(dist.log_std))}

    def pretrain_loss(params, window, key):
        return _loss(params["policy"], window)

    def init_policy(params, demos=None, source=None):
        return params["policy"]

    def fewshot_loss(policy, params, window, key):
        return _loss(policy, window)

    def init_carry():
        return jnp.zeros((), jnp.int32)

    def act(params, policy, obs, t, carry, key):
        return jnp.tanh(actor.apply({"params": policy}, obs[None]).mean[0]), carry

    def online_agent(sample_steps=None):  # BC+SAC: the action level, BC's policy the actor
        return make_action_agent(actor, config.action_size)

    return Method(name=name, config=config, horizon=1, init=init, pretrain_loss=pretrain_loss,
                  init_policy=init_policy, fewshot_loss=fewshot_loss, init_carry=init_carry,
                  act=act, online_agent=online_agent)


__all__ = ["BCConfig", "bc_actor", "make_bc_method"]
