"""Few-shot imitation of any :class:`duskill_mjx.method.Method`: its policy fine-tuned on
a target's few-shot set with its ``fewshot_loss``, the pretrained parameters read behind
``stop_gradient`` and never changed.

:func:`make_fewshot_fit` fine-tunes one run (the online warm-up uses it);
:func:`make_fewshot_trainer` many runs in one jitted program (Tables 1 and 3, the
few-shot curve); :func:`init_policies` builds the runs' initial policies.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Optional

import jax
import jax.numpy as jnp

from duskill_mjx.config import is_positive_int
from duskill_mjx.data import DatasetStack
from duskill_mjx.method import Method, make_adam_update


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
                     config: FewShotConfig = FewShotConfig(), *,
                     probe: Optional[Callable] = None, every: int = 0):
    """Few-shot fine-tuning of one run, pure (vmap it for many; the online warm-up uses it).

    Returns ``fit(params, policy, demo_index, key) -> (policy, trace)``: ``config.steps``
    Adam steps of ``method.fewshot_loss`` on windows of few-shot set ``demo_index`` of
    ``demos``, ``params`` read behind ``stop_gradient``; ``trace`` holds the loss metrics
    of every step ("loss" among them), leaves (steps,). With ``probe(policy, params) ->
    pytree``, ``trace["probe"]`` also holds its value after every ``every`` steps (leaves
    (steps // every, ...); ``every`` must divide the steps).

    Raises:
      ValueError: a probe whose ``every`` is not a divisor of the steps.
    """
    _check_horizon(method, demos)
    if probe is not None and (not is_positive_int(every) or config.steps % every):
        raise ValueError(f"make_fewshot_fit: every={every!r} must be an int >= 1 dividing "
                         f"the {config.steps} steps")
    init_opt, update = make_adam_update(method.fewshot_loss,
                                        config.lr or method.fewshot_lr or method.config.lr)

    def fit(params, policy, demo_index, key):
        params = jax.lax.stop_gradient(params)

        def body(carry, _):
            policy, opt_state, key = carry
            key, k_batch, k_loss = jax.random.split(key, 3)
            window = demos.sample(demo_index, k_batch, config.batch_size)
            policy, opt_state, metrics = update(policy, opt_state, params, window, k_loss)
            return (policy, opt_state, key), metrics

        carry = (policy, init_opt(policy), key)
        if probe is None:
            (policy, _, _), trace = jax.lax.scan(body, carry, None, length=config.steps)
            return policy, trace

        def segment(carry, _):
            carry, metrics = jax.lax.scan(body, carry, None, length=every)
            return carry, (metrics, probe(carry[0], params))

        (policy, _, _), (trace, probed) = jax.lax.scan(segment, carry, None,
                                                       length=config.steps // every)
        trace = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), trace)
        return policy, {**trace, "probe": probed}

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


__all__ = ["FewShotConfig", "init_policies", "make_fewshot_fit", "make_fewshot_trainer"]
