"""One few-shot adaptation and its evaluation, from a pretraining run on disk.

``duskill-mjx fewshot`` and ``duskill-mjx evaluate`` call these; the table runner
(:mod:`train.table1`) does the same steps for many cells in one program.

Folder written by :func:`fewshot_run` (``out``):
  checkpoints/   sealed orbax checkpoints of the fine-tuning (policies, Adam states, keys,
                 the loss sums), every ``chunk`` steps: a run cut off, even by a kill,
                 resumes from the latest and ends as one never stopped (same device)
  policy/        sealed orbax checkpoint of the fine-tuned policies, leading axis = seed
  fewshot.json   where they came from: pretraining checkpoint (its step and the digest of
                 its parameters), data, domain, level, target configuration, schedule,
                 losses
  log.jsonl      one row per chunk (each run's mean losses over the chunk), and
                 TensorBoard events (``fewshot/<metric>``, means over runs), written as the
                 run goes (:mod:`duskill_base.runlog`)

In a run of several processes (:mod:`duskill_base.distributed`) every process makes the
same calls and trains every run (the few-shot runs are small); process 0 alone logs and
writes the folder, and the evaluation spreads its episodes over every process's devices.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

import envs
from duskill_base import distributed
from duskill_base.files import jsonable, read_json, write_json
from duskill_base.lanes import as_fresh
from duskill_base.progress import bar
from duskill_base.runlog import RunLog, mean_scalars
from duskill_mjx.data import stack_datasets, to_device
from duskill_mjx.evaluate import EvalConfig, evaluate_runs
from duskill_mjx.fewshot import FewShotConfig, init_policies
from duskill_mjx.method import make_adam_update
from experts import suite
from experts.manifest import find_entry, load_dataset, read_manifest
from train.checkpoints import (
    Checkpoints,
    differences,
    restore_tree,
    save_tree,
    shown,
    tree_digest,
)
from train.pretrain import load_pretrained

FEWSHOT_CHUNK = 500  # few-shot steps per jitted chunk (checkpoints and log rows at its edges)


def _target(level: str, name: str) -> suite.TaskConfig:
    targets = suite.configs(level, "fewshot")
    for t in targets:
        if t.name == name:
            return t
    raise ValueError(f"unknown target {name!r} of level {level}; known: "
                     f"{', '.join(t.name for t in targets)}")


def make_fewshot_chunks(method, demos, config: FewShotConfig):
    """The few-shot fine-tuning of :func:`duskill_mjx.fewshot.make_fewshot_trainer` (the
    same steps, keys and metrics) in chunks, for a host loop that checkpoints between them.

    Returns ``(start, chunk)``: ``start(params, policy, keys) -> state``, the state of R
    runs before their first step (``params``: the pretrained parameters, ``policy`` the
    initial policies, leaves (R, ...); ``keys`` (R, 2)); and ``chunk(length, params, state)
    -> (state, means)``, ``length`` more steps of every run (``params`` read behind
    stop_gradient), ``means`` the runs' metrics averaged over the chunk. ``state["first"]``
    and ``state["last"]`` sum the metrics over the first and the last 10% of the steps
    (:func:`fewshot_metrics`). ``chunk`` donates its state; the few-shot set ``demos`` (a
    DatasetStack of one) is an argument of its program, not a constant baked into it.
    """
    lr = config.lr or method.fewshot_lr or method.config.lr
    init_opt, update = make_adam_update(method.fewshot_loss, lr)
    tenth = max(config.steps // 10, 1)
    steps = config.steps

    def one_chunk(length, demos, params, st):
        params = jax.lax.stop_gradient(params)

        def body(carry, _):
            policy, opt_state, key, step, first, last = carry
            key, k_batch, k_loss = jax.random.split(key, 3)
            window = demos.sample(jnp.int32(0), k_batch, config.batch_size)
            policy, opt_state, m = update(policy, opt_state, params, window, k_loss)
            first = jax.tree.map(lambda a, v: a + jnp.where(step < tenth, v, 0.0), first, m)
            last = jax.tree.map(lambda a, v: a + jnp.where(step >= steps - tenth, v, 0.0),
                                last, m)
            return (policy, opt_state, key, step + 1, first, last), m

        carry = (st["policy"], st["opt_state"], st["key"], st["step"], st["first"], st["last"])
        carry, trace = jax.lax.scan(body, carry, None, length=length)
        names = ("policy", "opt_state", "key", "step", "first", "last")
        return dict(zip(names, carry)), jax.tree.map(lambda x: jnp.mean(x, 0), trace)

    @functools.partial(jax.jit, static_argnums=0, donate_argnums=3)
    def chunk(length, demos, params, state):
        return jax.vmap(functools.partial(one_chunk, length, demos))(params, state)

    def start(params, policy, keys):
        def one(params, policy, key):
            params = jax.lax.stop_gradient(params)
            opt_state = init_opt(policy)
            window = demos.sample(jnp.int32(0), key, config.batch_size)
            m = jax.eval_shape(lambda: update(policy, opt_state, params, window, key)[2])
            zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), m)
            return dict(policy=policy, opt_state=opt_state, key=key, step=jnp.int32(0),
                        first=zeros, last=zeros)

        return jax.jit(jax.vmap(one))(params, policy, keys)

    return start, lambda length, params, state: chunk(length, demos, params, state)


def fewshot_metrics(state, config: FewShotConfig) -> dict:
    """``first_<name>`` / ``last_<name>``: the runs' metrics averaged over the first and the
    last 10% of the steps (lists over runs), from a finished state of
    :func:`make_fewshot_chunks`."""
    tenth = max(config.steps // 10, 1)
    out = {}
    for name, v in state["first"].items():
        out[f"first_{name}"] = (np.asarray(v) / tenth).tolist()
        out[f"last_{name}"] = (np.asarray(state["last"][name]) / tenth).tolist()
    return out


def _data_files(data: str, domain: str, level: str, target: suite.TaskConfig,
                with_train: bool) -> dict:
    """``{file: sha256}`` of the few-shot set (and the training set) from the manifest."""
    manifest = read_manifest(data)
    entries = [find_entry(manifest, domain, level, "fewshot", target)]
    if with_train:
        entries.append(find_entry(manifest, domain, level, "train"))
    return {e["file"]: e["sha256"] for e in entries}


def _fewshot_scalars(row: dict) -> dict:
    return mean_scalars("fewshot", row)


def fewshot_run(checkpoint_dir: str, data: str, domain: str, level: str, target: str,
                out: str, config: FewShotConfig = FewShotConfig(), seed: int = 0,
                log: Callable[[str], None] = print, *, chunk: int = FEWSHOT_CHUNK,
                stop_after_chunks: Optional[int] = None) -> dict:
    """Fine-tunes every seed of a pretraining run on one target's few-shot set.

    ``out`` holding this run's checkpoints (an earlier call cut off) is resumed; if that
    call finished, its record is returned. ``stop_after_chunks`` ends the call early, as a
    kill would (for tests of resuming).

    Raises:
      FileExistsError: ``out`` is not empty and holds no few-shot checkpoints.
      ValueError / FileNotFoundError: unknown level or target, missing data or checkpoint,
        a checkpoint that fails its checks, or ``out``'s checkpoints of another run.
    """
    if not (isinstance(chunk, int) and chunk >= 1):
        raise ValueError(f"chunk must be an int >= 1, got {chunk!r}")
    if not distributed.is_main():
        log = _silent
    ckpt_dir = os.path.join(out, "checkpoints")
    if os.path.isdir(out) and os.listdir(out) and not os.path.isdir(ckpt_dir):
        raise FileExistsError(f"{out} is not empty and holds no few-shot checkpoints; choose "
                              "a new folder (a few-shot folder is resumed)")
    t = _target(suite.parse_level(level), target)
    method, params, meta = load_pretrained(checkpoint_dir)
    runs = jax.tree.leaves(params)[0].shape[0]
    fist = method.name.startswith("FIST")
    demos_np = load_dataset(data, domain, level, "fewshot", t)
    source_np = load_dataset(data, domain, level, "train") if fist else None
    pretrained = dict(checkpoint=meta["checkpoint"], checkpoint_step=meta["checkpoint_step"],
                      params_sha256=tree_digest(params))
    identity = jsonable(dict(
        method=method.name, pretrained={k: pretrained[k] for k in ("checkpoint_step",
                                                                 "params_sha256")},
        data=_data_files(data, domain, level, t, fist), domain=domain, level=level,
        target=t.name, runs=runs, fewshot=dataclasses.asdict(config), chunk=min(chunk,
                                                                               config.steps),
        seed=seed))
    with Checkpoints(ckpt_dir) as ckpts:
        latest = ckpts.resume_step()
        saved = ckpts.meta(latest) if latest is not None else None
        if saved is not None:
            diffs = differences(saved.get("identity"), identity)
            if diffs:
                raise ValueError(f"the few-shot checkpoints in {ckpt_dir} were made by another "
                                 f"run ({shown(diffs)}); choose a new folder")
        ckpts.drop_unsealed(log)
        record_path = os.path.join(out, "fewshot.json")
        record = (distributed.on_main("fewshot record", lambda: read_json(
            record_path, "delete it to write it again")) if saved is not None
            and latest >= config.steps else None)
        if record is not None:
            log(f"{out} holds this few-shot run, finished: nothing to do")
            return record
        policy, rows, wall = _fit_chunks(method, params, demos_np, source_np, runs, config,
                                         seed, chunk, ckpts, latest, saved, identity, out,
                                         log, stop_after_chunks)
    if policy is None:  # stopped early
        return {}
    save_tree(os.path.join(out, "policy"), policy)
    record = dict(checkpoint=os.path.abspath(checkpoint_dir), data=os.path.abspath(data),
                  checkpoint_step=pretrained["checkpoint_step"],
                  params_sha256=pretrained["params_sha256"],
                  domain=domain, level=level, target=t.name, sequence=t.sequence,
                  omega=list(t.omega), method=method.name, runs=runs,
                  fewshot=dataclasses.asdict(config), seed=seed, wall_s=wall,
                  metrics=rows[-1]["metrics"] if rows else {})
    distributed.on_main("fewshot write", lambda: write_json(os.path.join(out, "fewshot.json"),
                                                            record))
    log(f"{method.name}: {runs} run(s) fine-tuned on {domain}/{level}/{t.name} in {wall:.1f} s")
    return record


def _silent(message: str) -> None:
    """The log of processes other than 0."""


def _fit_chunks(method, params, demos_np, source_np, runs, config, seed, chunk, ckpts,
                latest, saved, identity, out, log, stop_after_chunks):
    """:func:`fewshot_run`'s loop: (policies, log rows, wall seconds), or (None, ...) where
    ``stop_after_chunks`` ended it first."""
    demos = stack_datasets([demos_np], method.horizon)
    demo_dev = to_device(demos_np)
    source_dev = None if source_np is None else to_device(source_np)
    policy = init_policies(method, params, range(runs), [demo_dev] * runs, [source_dev] * runs)
    start, run_chunk = make_fewshot_chunks(method, demos, config)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(jnp.arange(runs))
    state = start(params, policy, keys)
    rows: list[dict] = []
    if latest is not None:
        state = as_fresh(ckpts.restore(latest, state))
        rows = list(saved.get("logs", []))
        log(f"resumed from few-shot step {latest} in {ckpts.directory}")
    chunk = min(chunk, config.steps)
    done = int(np.asarray(state["step"])[0])
    t0 = time.perf_counter() - (rows[-1]["wall_s"] if rows else 0.0)
    if done >= config.steps:  # a finished run whose record was not written yet
        return jax.device_get(state["policy"]), rows, rows[-1]["wall_s"]
    runlog = (RunLog(out, rows, scalars=_fewshot_scalars, step=lambda r: r["step"])
              if distributed.is_main() else None)
    # a progress bar with its ETA on stderr, drawn where that is a terminal (disable=None)
    progress = bar(total=config.steps, initial=done, unit="step",
                   desc=f"few-shot {method.name}")
    chunks = 0
    try:
        while done < config.steps:
            state, means = run_chunk(min(chunk, config.steps - done), params, state)
            done = int(np.asarray(state["step"])[0])
            progress.update(done - progress.n)
            row = {"step": done, "wall_s": time.perf_counter() - t0,
                   **{k: np.asarray(v).tolist() for k, v in means.items()}}
            if done >= config.steps:
                row["metrics"] = fewshot_metrics(state, config)
            rows.append(row)
            if runlog is not None:
                runlog.append(row)
            log(" ".join([f"few-shot step {done:>6d}"] + [f"{k} {np.mean(v):.4f}"
                                                          for k, v in means.items()]
                         + [f"({row['wall_s']:.1f} s)"]))
            ckpts.save(done, state, {"identity": identity, "logs": rows})
            chunks += 1
            if stop_after_chunks is not None and chunks >= stop_after_chunks \
                    and done < config.steps:
                return None, rows, rows[-1]["wall_s"]
    finally:
        progress.close()
        if runlog is not None:
            runlog.close()
    return jax.device_get(state["policy"]), rows, rows[-1]["wall_s"]


def evaluate_run(fewshot_dir: str, episodes: int = 10, max_steps: Optional[int] = None,
                 seed: int = 0, log: Callable[[str], None] = print) -> dict:
    """Evaluates the policies of a :func:`fewshot_run` folder on its target.

    Returns a dict with ``per_seed`` means, ``mean`` and ``std`` over seeds (stages
    completed, 0..4) and ``all_four`` (fraction of episodes with every stage).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if not distributed.is_main():
        log = _silent
    path = os.path.join(fewshot_dir, "fewshot.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found: not a `duskill-mjx fewshot` folder")
    try:
        with open(path) as f:
            rec = json.load(f)
        checkpoint, runs = rec["checkpoint"], int(rec["runs"])
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path} is not a few-shot record ({type(e).__name__}: {e})") from None
    try:
        method, params, meta = load_pretrained(checkpoint, rec.get("checkpoint_step"))
    except FileNotFoundError as e:
        raise FileNotFoundError(f"the policies of {fewshot_dir} were fine-tuned from "
                                f"{checkpoint} (step {rec.get('checkpoint_step')}): {e}") from None
    if "params_sha256" in rec and tree_digest(params) != rec["params_sha256"]:
        raise ValueError(f"the pretrained parameters in {meta['checkpoint']} (step "
                         f"{meta['checkpoint_step']}) differ from those the policies of "
                         f"{fewshot_dir} were fine-tuned from")
    # The policy's structure: init_policy's shapes on the pretrained params. They do not
    # depend on the data (FIST's bank always has bank_size rows), so the small few-shot set
    # stands in for the source set too.
    demos = to_device(load_dataset(rec["data"], rec["domain"], rec["level"], "fewshot",
                                   rec["target"]))
    one = jax.eval_shape(method.init_policy, jax.tree.map(lambda x: x[0], params), demos, demos)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct((runs,) + x.shape, x.dtype), one)
    policy = restore_tree(os.path.join(fewshot_dir, "policy"), abstract, "few-shot policy")
    task = envs.make_params(rec["sequence"], rec["domain"], rec["omega"])
    tasks = jax.tree.map(lambda x: jnp.broadcast_to(x, (runs,) + x.shape), task)
    keys = jax.random.split(jax.random.PRNGKey(seed), runs * episodes).reshape(runs, episodes, -1)
    t0 = time.perf_counter()
    final = evaluate_runs(envs.MultiStageEnv(), method, params, policy, tasks, keys,
                          EvalConfig(max_steps=max_steps))
    completed = np.asarray(final.completed).sum(-1)
    per_seed = completed.mean(axis=1).tolist()
    out = dict(method=method.name, domain=rec["domain"], level=rec["level"],
               target=rec["target"], episodes=episodes, per_seed=per_seed,
               mean=float(np.mean(per_seed)), std=float(np.std(per_seed)),
               all_four=float(np.mean(completed == 4)), wall_s=time.perf_counter() - t0,
               device=jax.devices()[0].device_kind)
    log(f"{method.name} on {rec['domain']}/{rec['level']}/{rec['target']}: "
        f"{out['mean']:.2f} +- {out['std']:.2f} stages over {runs} seed(s) x {episodes} episodes")
    return out


__all__ = ["evaluate_run", "fewshot_run"]
