"""The one interface every few-shot method implements (DuSkill, its baselines, ablations).

A :class:`Method` is a bundle of pure, jittable functions. The shared drivers use nothing
else: :mod:`train.pretrain` (offline pretraining on a level's source datasets),
:mod:`duskill_mjx.fewshot` (``make_fewshot_trainer``: fine-tuning on a target's few-shot
set), :mod:`duskill_mjx.evaluate` (``make_method_evaluator``: MJX rollouts) and
:mod:`duskill_mjx.online` (``make_train``: online SAC from the few-shot policy, through
``online_agent``). So a method differs from another only in its own file, where the paper
says it differs.

Three parameter sets flow through a method:

* ``params``: everything pretraining learns (encoders, priors, decoders, ...).
* ``policy``: what few-shot imitation fine-tunes, built by
  ``init_policy(params, demos, source)``
  (DuSkill: the high-level policy, started from the priors; the "*" baselines: the
  policy and their decoder). The pretrained ``params`` are read, never changed, by the
  few-shot step.
* ``carry``: a lane's controller memory during an episode (the current skill latent,
  the step within the skill, ...), built by ``init_carry()``.

Shapes: S = observation size (80), A = action size (4), h = ``horizon``.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from duskill_mjx.agent import Agent

Params = Any
Metrics = dict


class Method(NamedTuple):
    """Pure functions of one method (see the module docstring).

    Attributes:
      name: the method's table name, e.g. "DuSkill", "SPiRL-c*".
      config: the method's frozen config dataclass (saved with checkpoints; must have
        ``batch_size``, ``lr``, ``num_steps`` and ``horizon`` fields).
      horizon: h, env steps per skill (1 for flat policies such as BC). Training windows
        have h steps.
      init(key) -> params.
      pretrain_loss(params, window: data.Window, key) -> (scalar loss, metrics dict of
        scalars). Window arrays are (B, h, ...), plus ``next_obs`` (B, S) = s_{t+h}.
      init_policy(params, demos, source) -> policy. ``demos`` is the few-shot set and
        ``source`` the pretraining set (data.DeviceDataset or None each): FIST* keeps a
        retrieval bank from ``source``; most methods ignore both. Keep what a policy
        stores small (<= ~20k states): evaluation copies params and policy per lane.
        Gradients of the few-shot loss are taken with respect to the whole policy, so
        non-trainable arrays in it (a bank) get zero updates.
      fewshot_loss(policy, params, window, key) -> (scalar loss, metrics). Gradients are
        taken with respect to ``policy`` only.
      init_carry() -> carry: per-lane controller memory at an episode's start (a pytree of
        fixed-shape arrays).
      act(params, policy, obs (S,), t () int32 env steps since reset, carry, key) ->
        (action (A,) in [-1, 1], carry). One lane, one env step; the evaluator vmaps it.
      fewshot_lr: Adam learning rate of the few-shot step (None: ``config.lr``).
      pretrain_name: methods with the same ``pretrain_name`` (and an equal config) pretrain
        the same program, differing only after it (SPiRL-c and SPiRL-c*, whose "*" only
        fine-tunes the decoder too): a table run pretrains a cell once for all of them.
        None: the method's own registry name.
      online_agent(sample_steps=None) -> duskill_mjx.agent.Agent: the SAC agent that
        trains this method's few-shot policy online (Table 2); its actor params have
        ``init_policy``'s layout and its frozen model is ``params``. ``sample_steps``: the
        steps of a diffusion decoder's sampler in the online loop (None: the config's;
        methods without one ignore it). The agent's ``name`` is the level it acts at
        ("action" or "skill"). None: the method has no online variant.
    """

    name: str
    config: Any
    horizon: int
    init: Callable[[jax.Array], Params]
    pretrain_loss: Callable[..., Tuple[jax.Array, Metrics]]
    init_policy: Callable[..., Params]
    fewshot_loss: Callable[..., Tuple[jax.Array, Metrics]]
    init_carry: Callable[[], Any]
    act: Callable[..., Tuple[jax.Array, Any]]
    fewshot_lr: Optional[float] = None
    pretrain_name: Optional[str] = None
    online_agent: Optional[Callable[..., Agent]] = None


def make_adam_update(loss_fn: Callable[..., Tuple[jax.Array, Metrics]], lr: float, *,
                     grad_norm: bool = False):
    """One Adam(lr) step on ``loss_fn(params, *args) -> (loss, metrics)``: the optimiser step
    every training loop of the project shares (pretraining, few-shot, warm-up).

    Returns:
      (init_opt_state(params) -> opt_state,
       update(params, opt_state, *args) -> (params, opt_state, metrics)): pure, jittable and
      vmappable. The metrics are ``loss_fn``'s, with the loss under "loss" where they have
      none, and with ``grad_norm`` also the gradient's global norm.
    """
    # Adam on one flat vector: the same arithmetic as per leaf, but a few fused kernels
    # instead of several per parameter array, which dominate these small models' steps.
    tx = optax.flatten(optax.adam(lr))

    def update(params, opt_state, *args):
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, *args)
        metrics = {"loss": loss, **metrics}
        updates, opt_state = tx.update(grads, opt_state, params)
        if grad_norm:
            metrics = {**metrics, "grad_norm": jnp.linalg.norm(ravel_pytree(grads)[0])}
        return optax.apply_updates(params, updates), opt_state, metrics

    return tx.init, update


__all__ = ["Method", "Params", "make_adam_update"]
