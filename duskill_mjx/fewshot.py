"""Few-shot imitation: fine-tune the high-level policy through the guided decoder,
frozen as in the paper (or, for the diagnostic DuSkill*, fine-tuned too).

The policy pi(z_rho, z_sigma | s_t) = pi_rho(z_rho | s_t) pi_sigma(z_sigma | z_rho) has
the priors' architecture and starts from their parameters (paper, "Downstream Policy
Learning"). Its loss is L_rec of the paper: the guided decoder's noise-prediction error
on the target's actions, with (z_rho, z_sigma) drawn from the policy at the window's
first state (reparameterized, so the gradient reaches the policy). The skill model's
parameters are an argument that is never updated and sits behind ``stop_gradient``.
With ``finetune_decoder`` (DuSkill*, ours, not a paper column) the policy also holds a
copy of the decoder's two noise networks (``DECODER_NAMES``), overlaid on the skill
parameters wherever the policy acts or is scored, and trained by the same loss.

:func:`make_fewshot_trainer` is the shared driver: it fine-tunes any Method's policy on
its few-shot set, many runs in one jitted program.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from duskill_mjx import diffusion
from duskill_mjx.config import DuSkillConfig, is_positive_int
from duskill_mjx.data import DatasetStack
from duskill_mjx.duskill import DuSkill, make_duskill
from duskill_mjx.method import Method, make_adam_update

Params = Any
# The guided decoder's parameters (duskill.MODULE_NAMES' noise networks): what
# ``finetune_decoder`` adds to the policy.
DECODER_NAMES = ("eps_rho", "eps_sigma")


class FewShot(NamedTuple):
    """Pure functions of few-shot imitation (see :func:`make_fewshot`)."""

    init_policy: Any
    init_opt_state: Any
    act_latents: Any
    loss: Any
    update: Any
    merge: Any


def make_fewshot(config: DuSkillConfig, model: Optional[DuSkill] = None,
                 lr: Optional[float] = None, *, finetune_decoder: bool = False) -> FewShot:
    """Few-shot imitation for a pretrained DuSkill.

    Returns a FewShot of:
      init_policy(skill_params) -> policy_params: {"pi_rho", "pi_sigma"} copied from the
        priors; with ``finetune_decoder`` also {"eps_rho", "eps_sigma"} copied from the
        decoder.
      init_opt_state(policy_params) -> Adam(lr, default config.lr) state.
      act_latents(policy_params, skill_params, s_t (B, S), key) -> (z_rho (B, Zr),
        z_sigma (B, Zs)): the policy's skill choice.
      loss(policy_params, skill_params, window, key) -> (L_rec, metrics).
      update(policy_params, opt_state, skill_params, window, key) ->
        (policy_params, opt_state, metrics). skill_params is read, never changed.
      merge(policy_params, skill_params) -> the skill params the policy acts with:
        ``skill_params`` behind stop_gradient, its priors replaced by the policy's and,
        with ``finetune_decoder``, its noise networks by the policy's (decode with these).

    Raises:
      ValueError: ``finetune_decoder`` not a bool.
    """
    if not isinstance(finetune_decoder, bool):
        raise ValueError(f"make_fewshot: finetune_decoder must be a bool, got "
                         f"{finetune_decoder!r}")
    model = make_duskill(config) if model is None else model

    def init_policy(skill_params: Params) -> Params:
        policy = {"pi_rho": skill_params["prior_rho"], "pi_sigma": skill_params["prior_sigma"]}
        if finetune_decoder:
            policy.update({n: skill_params[n] for n in DECODER_NAMES})
        return policy

    def _as_prior(policy_params, skill_params):
        frozen = jax.lax.stop_gradient(skill_params)
        merged = {**frozen, "prior_rho": policy_params["pi_rho"],
                  "prior_sigma": policy_params["pi_sigma"]}
        if finetune_decoder:
            merged.update({n: policy_params[n] for n in DECODER_NAMES})
        return merged

    def act_latents(policy_params, skill_params, s_t, key):
        z = model.prior(_as_prior(policy_params, skill_params), s_t, key)
        return z.z_rho, z.z_sigma

    def loss(policy_params, skill_params, window, key):
        k_pi, k_rec = jax.random.split(key)
        params = _as_prior(policy_params, skill_params)
        obs, actions = window.obs, window.actions  # (B, h, S), (B, h, A)
        z = model.prior(params, obs[..., 0, :], k_pi)
        steps = obs.shape[:-1]
        z_rho = jnp.broadcast_to(z.z_rho[..., None, :], steps + z.z_rho.shape[-1:])
        z_sigma = jnp.broadcast_to(z.z_sigma[..., None, :], steps + z.z_sigma.shape[-1:])

        def eps_fn(x_k, k):
            return model.eps(params, x_k, k, obs, z_rho, z_sigma)[0]

        err = diffusion.noise_prediction_loss(eps_fn, model.schedule, actions, k_rec)  # (B, h)
        rec = jnp.mean(jnp.sum(err, axis=-1))
        return rec, {"rec": rec, "pi_rho_std": jnp.mean(jnp.exp(z.p_rho.log_std))}

    init_opt_state, update = make_adam_update(loss, config.lr if lr is None else lr)
    return FewShot(init_policy, init_opt_state, act_latents, loss, update, _as_prior)


@dataclasses.dataclass(frozen=True)
class FewShotConfig:
    """Schedule of few-shot fine-tuning (shared by every method).

    The paper gives no few-shot schedule; ours: 2,000 Adam steps of the pretraining batch
    size (128 windows) on the target's 3 demonstrations (about 3-9k windows), i.e. some
    30-90 passes over them.
    """

    steps: int = 2000  # ours (see above)
    batch_size: int = 128  # paper: batch size 128 (pretraining's; used here too)
    lr: Optional[float] = None  # None: the method's fewshot_lr, else its pretraining lr

    def __post_init__(self):
        for name in ("steps", "batch_size"):
            v = getattr(self, name)
            if not is_positive_int(v):
                raise ValueError(f"FewShotConfig.{name} must be an int >= 1, got {v!r}")
        if self.lr is not None and not self.lr > 0:
            raise ValueError(f"FewShotConfig.lr must be > 0 or None, got {self.lr!r}")


def _check_horizon(method: Method, demos: DatasetStack) -> None:
    if demos.horizon != method.horizon:
        raise ValueError(f"few-shot sets were stacked for horizon {demos.horizon}, "
                         f"{method.name} needs {method.horizon}")


def make_fewshot_fit(method: Method, demos: DatasetStack,
                     config: FewShotConfig = FewShotConfig(),
                     regularizer: Optional[Callable[..., jax.Array]] = None):
    """Few-shot fine-tuning of one run, pure (vmap it for many; the online warm-up uses it).

    Returns ``fit(params, policy, demo_index, key, weight=0.0) -> (policy, trace)``:
    ``config.steps`` Adam steps of ``method.fewshot_loss`` on windows of few-shot set
    ``demo_index`` of ``demos``, ``params`` read behind ``stop_gradient``; ``trace`` holds
    the loss metrics of every step, leaves (steps,). With ``regularizer(policy, params,
    s_t (B, S), key) -> (B,)`` (the online warm-up's: the policy's KL to the prior at the
    windows' first states), the loss adds ``weight`` (a () float, may be traced) times its
    mean, and the trace holds that mean as "cost"; the fewshot loss's own key is the same
    either way, so weight 0 fits exactly as no regularizer does.
    """
    _check_horizon(method, demos)

    def loss(policy, params, weight, window, key):
        rec, metrics = method.fewshot_loss(policy, params, window, key)
        if regularizer is None:
            return rec, metrics
        cost = jnp.mean(regularizer(policy, params, window.obs[..., 0, :],
                                    jax.random.fold_in(key, 1)))
        return rec + weight * cost, {**metrics, "rec": rec, "cost": cost}

    init_opt, update = make_adam_update(loss, config.lr or method.fewshot_lr or method.config.lr)

    def fit(params, policy, demo_index, key, weight=0.0):
        params = jax.lax.stop_gradient(params)
        weight = jnp.asarray(weight, jnp.float32)  # (the gradient is the policy's alone)

        def body(carry, _):
            policy, opt_state, key = carry
            key, k_batch, k_loss = jax.random.split(key, 3)
            window = demos.sample(demo_index, k_batch, config.batch_size)
            policy, opt_state, metrics = update(policy, opt_state, params, weight, window,
                                                k_loss)
            return (policy, opt_state, key), metrics

        (policy, _, _), trace = jax.lax.scan(body, (policy, init_opt(policy), key), None,
                                             length=config.steps)
        return policy, trace

    return fit


def make_fewshot_trainer(method: Method, demos: DatasetStack,
                         config: FewShotConfig = FewShotConfig()):
    """Few-shot fine-tuning of R runs in one jitted program.

    Returns ``train(params, policy, demo_index, keys) -> (policy, metrics)``:
      params: the method's pretrained parameters, leading axis R (read, never changed).
      policy: the runs' initial policies (``method.init_policy``), leading axis R.
      demo_index: (R,) int32, each run's few-shot set in ``demos``.
      keys: (R, 2) PRNG keys.
      policy out: fine-tuned, leading axis R; metrics: the loss's metrics averaged over
        the first and the last 10% of the steps, as ``first_<name>`` / ``last_<name>``.
    """
    _check_horizon(method, demos)  # here too: before the first call traces
    tenth = max(config.steps // 10, 1)

    # The few-shot sets go in as an argument, not a closure, so that they are not baked
    # into the program as constants.
    @jax.jit
    def train_all(demos, params, policy, demo_index, keys):
        fit = make_fewshot_fit(method, demos, config)

        def train_one(params, policy, demo_index, key):
            policy, trace = fit(params, policy, demo_index, key)
            out = {}
            for name, m in trace.items():
                out[f"first_{name}"] = jnp.mean(m[:tenth])
                out[f"last_{name}"] = jnp.mean(m[-tenth:])
            return policy, out

        return jax.vmap(train_one)(params, policy, demo_index, keys)

    return functools.partial(train_all, demos)


def init_policies(method: Method, params, pretrain_run, demos, sources):
    """Every few-shot run's initial policy, stacked: leaves (R, ...).

    Args:
      params: pretrained parameters, leading axis = pretraining run.
      pretrain_run: (R,) ints, each few-shot run's pretraining run.
      demos / sources: length-R sequences of DeviceDatasets (or None) given to
        ``method.init_policy``. Runs are initialized one at a time (a policy may hold a
        retrieval bank built from a large dataset), then stacked.
    """
    init_policy = jax.jit(method.init_policy)
    one = [init_policy(jax.tree.map(lambda x: x[int(r)], params), d, s)
           for r, d, s in zip(pretrain_run, demos, sources)]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *one)
