"""One few-shot adaptation and its evaluation, from a pretraining run on disk.

``duskill-mjx fewshot`` and ``duskill-mjx evaluate`` call these; the table runner
(:mod:`train.table1`) does the same steps for many cells in one program.

Folder written by :func:`fewshot_run` (``out``):
  policy/        orbax checkpoint of the fine-tuned policies, leading axis = seed
  fewshot.json   where they came from: pretraining checkpoint, data, domain, level,
                 target configuration, schedule, losses
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

import envs
from duskill_base.files import write_json
from duskill_mjx.data import stack_datasets, to_device
from duskill_mjx.evaluate import EvalConfig, evaluate_runs
from duskill_mjx.fewshot import FewShotConfig, init_policies, make_fewshot_trainer
from experts import suite
from experts.manifest import load_dataset
from train.pretrain import load_pretrained


def _target(level: str, name: str) -> suite.TaskConfig:
    targets = suite.configs(level, "fewshot")
    for t in targets:
        if t.name == name:
            return t
    raise ValueError(f"unknown target {name!r} of level {level}; known: "
                     f"{', '.join(t.name for t in targets)}")


def fewshot_run(checkpoint_dir: str, data: str, domain: str, level: str, target: str,
                out: str, config: FewShotConfig = FewShotConfig(), seed: int = 0,
                log: Callable[[str], None] = print) -> dict:
    """Fine-tunes every seed of a pretraining run on one target's few-shot set.

    Raises:
      FileExistsError: ``out`` exists and is not empty.
      ValueError / FileNotFoundError: unknown level or target, missing data or checkpoint.
    """
    if os.path.isdir(out) and os.listdir(out):
        raise FileExistsError(f"{out} is not empty; choose a new folder")
    t = _target(suite.parse_level(level), target)
    method, params, meta = load_pretrained(checkpoint_dir)
    runs = jax.tree.leaves(params)[0].shape[0]
    demos_np = load_dataset(data, domain, level, "fewshot", t)
    source_np = load_dataset(data, domain, level, "train") if method.name.startswith("FIST") \
        else None
    demos = stack_datasets([demos_np], method.horizon)
    demo_dev = to_device(demos_np)
    source_dev = None if source_np is None else to_device(source_np)
    policy = init_policies(method, params, range(runs), [demo_dev] * runs, [source_dev] * runs)
    train = make_fewshot_trainer(method, demos, config)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(jnp.arange(runs))
    t0 = time.perf_counter()
    policy, metrics = jax.block_until_ready(
        train(params, policy, jnp.zeros(runs, jnp.int32), keys))
    wall = time.perf_counter() - t0
    os.makedirs(out, exist_ok=True)
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save(os.path.abspath(os.path.join(out, "policy")), jax.device_get(policy))
    record = dict(checkpoint=os.path.abspath(checkpoint_dir), data=os.path.abspath(data),
                  domain=domain, level=level, target=t.name, sequence=t.sequence,
                  omega=list(t.omega), method=method.name, runs=runs,
                  fewshot=dataclasses.asdict(config), seed=seed, wall_s=wall,
                  metrics={k: np.asarray(v).tolist() for k, v in metrics.items()})
    write_json(os.path.join(out, "fewshot.json"), record)
    log(f"{method.name}: {runs} run(s) fine-tuned on {domain}/{level}/{t.name} in {wall:.1f} s")
    return record


def evaluate_run(fewshot_dir: str, episodes: int = 10, max_steps: Optional[int] = None,
                 seed: int = 0, log: Callable[[str], None] = print) -> dict:
    """Evaluates the policies of a :func:`fewshot_run` folder on its target.

    Returns a dict with ``per_seed`` means, ``mean`` and ``std`` over seeds (stages
    completed, 0..4) and ``all_four`` (fraction of episodes with every stage).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    path = os.path.join(fewshot_dir, "fewshot.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found: not a `duskill-mjx fewshot` folder")
    with open(path) as f:
        rec = json.load(f)
    method, params, _ = load_pretrained(rec["checkpoint"])
    runs = rec["runs"]
    # The policy's structure: init_policy's shapes on the pretrained params. They do not
    # depend on the data (FIST's bank always has bank_size rows), so the small few-shot set
    # stands in for the source set too.
    demos = to_device(load_dataset(rec["data"], rec["domain"], rec["level"], "fewshot",
                                   rec["target"]))
    one = jax.eval_shape(method.init_policy, jax.tree.map(lambda x: x[0], params), demos, demos)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct((runs,) + x.shape, x.dtype), one)
    with ocp.StandardCheckpointer() as ckpt:
        policy = ckpt.restore(os.path.abspath(os.path.join(fewshot_dir, "policy")), abstract)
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
