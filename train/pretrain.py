"""Pretraining of any Method inside jit: chunks of ``lax.scan``, runs under ``vmap``.

A *run* is one (dataset, seed) pair. ``make_pretrain(method, data, config)`` returns
``(init, run_chunk)``: ``init(keys (R, 2), data_index (R,)) -> TrainingState`` and
``run_chunk(state) -> (state, metrics)``, which advances every run by ``config.chunk``
Adam steps on ``method.pretrain_loss`` without leaving the device. ``data`` is one
DeviceDataset or a :class:`~duskill_mjx.data.DatasetStack` of several (Table 1 trains
every (domain, level) cell's runs in one program).
:func:`pretrain` drives the chunks from the host, logging (``log.jsonl`` and TensorBoard
events in the run folder, :mod:`duskill_base.runlog`) and checkpointing (orbax, sealed
and verified by :mod:`train.checkpoints`) at chunk edges only; a run stopped part way,
even by a kill, resumes from its latest checkpoint and ends with the same parameters and
logs as one never stopped (same device and program). A checkpoint records the run's
configs, seeds and data, and a run of others is refused.

The runs are spread over every device of the run where their number divides by the
device count (:func:`duskill_base.lanes.shard_leading`; in a run of several processes,
every process's devices), the dataset stack copied to each of them once. Every process
makes the same calls; process 0 alone logs, draws the progress bar and writes the run
log and the checkpoints.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from duskill_base import distributed
from duskill_base.files import jsonable
from duskill_base.lanes import as_fresh, lane_mesh, replicate, shard_leading, to_host
from duskill_base.progress import bar
from duskill_base.runlog import RunLog, mean_scalars
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import DatasetStack, stack_datasets
from duskill_mjx.method import Method, make_adam_update
from duskill_mjx.methods import make_method
from experts.manifest import find_entry, read_manifest
from train.checkpoints import Checkpoints, differences, nonfinite_leaves, shown, tree_digest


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


def _runs_mesh(runs: int, log: Callable[[str], None]):
    """The mesh to spread ``runs`` runs over: every device of the run (``jax.devices()``,
    every process's), each then training its runs where they live; None where there is one
    device, or where the runs do not divide by the devices (then every run trains on one
    device: in a run of several processes, each process trains all of them on its first)."""
    devices = jax.devices()
    if len(devices) == 1:
        return None
    if runs % len(devices):
        where = "one device" if jax.process_count() == 1 else "one device per process"
        log(f"{runs} runs do not divide by {len(devices)} devices: training on {where}")
        return None
    return lane_mesh(devices)


def run_folder(checkpoint_dir: Optional[str]) -> Optional[str]:
    """The run folder of a checkpoint folder named ``checkpoints`` (its parent, where the
    run's logs go), or None."""
    if checkpoint_dir and os.path.basename(os.path.normpath(checkpoint_dir)) == "checkpoints":
        return os.path.dirname(os.path.abspath(checkpoint_dir))
    return None


def data_identity(root: str, domain: str, levels, split: str = "train") -> dict:
    """``{file: sha256}`` of the datasets of ``domain`` at ``levels`` under the dataset root
    ``root``, from its manifest: the data a run's checkpoint records."""
    manifest = read_manifest(root)
    entries = [find_entry(manifest, domain, lv, split) for lv in
               ([levels] if isinstance(levels, str) else levels)]
    return {e["file"]: e["sha256"] for e in entries}


def _log_scalars(row: dict) -> dict:
    return mean_scalars("pretrain", row)


def pretrain(method, data, config: PretrainConfig = PretrainConfig(), *,
             log: Callable[[str], None] = print,
             stop_after_chunks: Optional[int] = None,
             data_id: Optional[dict] = None,
             log_dir: Optional[str] = None) -> tuple[TrainingState, list[dict]]:
    """Trains every run (datasets x ``config.seeds``) for ``steps`` update steps.

    ``method``: a Method or a DuSkillConfig; ``data``: a DeviceDataset or DatasetStack.
    Returns the final TrainingState (leading axis = run) and the run's chunk logs, every
    chunk's from the first (a resumed run's: its checkpoint's, then this call's).

    With ``checkpoint_dir`` set, the state, the step, both configs, the data's identity
    (``data_id``, e.g. :func:`data_identity`; by default the sha256 of the data's arrays)
    and the logs are saved every ``checkpoint_every`` chunks in sealed checkpoints
    (:mod:`train.checkpoints`), and an existing checkpoint there is resumed: its configs
    and data must match this run's, but for ``steps``, so that a finished run can be
    extended.

    ``log_dir`` (default: the run folder holding a ``checkpoint_dir`` named
    ``checkpoints``) receives ``log.jsonl`` and TensorBoard events, ``pretrain/<metric>``
    (means over runs), appended and flushed at every chunk (:mod:`duskill_base.runlog`).
    ``stop_after_chunks`` ends the call early, as a kill would (for tests of resuming).

    Raises:
      ValueError: steps not a multiple of the chunk; a checkpoint of another config or
        data, one holding more steps than ``steps``, or one that fails its checks.
    """
    method = as_method(method)
    stack = as_stack(data, method.horizon)
    steps = config.steps or method.config.num_steps
    if not distributed.is_main():
        log = _silent
    if steps % config.chunk:
        raise ValueError(f"steps {steps} is not a multiple of PretrainConfig.chunk {config.chunk}")
    folder = config.checkpoint_dir
    log_dir = log_dir or run_folder(folder)
    # The run's identity: what the parameters depend on. Not the number of steps, so a
    # finished run can be extended (no schedule depends on the total), and not the
    # checkpoints' bookkeeping, so a run folder that was moved or copied still resumes.
    schedule = _schedule_identity(dataclasses.asdict(config))
    meta = jsonable({"model": {"method": method.name, **dataclasses.asdict(method.config)},
                     "pretrain": schedule, "datasets": stack.num_datasets, "steps": steps})
    ckpts = Checkpoints(folder) if folder else None
    rows: list[dict] = []
    latest = None
    try:
        if ckpts is not None:
            meta["data"] = jsonable(data_id) if data_id is not None else {
                "arrays_sha256": tree_digest(stack)}
            latest = ckpts.resume_step()
        if latest is not None:  # checked before any work: one line, nothing written
            saved = ckpts.meta(latest)
            for part in ("model", "pretrain", "datasets"):
                diffs = differences(saved.get(part), meta[part], part)
                if diffs:
                    raise ValueError(f"checkpoint in {folder} was made with another {part} "
                                     f"config ({shown(diffs)}); use a new checkpoint_dir")
            diffs = differences(saved.get("data"), meta["data"], "data")
            if diffs:
                raise ValueError(f"checkpoint in {folder} was pretrained on other data "
                                 f"({shown(diffs)}); use a new checkpoint_dir")
            if latest > steps:
                raise ValueError(f"checkpoint in {folder} holds {latest} steps, more than the "
                                 f"{steps} asked for; ask for {latest} or more to resume it, "
                                 "or use a new checkpoint_dir")
            rows = list(saved.get("logs", []))
        if ckpts is not None:
            ckpts.drop_unsealed(log)
        mesh = _runs_mesh(stack.num_datasets * config.seeds, log)
        if mesh is not None:  # a copy on every device once, not sent there at each chunk
            stack = replicate(stack, mesh)
        init, run_chunk = make_pretrain(method, stack, config)
        state = init(*run_keys(config, stack.num_datasets))
        if mesh is not None:
            state = shard_leading(state, mesh)
        if latest is not None:
            # placed as a fresh state is: the same programs
            state = as_fresh(ckpts.restore(latest, state))
            log(f"resumed from step {latest} in {folder}")
        state, rows = _train_chunks(state, run_chunk, rows, steps, config, ckpts, meta,
                                    log_dir, log, stop_after_chunks)
    finally:
        if ckpts is not None:
            ckpts.close()
    return state, rows


def _silent(message: str) -> None:
    """The log of processes other than 0."""


def _train_chunks(state, run_chunk, rows, steps, config, ckpts, meta, log_dir, log,
                  stop_after_chunks):
    """:func:`pretrain`'s loop: chunks to ``steps``, each logged (``rows``, the run log) and
    checkpointed as the config says. The steps and metrics are read through ``to_host``
    (runs spread over processes are gathered), on every process."""
    done = int(to_host(state.step)[0])
    if done >= steps:
        return state, rows
    runlog = RunLog(log_dir, rows, scalars=_log_scalars, step=lambda r: r["step"]) \
        if log_dir and distributed.is_main() else None
    chunks_done = 0
    # wall times go on from the checkpoint's (work lost after it is not counted)
    t0 = time.perf_counter() - (rows[-1]["wall_s"] if rows else 0.0)
    # a progress bar with its ETA on stderr, drawn where that is a terminal (disable=None)
    progress = bar(total=steps, initial=done, unit="step",
                   desc=f"pretraining {meta['model']['method']}")
    try:
        while done < steps:
            state, metrics = run_chunk(state)
            step_now, metrics = to_host((state.step, metrics))
            step = done = int(step_now[0])
            progress.update(step - progress.n)
            row = {"step": step, "wall_s": time.perf_counter() - t0,
                   **{k: np.asarray(v).tolist() for k, v in metrics.items()}}
            rows.append(row)
            if runlog is not None:
                runlog.append(row)
            log(" ".join([f"step {step:>7d}"] + [f"{k} {np.mean(v):.4f}"
                                                 for k, v in metrics.items()]
                         + [f"({row['wall_s']:.1f} s)"]))  # the first chunk's holds the compile
            chunks_done += 1
            if ckpts is not None and (chunks_done % config.checkpoint_every == 0
                                      or step >= steps):
                ckpts.save(step, state, {**meta, "logs": rows})
            if stop_after_chunks is not None and chunks_done >= stop_after_chunks:
                break
    finally:
        progress.close()
        if runlog is not None:
            runlog.close()
    return state, rows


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
      ValueError: a checkpoint that fails its checks (:mod:`train.checkpoints`: a file
        missing or altered, no seal), or parameters that are not finite.
    """
    folder = os.path.abspath(checkpoint_dir)
    if os.path.isdir(os.path.join(folder, "checkpoints")):
        folder = os.path.join(folder, "checkpoints")
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"no checkpoint folder {folder}")
    with Checkpoints(folder, create=False) as ckpts:
        steps = ckpts.all_steps()
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {folder}")
        step = steps[-1] if step is None else int(step)
        if step not in steps:
            raise FileNotFoundError(f"no checkpoint of step {step} in {folder}; it has {steps}")
        meta = ckpts.meta(step)
        try:
            method = method_from_meta(meta["model"])
            runs = int(meta.get("datasets", 1)) * int(meta["pretrain"]["seeds"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"checkpoint {ckpts.step_dir(step)} holds no pretraining run's "
                             f"record ({type(e).__name__}: {e})") from None
        abstract = jax.eval_shape(jax.vmap(lambda k: _init_state(method, k, 0)),
                                  jax.random.split(jax.random.PRNGKey(0), runs))
        state = ckpts.restore(step, abstract)
    bad = nonfinite_leaves(state.params)
    if bad:
        raise ValueError(f"the parameters in checkpoint {ckpts.step_dir(step)} hold NaN or inf "
                         f"({bad[0]}): the pretraining diverged")
    return method, state.params, {**meta, "checkpoint": folder, "checkpoint_step": step}
