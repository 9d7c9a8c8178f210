"""The online trainer's data: what differs between runs (:class:`RunInputs`), the training
envs (:class:`Lanes`), a run's whole state (:class:`OnlineState`), the trainer's bundle of
pure functions (:class:`OnlineTrainer`), and the log rows a run's chunk calls make
(:func:`chunk_rows`). The functions themselves are :func:`duskill_mjx.online.make_train`'s.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
from flax import struct

from duskill_mjx import replay as replay_lib
from duskill_mjx.agent import Agent
from duskill_mjx.data import DatasetStack
from duskill_mjx.online_config import OnlineConfig, Schedule
from duskill_mjx.sac import SAC, SACState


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
      frozen: what the agent reads as ``frozen`` (``agent.bind`` of RunInputs.params: the
        pretrained model, and at the skill level the run's latent bound).
      env_params: the target configuration.
      snapshots: the policies the last call evaluates, every leaf (G, ...): slot j < P =
        num_chunks + 1, the actor at the start of chunk call j, i.e. the policy after j
        chunks (the last call's own start is slot P - 1); slot P, the policy before the
        warm-up (the method's ``init_policy``: a copy of the priors, or the pretrained BC
        policy), so that a run also measures where its regularizer pulls it back to.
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
    frozen: Any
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
    sac: SAC
    n_window: int  # the most decisions a critic target sums (the runs' n_step at most)
    init: Callable[..., Any]
    run_chunk: Callable[..., Any]
    run_chunks: Callable[..., Any]
    train: Callable[..., Any]
    evaluate: Callable[..., Any]
    branch_returns: Callable[..., Any]
    # () -> the warm-up DatasetStack given to make_train (or None); a function, not the
    # stack, so that the trainer stays hashable (compiled_programs caches per trainer).
    demos: Callable[[], Optional[DatasetStack]]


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


__all__ = ["RunInputs", "Lanes", "OnlineState", "OnlineTrainer", "EVAL_KEYS", "EVAL_OUTPUTS", "START_KEYS", "chunk_rows", "EPISODE_KEYS"]
