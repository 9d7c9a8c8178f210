"""Table 2 (the paper's online RL, speed domain): the runs of each method and the table.

For each method of Table 2 (BC+SAC, SPiRL-c and DuSkill; registry names ``bc``,
``spirl-c``, ``duskill``), :func:`run_method` pretrains it on each level's training set
(or reuses a Table-1 output folder's pretrained models) and runs every online run
(levels x few-shot targets x seeds, and x every combination of a ``sweep`` of per-run SAC
settings, the same seeds in each) side by side in one program of
:mod:`duskill_mjx.online` through the host driver :func:`train.online.run_online`, each
run warmed up on one trajectory of its target's few-shot set and trained by the method's
``online_agent``; its record goes to ``online/<method>/result.json``. :func:`run_table2`
runs every method of a :class:`train.table2_config.Table2Config` and writes the table
(:mod:`train.table2_report`). Both resume from the checkpoints in their output folder;
the ``online`` and ``table2`` commands are :mod:`train.cli_online`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

import envs
from duskill_base.distributed import on_main
from duskill_base.files import jsonable, write_text
from duskill_base.provenance import loaded_code
from duskill_mjx.data import stack_datasets, to_device
from duskill_mjx.method import Method
from duskill_mjx.online import make_train
from duskill_mjx.online_state import RunInputs
from duskill_mjx.sac import sac_hyper
from experts.manifest import load_dataset
from train.cells import load_models
from train.online import run_online
from train.pretrain import PretrainConfig, data_identity, pretrain
from train.table2_config import Table2Config, level_targets, sweep_variants
from train.table2_report import load_records, summarize, table2_method, write_table2


def _pretrained(cfg: Table2Config, name: str, method: Method, log) -> Any:
    """The method's pretrained params (L x seeds, ...) for cfg.levels, level-major."""
    if cfg.models:
        parts = []
        for lv in cfg.levels:
            part = load_models(cfg.models, name, cfg.domain, lv, method)
            seeds = jax.tree.leaves(part)[0].shape[0]
            if seeds != cfg.seeds:
                raise ValueError(f"the {name} models of {cfg.domain}/{lv} in {cfg.models} have "
                                 f"{seeds} seeds; this run asks for seeds={cfg.seeds}")
            parts.append(part)
            log(f"[{method.name}] pretrained params of {cfg.domain}/{lv} from {cfg.models}")
        return jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
    data = [to_device(load_dataset(cfg.data, cfg.domain, lv, "train")) for lv in cfg.levels]
    pcfg = PretrainConfig(steps=cfg.pretrain_steps, chunk=cfg.pretrain_chunk, seeds=cfg.seeds,
                          seed=cfg.seed,
                          checkpoint_dir=os.path.join(cfg.out, "pretrain", name, "checkpoints"))
    steps = cfg.pretrain_steps or method.config.num_steps
    log(f"[{method.name}] pretraining {len(data)} level(s) x {cfg.seeds} seed(s), {steps} steps")
    state, _ = pretrain(method, stack_datasets(data, method.horizon), pcfg,
                        log=lambda m: log(f"[{method.name}] pretrain {m}"),
                        data_id=data_identity(cfg.data, cfg.domain, cfg.levels))
    return state.params


def _demo_stack(cfg: Table2Config, targets: dict, horizon: int):
    """(DatasetStack of one trajectory per (level, target, seed), run descriptions)."""
    demos, runs = [], []
    for li, lv in enumerate(cfg.levels):
        for ti, t in enumerate(targets[lv]):
            full = to_device(load_dataset(cfg.data, cfg.domain, lv, "fewshot", t.name))
            n = int(full.lengths.shape[0])
            for s in range(cfg.seeds):
                j = s % n  # the single warm-up trajectory: a different one per seed if there are
                demos.append(jax.tree.map(lambda x: x[j:j + 1], full))
                runs.append(dict(level=lv, level_index=li, target=t.name,
                                 sequence=t.sequence, omega=list(t.omega), seed=cfg.seed + s,
                                 demo_trajectory=j))
    return stack_datasets(demos, horizon), runs


def run_method(cfg: Table2Config, name: str, log: Callable[[str], None] = print) -> dict:
    """All online runs of one method (levels x targets x seeds, one program); writes and
    returns its record (``online/<method>/result.json``).

    Raises:
      ValueError: a method without an online variant (``Method.online_agent`` None).
    """
    method = table2_method(cfg, name)
    if method.online_agent is None:
        raise ValueError(f"method {name!r} has no online (SAC) variant")
    agent = method.online_agent(sample_steps=cfg.online.sample_steps)
    targets = level_targets(cfg)
    t0 = time.perf_counter()
    params = _pretrained(cfg, name, method, log)
    pretrain_s = time.perf_counter() - t0
    demos, base_info = _demo_stack(cfg, targets, method.horizon)
    variants = sweep_variants(cfg)
    # variant-major: run v * n + i is variant v of (level, target, seed) i, whose warm-up
    # trajectory and PRNG key are the same in every variant (a paired comparison)
    n = len(base_info)
    run_info = [dict(r, **({"variant": label, "sweep": values} if cfg.sweep else {}))
                for label, values in variants for r in base_info]
    R = len(run_info)
    index = np.asarray([r["level_index"] * cfg.seeds + (r["seed"] - cfg.seed) for r in run_info])
    env_params = envs.stack_params([envs.make_params(r["sequence"], cfg.domain, r["omega"])
                                    for r in run_info])
    per_variant = [sac_hyper(agent, dataclasses.replace(cfg.online.sac, **values))
                   for _, values in variants]
    hypers = [h for h in per_variant for _ in base_info]
    runs = RunInputs(params=jax.tree.map(lambda x: jnp.asarray(x)[index], params),
                     env_params=env_params,
                     demo_index=jnp.asarray(np.arange(R) % n, jnp.int32),
                     hyper=jax.tree.map(lambda *x: jnp.stack(x), *hypers))
    keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(r["seed"]), 1 + i % n)
                      for i, r in enumerate(run_info)])
    env = envs.MultiStageEnv()
    # the replay's windows fit the longest critic target of the variants
    n_window = max(int(h.n_step) for h in per_variant)
    trainer = make_train(cfg.online, env, method, agent, demos, n_window=n_window)
    sch = trainer.schedule
    log(f"[{method.name}] {R} online runs in one program on {jax.devices()[0].device_kind}: "
        f"{cfg.online.num_envs} envs each, {sch.num_chunks} chunks x "
        f"{sch.iterations_per_chunk} iterations x {sch.env_steps_per_iteration} env steps, "
        f"{sch.updates_per_iteration} updates per iteration")
    identity = {"method": name, "model": dataclasses.asdict(method.config),
                "runs": run_info, "domain": cfg.domain, "pretrain_steps": cfg.pretrain_steps,
                "models": cfg.models, "sweep": jsonable(cfg.sweep)}
    t1 = time.perf_counter()
    _, logs = run_online(
        trainer, keys, runs, checkpoint_dir=os.path.join(cfg.out, "online", name, "checkpoints"),
        checkpoint_every=cfg.checkpoint_every, identity=identity,
        log=lambda m: log(f"[{method.name}] {m}"), groups=_log_groups(run_info))
    online_s = time.perf_counter() - t1
    record = summarize(cfg, name, method, run_info, logs)
    commit, source = loaded_code()
    record.update(pretrain_steps=cfg.pretrain_steps or method.config.num_steps,
                  # online: the run's whole wall time over every call that trained it
                  # (a resumed run's counts the calls before this one); online_this_call:
                  # this call's alone (a finished checkpoint's reload, say)
                  wall_s=dict(pretrain=pretrain_s,
                              online=logs[0]["run_wall_s"] if logs else online_s,
                              online_this_call=online_s,
                              online_first_chunk=logs[1]["wall_s"] if len(logs) > 1 else None),
                  device=jax.devices()[0].device_kind, schedule=sch._asdict(),
                  online=jsonable(dataclasses.asdict(cfg.online)),
                  config={"method": method.name, **jsonable(dataclasses.asdict(method.config))},
                  commit=commit, source=source, logs=logs)
    # process 0 writes (every process holds the same record); the others wait for it
    on_main(f"table2-record-{name}", lambda: write_text(
        os.path.join(cfg.out, "online", name, "result.json"), json.dumps(record, indent=1)))
    return record


def _log_groups(run_info: list) -> list[tuple[str, list[int]]]:
    """(label, run indices) of each (sweep variant, level), in run order, for the log."""
    groups: dict[str, list[int]] = {}
    for i, r in enumerate(run_info):
        label = f"{r['variant']}, {r['level']}" if "variant" in r else r["level"]
        groups.setdefault(label, []).append(i)
    return list(groups.items())


def run_table2(cfg: Table2Config, log: Callable[[str], None] = print, records=()) -> dict:
    """Every method of ``cfg`` (one program each), then the table, curves and record.
    ``records``: paths of finished methods' records made elsewhere (:func:`load_records`),
    used instead of computing those methods."""
    t0 = time.perf_counter()
    given = load_records(cfg, records)
    for k, r in given.items():
        log(f"[{r['method']}] record of {r['device']} from {r['_path']}")
    done = [given[m.lower()] if m.lower() in given else run_method(cfg, m.lower(), log)
            for m in cfg.methods]
    wall_s = time.perf_counter() - t0
    return on_main("table2-report", lambda: write_table2(cfg, done, wall_s))


__all__ = ["run_method", "run_table2"]
