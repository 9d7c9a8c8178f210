"""Pretraining of any Method inside jit: chunks of ``lax.scan``, runs under ``vmap``.

A *run* is one (dataset, seed) pair. ``make_pretrain(method, data, config)`` returns
``(init, run_chunk)``: ``init(keys (R, 2), data_index (R,)) -> TrainingState`` and
``run_chunk(state) -> (state, metrics)``, which advances every run by ``config.chunk``
Adam steps on ``method.pretrain_loss`` without leaving the device. ``data`` is one
DeviceDataset or a :class:`~duskill_mjx.data.DatasetStack` of several (Table 1 trains
every (domain, level) cell's runs in one program).
:func:`pretrain` drives the chunks from the host, logging and checkpointing (orbax) at
chunk edges only; a run stopped part way resumes from its latest checkpoint and ends
with the same parameters as one never stopped (same device and program).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import struct

from duskill_base.files import jsonable
from duskill_base.lanes import as_fresh, lane_mesh, shard_leading
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import DatasetStack, stack_datasets
from duskill_mjx.method import Method, make_adam_update
from duskill_mjx.methods import make_method


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Host-side schedule of a pretraining run (the model's settings are DuSkillConfig)."""

    steps: Optional[int] = None  # None: DuSkillConfig.num_steps (the paper's 1e5)
    chunk: int = 1000  # update steps per jitted lax.scan; logs/checkpoints at its edges
    seeds: int = 1  # seeds per dataset, trained side by side under vmap
    seed: int = 0  # first seed; runs train seed, seed + 1, ... (the same seeds per dataset)
    checkpoint_dir: Optional[str] = None  # None: no checkpoints
    checkpoint_every: int = 1  # chunks between checkpoints (the latest 2 are kept)
    # Update steps per iteration of the chunk's scan. Unrolling shares the loop's per-
    # iteration overhead, but on an H200 4 takes 57.5 s per 1e5 steps against 57.95 s for 1,
    # at twice the compile time (``benchmarks/pretrain.py --unroll 1 4``); so 1.
    unroll: int = 1

    def __post_init__(self):
        for name in ("chunk", "seeds", "checkpoint_every", "unroll"):
            if getattr(self, name) < 1:
                raise ValueError(f"PretrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"PretrainConfig.steps must be >= 1, got {self.steps}")


# PretrainConfig fields that a run's parameters do not depend on: left out of the identity
# that a resumed checkpoint must match.
_NOT_IDENTITY = ("steps", "checkpoint_dir", "checkpoint_every")


def _schedule_identity(fields: dict) -> dict:
    """PretrainConfig's fields (as a dict) less those of ``_NOT_IDENTITY``."""
    return {k: v for k, v in fields.items() if k not in _NOT_IDENTITY}


@struct.dataclass
class TrainingState:
    """Everything the runs carry; leading axis = run (R = datasets x seeds).

    Attributes:
      params: model parameters, (R, ...) per leaf.
      opt_state: optax state, (R, ...) per leaf.
      step: (R,) int32, update steps done.
      key: (R, 2) uint32, the PRNG key the next step splits.
      data_index: (R,) int32, the dataset of the stack each run trains on.
    """

    params: Any
    opt_state: Any
    step: jax.Array
    key: jax.Array
    data_index: jax.Array


def as_method(model) -> Method:
    """A Method as given, or DuSkill's Method for a DuSkillConfig."""
    if isinstance(model, Method):
        return model
    if isinstance(model, DuSkillConfig):
        return make_method("duskill", model)
    raise TypeError(f"expected a Method or a DuSkillConfig, got {type(model).__name__}")


def as_stack(data, horizon: int) -> DatasetStack:
    """A DatasetStack of one DeviceDataset, or the stack as given (its horizon checked)."""
    if isinstance(data, DatasetStack):
        if data.horizon != horizon:
            raise ValueError(f"dataset stack was built for horizon {data.horizon}, the method "
                             f"needs {horizon}")
        return data
    return stack_datasets([data], horizon)


def make_pretrain(method, data, config: PretrainConfig = PretrainConfig()):
    """Pure ``init(keys, data_index)`` and ``run_chunk(state)`` (see the module doc).

    ``method``: a Method (or a DuSkillConfig for DuSkill); ``data``: a DeviceDataset or a
    DatasetStack. ``run_chunk`` donates its input state.
    """
    method = as_method(method)
    stack = as_stack(data, method.horizon)
    cfg = method.config
    _, update = make_adam_update(method.pretrain_loss, cfg.lr, grad_norm=True)

    def chunk_one(stack: DatasetStack, state: TrainingState):
        def step(s: TrainingState):
            key, k_batch, k_loss = jax.random.split(s.key, 3)
            window = stack.sample(s.data_index, k_batch, cfg.batch_size)
            params, opt_state, metrics = update(s.params, s.opt_state, window, k_loss)
            return TrainingState(params, opt_state, s.step + 1, key, s.data_index), metrics

        # The chunk's mean metrics as a running sum in the carry (no per-step outputs).
        def summed(carry, _):
            s, total = carry
            s, metrics = step(s)
            return (s, jax.tree.map(jnp.add, total, metrics)), None

        shapes = jax.eval_shape(lambda s: step(s)[1], state)
        zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
        (state, total), _ = jax.lax.scan(summed, (state, zeros), None, length=config.chunk,
                                        unroll=config.unroll)
        return state, jax.tree.map(lambda x: x / config.chunk, total)

    init = jax.jit(jax.vmap(lambda key, data_index: _init_state(method, key, data_index)))
    # The datasets go in as an argument: arrays a jitted function closes over are baked
    # into its program as constants (hundreds of MB for a domain's training sets), which
    # costs compile time and memory.
    chunk = jax.jit(jax.vmap(chunk_one, in_axes=(None, 0)), donate_argnums=1)
    return init, functools.partial(chunk, stack)


def _init_state(method: Method, key: jax.Array, data_index) -> TrainingState:
    """One run's state before its first step (also the structure checkpoints restore into)."""
    k_init, k_run = jax.random.split(key)
    params = method.init(k_init)
    init_opt, _ = make_adam_update(method.pretrain_loss, method.config.lr)
    return TrainingState(params=params, opt_state=init_opt(params), step=jnp.int32(0),
                         key=k_run, data_index=jnp.int32(data_index))


def run_keys(config: PretrainConfig, num_datasets: int = 1) -> tuple[jax.Array, jax.Array]:
    """(keys (R, 2), data_index (R,)) of the runs: dataset-major, ``config.seeds`` each; the
    seeds are the same for every dataset, so a run equals a single-dataset run's."""
    seeds = jnp.tile(jnp.arange(config.seed, config.seed + config.seeds), num_datasets)
    index = jnp.repeat(jnp.arange(num_datasets, dtype=jnp.int32), config.seeds)
    return jax.vmap(jax.random.PRNGKey)(seeds), index


def _spread_runs(state: TrainingState, log: Callable[[str], None]) -> TrainingState:
    """Places the runs over the local devices (each run then trains where it lives) when
    their number divides by the device count; else keeps them on the default device."""
    devices = jax.local_devices()
    runs = int(state.step.shape[0])
    if len(devices) == 1:
        return state
    if runs % len(devices):
        log(f"{runs} runs do not divide by {len(devices)} devices: training on one device")
        return state
    return shard_leading(state, lane_mesh(devices))


def _manager(directory: str):
    return ocp.CheckpointManager(
        os.path.abspath(directory),
        options=ocp.CheckpointManagerOptions(max_to_keep=2, create=True))


def pretrain(method, data, config: PretrainConfig = PretrainConfig(), *,
             log: Callable[[str], None] = print,
             stop_after_chunks: Optional[int] = None) -> tuple[TrainingState, list[dict]]:
    """Trains every run (datasets x ``config.seeds``) for ``steps`` update steps.

    ``method``: a Method or a DuSkillConfig; ``data``: a DeviceDataset or DatasetStack.
    Returns the final TrainingState (leading axis = run) and the chunk logs.

    With ``checkpoint_dir`` set, the state, the step and both configs are saved every
    ``checkpoint_every`` chunks, and an existing checkpoint there is resumed (its
    configs must match this run's, but for ``steps``: a finished run can be extended).
    ``stop_after_chunks`` ends the call early, as a kill would (for tests of resuming).
    """
    method = as_method(method)
    stack = as_stack(data, method.horizon)
    steps = config.steps or method.config.num_steps
    if steps % config.chunk:
        raise ValueError(f"steps {steps} is not a multiple of PretrainConfig.chunk {config.chunk}")
    init, run_chunk = make_pretrain(method, stack, config)
    state = _spread_runs(init(*run_keys(config, stack.num_datasets)), log)
    # The run's identity: what the parameters depend on. Not the number of steps, so a
    # finished run can be extended (no schedule depends on the total), and not the
    # checkpoints' bookkeeping, so a run folder that was moved or copied still resumes.
    schedule = _schedule_identity(dataclasses.asdict(config))
    meta = {"model": {"method": method.name, **dataclasses.asdict(method.config)},
            "pretrain": schedule, "datasets": stack.num_datasets, "steps": steps}
    manager = _manager(config.checkpoint_dir) if config.checkpoint_dir else None
    if manager is not None and manager.latest_step() is not None:
        latest = manager.latest_step()
        restored = manager.restore(latest, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(state), meta=ocp.args.JsonRestore()))
        saved = restored.meta
        for part in ("model", "pretrain", "datasets"):
            if json.dumps(saved.get(part), sort_keys=True, default=str) != json.dumps(
                    jsonable(meta[part]), sort_keys=True):
                raise ValueError(f"checkpoint in {config.checkpoint_dir} was made with another "
                                 f"{part} config; use a new checkpoint_dir")
        state = as_fresh(restored.state)  # placed as a fresh state is: the same programs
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
        log(" ".join([f"step {step:>7d}"] + [f"{k} {np.mean(v):.4f}" for k, v in metrics.items()]
                     + [f"({row['wall_s']:.1f} s)"]))  # the first chunk's holds the compile
        chunks_done += 1
        if manager is not None and (chunks_done % config.checkpoint_every == 0 or step >= steps):
            manager.save(step, args=ocp.args.Composite(
                state=ocp.args.StandardSave(state),
                meta=ocp.args.JsonSave(jsonable(meta))))
        if stop_after_chunks is not None and chunks_done >= stop_after_chunks:
            break
    if manager is not None:
        manager.wait_until_finished()
        manager.close()
    return state, logs


def method_from_meta(model_meta: dict) -> Method:
    """Rebuilds the Method a checkpoint was trained with from its saved ``model`` meta."""
    fields = dict(model_meta)
    name = fields.pop("method")
    default = make_method(name)
    config_type = type(default.config)
    known = {f.name for f in dataclasses.fields(config_type)}
    return make_method(name, config_type(**{k: v for k, v in fields.items() if k in known}))


def load_pretrained(checkpoint_dir: str, step: Optional[int] = None):
    """A checkpoint of a :func:`pretrain` run (the latest unless ``step`` is given).

    ``checkpoint_dir`` is the run's checkpoint folder or a run folder holding
    ``checkpoints/`` (as ``duskill-mjx pretrain --out`` writes).

    Returns:
      (method, params with a leading run axis R = datasets x seeds, dataset-major; meta
      dict with the saved configs, plus ``checkpoint`` (folder) and ``checkpoint_step``).
    Raises:
      FileNotFoundError: no checkpoint folder, none in it, or no such step.
    """
    folder = os.path.abspath(checkpoint_dir)
    if os.path.isdir(os.path.join(folder, "checkpoints")):
        folder = os.path.join(folder, "checkpoints")
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"no checkpoint folder {folder}")
    manager = ocp.CheckpointManager(folder, options=ocp.CheckpointManagerOptions(create=False))
    try:
        steps = sorted(manager.all_steps())
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {folder}")
        step = steps[-1] if step is None else int(step)
        if step not in steps:
            raise FileNotFoundError(f"no checkpoint of step {step} in {folder}; it has {steps}")
        meta = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
        method = method_from_meta(meta["model"])
        runs = int(meta.get("datasets", 1)) * int(meta["pretrain"]["seeds"])
        abstract = jax.eval_shape(jax.vmap(lambda k: _init_state(method, k, 0)),
                                  jax.random.split(jax.random.PRNGKey(0), runs))
        state = manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract))).state
    finally:
        manager.close()
    return method, state.params, {**meta, "checkpoint": folder, "checkpoint_step": step}
