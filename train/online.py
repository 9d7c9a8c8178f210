"""The host driver of online RL: :func:`run_online` runs the on-device trainer of
:mod:`duskill_mjx.online` to the end, chunk call by chunk call, with its compiled
programs (:func:`compiled_programs`, :func:`chunk_program_ahead`) and checkpoints.

Checkpoints (orbax, sealed and verified by :mod:`train.checkpoints`) hold the whole
vmapped state, replay buffers and snapshots included, the chunks' metrics and the run's
identity (the caller's, the schedule, the digest of the runs' inputs); a run resumed from
one, even after a kill, continues exactly (same device and program), and a run of another
identity is refused. The run folder gets ``log.jsonl`` and TensorBoard events as the run
goes (:mod:`duskill_base.runlog`). Table 2 and the ``online`` command, which drive this,
are :mod:`train.table2`.

The runs are spread over every device of the run where their number divides by the
device count (in a run of several processes, every process's devices); every process
makes the same calls, reads the metrics of every run (:func:`duskill_base.lanes.to_host`),
and process 0 alone logs, writes the run log and the checkpoints.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from duskill_base import distributed, xla
from duskill_base.files import jsonable
from duskill_base.lanes import as_fresh, map_local, shard_leading, to_host
from duskill_base.progress import bar
from duskill_base.runlog import RunLog, mean_scalars
from duskill_mjx.online_state import (
    EVAL_KEYS,
    EVAL_OUTPUTS,
    START_KEYS,
    OnlineTrainer,
    RunInputs,
    chunk_rows,
)
from train.checkpoints import Checkpoints, differences, shown, tree_digest
from train.pretrain import run_folder

# The layout version of a checkpoint's state leaves and log rows; raised whenever
# OnlineState, SACState, SACHyper or the chunk metrics change shape.
CHUNK_PROGRAM = 18


def _log_step(row: dict) -> int:
    return int(np.max(row.get("env_steps", 0)))


def _log_scalars(row: dict) -> dict:
    """A log row's TensorBoard scalars (means over runs): ``warmup/<metric>``,
    ``train/<metric>`` (``train/return``, ``train/score``, ``train/alpha``, ``train/cost``
    (the KL to the prior where the agent has one), ``train/critic_loss``, ``train/q``,
    ``train/target_q``, ...) and ``eval/<score>`` (``eval/score``, ``eval/return``,
    ``eval/start_score``, ...)."""
    phase = row.get("phase")
    if phase == "evaluation":
        means = mean_scalars("eval", row, [k for k in EVAL_KEYS + START_KEYS if k in row])
        return {tag.replace("eval/eval_", "eval/"): v for tag, v in means.items()}
    out = mean_scalars(phase, row)
    out.pop(f"{phase}/env_steps", None)
    # "train/train_return" -> "train/return", "warmup/warmup_shift" -> "warmup/shift"
    return {tag.replace(f"{phase}/{phase}_", f"{phase}/"): v for tag, v in out.items()}


def _log_rows(warmup, warm_s, trains, logs) -> list[dict]:
    """The run log's rows: the warm-up, each training chunk, then (at the end) each chunk
    edge's evaluation."""
    rows = [] if warmup is None else [{"phase": "warmup", "chunk": 0, "env_steps": 0,
                                       "wall_s": warm_s, **warmup}]
    rows += [{"phase": "train", "chunk": i + 1, **t} for i, t in enumerate(trains)]
    return rows + [{"phase": "evaluation", **{k: v for k, v in r.items() if k != "warmup"}}
                   for r in logs]


def _saveable(state) -> dict:
    """The state's non-empty leaves by flat index (orbax refuses zero-size arrays, and an MJX
    Data has some); :func:`_from_saveable` rebuilds the state from them."""
    return {str(i): x for i, x in enumerate(jax.tree.leaves(state)) if math.prod(x.shape) > 0}


def _from_saveable(target, saved: dict):
    """The state shaped like ``target`` (arrays or ShapeDtypeStructs) from ``_saveable``'s dict;
    zero-size leaves are recreated empty."""
    leaves, tree = jax.tree.flatten(target)
    return jax.tree.unflatten(tree, [saved[str(i)] if math.prod(t.shape) > 0
                                     else jnp.zeros(t.shape, t.dtype)
                                     for i, t in enumerate(leaves)])


@functools.lru_cache(maxsize=8)
def compiled_programs(trainer: OnlineTrainer):
    """Jitted (init, chunk) over a leading run axis, kept per trainer so that repeated
    drivers (resume) reuse the compiled programs. Runs are vmapped on a GPU and mapped one at
    a time on a CPU (:func:`duskill_base.lanes.map_local`; a leading axis placed over
    several devices by :func:`duskill_base.lanes.shard_leading` is split by GSPMD);
    ``chunk`` donates its state. The warm-up trajectories are an argument of ``init``'s
    program, bound here."""
    init = xla.jit(lambda d, k, r: map_local(lambda kk, rr: trainer.init(kk, rr, d), (k, r)))
    init = functools.partial(init, trainer.demos())
    chunk = xla.jit(trainer.run_chunks, donate_argnums=0)
    return init, chunk


@functools.lru_cache(maxsize=8)
def _chunk_executable(trainer: OnlineTrainer, state_shapes: tuple):
    """``compiled_programs(trainer)``'s chunk program compiled for states of
    ``state_shapes`` ((treedef, leaf ShapeDtypeStructs)) and an int32 ``iters``; kept per
    trainer and shapes, so that a resume in the same process reuses it."""
    tree, leaves = state_shapes
    _, chunk = compiled_programs(trainer)
    return chunk.lower(jax.tree.unflatten(tree, list(leaves)),
                       jax.ShapeDtypeStruct((), jnp.int32)).compile()


def chunk_program_ahead(trainer: OnlineTrainer, keys: jax.Array,
                        runs: RunInputs) -> Callable[[], Callable]:
    """Starts building the chunk program of ``trainer`` for the state that
    ``compiled_programs(trainer)``'s ``init(keys, runs)`` returns, on a background thread
    (init is traced for its shapes here first, a trace its call then reuses); returns a
    function that waits for it and returns the compiled program, called as
    ``chunk(state, iters)`` is (same donation, same results).

    The chunk program is most of a cold run's compile (about 70 s of a 141-s DuSkill run
    on an H100). Built beside ``init``, its tracing, lowering and XLA
    compile overlap init's compile and warm-up instead of following them. On several
    devices (of this process or of several), where ``run_online`` splits the runs over
    them, the returned function gives the jitted ``chunk`` itself: a compiled program
    would fix one placement of its input.
    """
    if jax.device_count() > 1:
        _, chunk = compiled_programs(trainer)
        return lambda: chunk

    # init's output shapes, traced here: jit keeps the trace, so the init call that follows
    # reuses it instead of tracing again beside the worker's (tracing holds the GIL)
    init, _ = compiled_programs(trainer)
    leaves, tree = jax.tree.flatten(jax.eval_shape(init, keys, runs)[0])
    shapes = (tree, tuple(jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=x.weak_type)
                          for x in leaves))
    return xla.in_background(_chunk_executable, trainer, shapes, name="chunk-compile")


def run_online(trainer: OnlineTrainer, keys: jax.Array, runs: RunInputs, *,
               checkpoint_dir: Optional[str] = None, checkpoint_every: int = 1,
               identity: Optional[dict] = None, log: Callable[[str], None] = print,
               stop_after_chunks: Optional[int] = None,
               groups: Sequence[tuple[str, Sequence[int]]] = (),
               log_dir: Optional[str] = None):
    """Runs R runs (``keys`` (R, 2), ``runs`` with leading R) side by side to the end.

    Log row i is the evaluation of the policy after i training chunks (row 0: after the
    warm-up) and chunk i's training metrics. The training calls log their own metrics as
    they end; the evaluations all run in the last call (each training call keeps the policy
    it starts from), so the rows exist at the end. With ``checkpoint_dir``, the state and
    the calls' metrics are saved every ``checkpoint_every`` chunk calls and at the end, and
    an existing checkpoint there is resumed (its ``identity``, e.g. configs and run names,
    must equal this one's, and the runs' inputs too, by digest). ``log_dir`` (default: the
    run folder holding a ``checkpoint_dir`` named ``checkpoints``) receives ``log.jsonl``
    (a row for the warm-up, one per training chunk as it ends, and at the end one per
    chunk edge's evaluation) and TensorBoard events (:func:`_log_scalars`, at the env
    steps), appended and flushed as the run goes. ``stop_after_chunks`` (training chunks
    done in this call) ends early, as a kill would. ``groups`` ((label, run indices), ...):
    the warm-up's and every chunk's log line is repeated for each group's runs alone, so
    that a call cut off before the final evaluation still leaves each group's (a sweep
    variant's, a level's) training metrics in the log.

    Returns (state, logs): logs[i] is row i's metrics (:func:`chunk_rows`), each a list over
    runs, plus ``chunk`` (i) and ``wall_s`` (seconds since the run started when chunk i's
    training ended, or the warm-up for row 0; the first chunk's includes compiling; a
    resumed run counts the time up to its checkpoint, then this call's); row 0
    also holds ``warmup``, init's warm-up metrics (lists over runs), and ``run_wall_s``,
    the same clock at the end of the last call's evaluation: the whole run's seconds over
    all its calls. ``[]`` if stopped early.

    Raises:
      ValueError: a checkpoint of another identity or one that fails its checks
        (:mod:`train.checkpoints`), keys/runs of different lengths, or a run's n_step
        beyond the trainer's n_window.
    """
    R = keys.shape[0]
    if jax.tree.leaves(runs)[0].shape[0] != R:
        raise ValueError(f"run_online: {R} keys but {jax.tree.leaves(runs)[0].shape[0]} runs")
    longest = 0 if runs.hyper is None else int(np.max(np.asarray(runs.hyper.n_step)))
    if longest > trainer.n_window:
        raise ValueError(f"run_online: a run's n_step {longest} exceeds the trainer's "
                         f"n_window {trainer.n_window} (make_train's n_window)")
    # the checkpoint's identity: the caller's, the schedule, the run count, the digest of the
    # runs' inputs (keys, pretrained parameters, tasks, settings, warm-up trajectories) and
    # the layout version of the saved state and logs (CHUNK_PROGRAM), so that a checkpoint
    # of another run or layout is refused instead of misread
    identity = jsonable(identity or {})
    identity = {**identity, "online": jsonable(dataclasses.asdict(trainer.config)), "runs": R,
                "n_window": trainer.n_window,
                "inputs_sha256": tree_digest((keys, runs, trainer.demos()))
                if checkpoint_dir else None, "chunk_program": CHUNK_PROGRAM}
    if not distributed.is_main():
        log = _silent
    # every device of the run (every process's): each holds R / n_dev whole runs
    n_dev = jax.device_count()
    spread = n_dev > 1 and R % n_dev == 0
    if spread:
        keys, runs = shard_leading((keys, runs))
    elif n_dev > 1:
        log(f"{R} runs do not divide by {n_dev} devices: running them on one device"
            + (" per process" if jax.process_count() > 1 else ""))
    log_dir = (log_dir or run_folder(checkpoint_dir)) if distributed.is_main() else None
    ckpts = Checkpoints(checkpoint_dir) if checkpoint_dir else None
    try:
        return _run(trainer, keys, runs, ckpts, checkpoint_every, identity, log, log_dir,
                    stop_after_chunks, groups, spread)
    finally:
        if ckpts is not None:
            ckpts.close()


def _silent(message: str) -> None:
    """The log of processes other than 0."""


def _run(trainer, keys, runs, ckpts, checkpoint_every, identity, log, log_dir,
         stop_after_chunks, groups, spread):
    """:func:`run_online`'s body, with its checkpoints open; ``log_dir`` None on processes
    other than 0."""
    sched = trainer.schedule
    init, _ = compiled_programs(trainer)
    t0 = time.perf_counter()

    def spread(v):  # median [min, max] over runs: runs (sweep variants) can differ a lot
        v = np.asarray(v)
        return f"{np.median(v):.3g} [{np.min(v):.3g}, {np.max(v):.3g}]"

    def learner(m, idx):
        m = {k: np.asarray(v)[idx] for k, v in m.items()}
        return (f"train {np.mean(m['train_score']):.2f} ({int(np.sum(m['train_episodes']))} "
                f"ep)  reward {spread(m['train_reward'])}  alpha {spread(m['alpha'])}  cost "
                f"{spread(m['cost'])}  critic {spread(m['critic_loss'])}  spread "
                f"{spread(m['policy_spread'])}  gap {spread(m['replay_gap'])}")

    def show(c, m, wall):
        log(f"chunk {c:>3d} env steps {int(np.max(m['env_steps'])):>8d}  "
            f"{learner(m, slice(None))}  [{wall:.1f} s]")
        for label, idx in groups:
            log(f"chunk {c:>3d} {label}: {learner(m, np.asarray(idx))}")

    def save(i, state, trains, logs):
        ckpts.save(i, _saveable(state), {"identity": identity, "trains": jsonable(trains),
                                         "logs": jsonable(logs), "warmup": jsonable(warmup),
                                         "warm_s": warm_s})

    # Calls 0 .. num_chunks - 1 train chunks 1 .. num_chunks (``trains``: their metrics and
    # wall times); call num_chunks evaluates every chunk edge's policy. A checkpoint's step
    # is the number of calls done.
    trains: list[dict] = []
    logs: list[dict] = []
    warmup, warm_s = None, 0.0
    latest = ckpts.resume_step() if ckpts is not None else None
    resume = latest is not None
    if resume:
        saved = ckpts.meta(latest)
        diffs = differences(saved.get("identity"), identity)
        if diffs:  # before anything is restored or compiled: one line
            raise ValueError(f"checkpoint in {ckpts.directory} was made by another run "
                             f"({shown(diffs)}); use a new folder")
        ckpts.drop_unsealed(log)
        target = jax.eval_shape(init, keys, runs)[0]
        state = as_fresh(_from_saveable(target, ckpts.restore(latest, _saveable(target))))
        if spread:  # placed as init places a fresh state: each device its runs
            state = shard_leading(state)
        trains, logs = saved["trains"], saved["logs"]
        warmup, warm_s = saved["warmup"], saved["warm_s"]
        # wall times go on from the checkpoint's (work lost after it is not counted)
        t0 = time.perf_counter() - (trains[-1]["wall_s"] if trains else warm_s)
        log(f"resumed after chunk {latest} from {ckpts.directory}")
    elif ckpts is not None:
        ckpts.drop_unsealed(log)
    runlog = RunLog(log_dir, _log_rows(warmup, warm_s, trains, logs), scalars=_log_scalars,
                    step=_log_step) if log_dir and not logs else None
    progress = None
    try:
        # The chunk program compiles on a thread beside init, but only where a training call
        # may follow: a finished checkpoint needs no call, and its process would wait for the
        # compile at exit. (With stop_after_chunks=0, a last call still due compiles in it.)
        if not logs and stop_after_chunks != 0:
            chunk_ready = chunk_program_ahead(trainer, keys, runs)
        else:
            chunk_ready = lambda: compiled_programs(trainer)[1]  # noqa: E731
        if not resume:
            state, warm = init(keys, runs)
            warmup = {k: np.asarray(v).tolist() for k, v in to_host(warm).items()}
            log("warm-up: " + ", ".join(f"{k} {np.mean(v):.4f}" for k, v in warmup.items()))
            for label, idx in groups:
                log(f"warm-up {label}: " + ", ".join(
                    f"{k} {spread(np.asarray(v)[np.asarray(idx)])}" for k, v in warmup.items()))
            warm_s = time.perf_counter() - t0
            if runlog is not None:
                runlog.append(_log_rows(warmup, warm_s, [], [])[0])
        iters = jnp.int32(sched.iterations_per_chunk)
        done_here, stopped = 0, False
        # the training chunks, then the evaluation of every chunk's policy
        progress = bar(total=sched.num_chunks + 1, initial=len(trains) + bool(logs),
                       unit="call", desc="online chunks")
        while len(trains) < sched.num_chunks and not logs:
            if stop_after_chunks is not None and done_here >= stop_after_chunks:
                stopped = True
                break
            state, metrics = chunk_ready()(state, iters)
            metrics = to_host({k: v for k, v in metrics.items() if k not in EVAL_OUTPUTS})
            m = {k: np.asarray(v).tolist() for k, v in metrics.items()}
            wall = time.perf_counter() - t0
            trains.append({**m, "wall_s": wall})
            if runlog is not None:
                runlog.append(_log_rows(None, 0.0, trains, [])[-1])
            show(len(trains), m, wall)
            progress.update(1)
            done_here += 1
            if ckpts is not None and len(trains) % checkpoint_every == 0:
                save(len(trains), state, trains, [])
        if not logs and not stopped:
            state, metrics = chunk_ready()(state, jnp.int32(0))
            progress.update(1)
            walls = [warm_s] + [t["wall_s"] for t in trains]
            stacked = {k: np.asarray([t[k] for t in trains]) for k in trains[0] if k != "wall_s"}
            rows = chunk_rows(stacked, to_host(dict(metrics)))
            logs = [{"chunk": j, "wall_s": walls[j],
                     **{k: np.asarray(v[j]).tolist() for k, v in rows.items()}}
                    for j in range(sched.num_chunks + 1)]
            logs[0]["warmup"] = warmup
            logs[0]["run_wall_s"] = time.perf_counter() - t0
            log("evaluation after each chunk (mean stages over runs, and reached in or out of "
                "the constraint): " + "  ".join(
                f"{int(np.max(r['env_steps']))}: {np.mean(r['eval_score']):.2f} "
                f"({np.mean(r['eval_reached']):.2f})" for r in logs)
                + f"; before the warm-up {np.mean(logs[0]['start_score']):.2f}"
                + f"  [{time.perf_counter() - t0:.1f} s]")
            if runlog is not None:
                for r in _log_rows(None, 0.0, [], logs):
                    runlog.append(r)
            if ckpts is not None:
                save(sched.num_chunks + 1, state, trains, logs)
    finally:
        if progress is not None:
            progress.close()
        if runlog is not None:
            runlog.close()
    return state, logs


__all__ = ["chunk_program_ahead", "compiled_programs", "run_online"]
