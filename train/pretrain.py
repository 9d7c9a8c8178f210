"""Pretraining of DuSkill inside jit: chunks of ``lax.scan``, N seeds under ``vmap``.

``make_pretrain(model_config, dataset, config)`` returns ``(init, run_chunk)``:
``init(keys (S, 2)) -> TrainingState`` and ``run_chunk(state) -> (state, metrics)``,
which advances every seed by ``config.chunk`` update steps without leaving the device.
:func:`pretrain` drives the chunks from the host, logging and checkpointing (orbax) at
chunk edges only; a run stopped part way resumes from its latest checkpoint and ends
with the same parameters as one never stopped (same device and program).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import DeviceDataset, make_window_sampler
from duskill_mjx.duskill import make_duskill, make_update


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Host-side schedule of a pretraining run (the model's settings are DuSkillConfig)."""

    steps: Optional[int] = None  # None: DuSkillConfig.num_steps (the paper's 1e5)
    chunk: int = 1000  # update steps per jitted lax.scan; logs/checkpoints at its edges
    seeds: int = 1  # seeds trained side by side under vmap
    seed: int = 0  # first seed; the run trains seed, seed + 1, ...
    checkpoint_dir: Optional[str] = None  # None: no checkpoints
    checkpoint_every: int = 1  # chunks between checkpoints
    max_to_keep: int = 2

    def __post_init__(self):
        for name in ("chunk", "seeds", "checkpoint_every", "max_to_keep"):
            if getattr(self, name) < 1:
                raise ValueError(f"PretrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"PretrainConfig.steps must be >= 1, got {self.steps}")


@struct.dataclass
class TrainingState:
    """Everything a run carries; leading axis = seed.

    Attributes:
      params: model parameters, (S, ...) per leaf.
      opt_state: optax state, (S, ...) per leaf.
      step: (S,) int32, update steps done.
      key: (S, 2) uint32, the PRNG key the next step splits.
    """

    params: Any
    opt_state: Any
    step: jax.Array
    key: jax.Array


def make_pretrain(model_config: DuSkillConfig, dataset: DeviceDataset,
                  config: PretrainConfig = PretrainConfig()):
    """Pure ``init(keys)`` and ``run_chunk(state)`` for ``config.seeds`` seeds (see module doc)."""
    model = make_duskill(model_config)
    init_opt, update = make_update(model_config)
    sample = make_window_sampler(dataset, model_config.horizon, model_config.batch_size)

    def init_one(key):
        k_init, k_run = jax.random.split(key)
        params = model.init(k_init)
        return TrainingState(params=params, opt_state=init_opt(params),
                             step=jnp.int32(0), key=k_run)

    def chunk_one(state: TrainingState):
        def body(s: TrainingState, _):
            key, k_batch, k_loss = jax.random.split(s.key, 3)
            params, opt_state, metrics = update(s.params, s.opt_state, sample(k_batch), k_loss)
            return TrainingState(params, opt_state, s.step + 1, key), metrics

        state, metrics = jax.lax.scan(body, state, None, length=config.chunk)
        return state, jax.tree.map(jnp.mean, metrics)

    init = jax.jit(jax.vmap(init_one))
    run_chunk = jax.jit(jax.vmap(chunk_one), donate_argnums=0)
    return init, run_chunk


def _manager(directory: str, config: PretrainConfig):
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(
        os.path.abspath(directory),
        options=ocp.CheckpointManagerOptions(max_to_keep=config.max_to_keep, create=True))


def pretrain(model_config: DuSkillConfig, dataset: DeviceDataset,
             config: PretrainConfig = PretrainConfig(), *,
             log: Callable[[str], None] = print,
             stop_after_chunks: Optional[int] = None) -> tuple[TrainingState, list[dict]]:
    """Trains ``config.seeds`` seeds for ``steps`` update steps; returns state and logs.

    With ``checkpoint_dir`` set, the state, the step and both configs are saved every
    ``checkpoint_every`` chunks, and an existing checkpoint there is resumed (its
    configs must match this run's, but for ``steps``: a finished run can be extended). ``stop_after_chunks`` ends the call early, as a kill
    would (for tests of resuming).
    """
    import orbax.checkpoint as ocp

    steps = config.steps or model_config.num_steps
    if steps % config.chunk:
        raise ValueError(f"steps {steps} is not a multiple of PretrainConfig.chunk {config.chunk}")
    init, run_chunk = make_pretrain(model_config, dataset, config)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(config.seed, config.seed + config.seeds))
    state = init(keys)
    # The run's identity: everything but the number of steps, so a finished run can be
    # extended (no schedule depends on the total).
    schedule = {k: v for k, v in dataclasses.asdict(config).items() if k != "steps"}
    meta = {"model": dataclasses.asdict(model_config), "pretrain": schedule, "steps": steps}
    manager = _manager(config.checkpoint_dir, config) if config.checkpoint_dir else None
    if manager is not None and manager.latest_step() is not None:
        latest = manager.latest_step()
        restored = manager.restore(latest, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(state), meta=ocp.args.JsonRestore()))
        saved = restored.meta
        for part in ("model", "pretrain"):
            if json.dumps(saved[part], sort_keys=True, default=str) != json.dumps(
                    json.loads(json.dumps(meta[part], default=str)), sort_keys=True):
                raise ValueError(f"checkpoint in {config.checkpoint_dir} was made with another "
                                 f"{part} config; use a new checkpoint_dir")
        state = restored.state
        log(f"resumed from step {latest} in {config.checkpoint_dir}")
    logs: list[dict] = []
    chunks_done = 0
    t0 = time.perf_counter()
    while int(np.asarray(state.step)[0]) < steps:
        state, metrics = run_chunk(state)
        step = int(np.asarray(state.step)[0])
        row = {"step": step, "wall_s": time.perf_counter() - t0,
               **{k: np.asarray(v).tolist() for k, v in metrics.items()}}
        logs.append(row)
        log(" ".join([f"step {step:>7d}"] + [f"{k} {np.mean(v):.4f}" for k, v in metrics.items()]))
        chunks_done += 1
        if manager is not None and (chunks_done % config.checkpoint_every == 0 or step >= steps):
            manager.save(step, args=ocp.args.Composite(
                state=ocp.args.StandardSave(state),
                meta=ocp.args.JsonSave(json.loads(json.dumps(meta, default=str)))))
        if stop_after_chunks is not None and chunks_done >= stop_after_chunks:
            break
    if manager is not None:
        manager.wait_until_finished()
        manager.close()
    return state, logs
