"""Few-shot imitation tables (the paper's Tables 1 and 3): pretrain, fine-tune, evaluate.

A *cell* is (method, domain, level). For each method, every missing cell is computed in
one pass of three jitted programs:

1. pretraining: one run per (cell, seed) on the level's source (train) datasets, all
   runs vmapped (:mod:`train.pretrain`);
2. few-shot fine-tuning: one run per (cell, target configuration, seed) on that
   target's 3-trajectory set, from the cell's pretrained run of that seed
   (:func:`duskill_mjx.fewshot.make_fewshot_trainer`);
3. evaluation: ``episodes`` randomized episodes per few-shot run in the target's
   configuration (:func:`duskill_mjx.evaluate.make_method_evaluator`).

A cell's score per seed is the mean stages completed (0..4) over its targets and
episodes; the table shows the mean and the (population) std over seeds, as Table 1.
Finished cells are cached as ``cells/<method>/<domain>_<level>.json`` under the output
folder and skipped on a rerun (delete one to recompute it); pretrained parameters are
kept under ``models/`` for the embedding figure and online RL (:mod:`train.cells`). The
table files are :mod:`train.table_report`'s. Each method's logs, written as the pass goes,
are under ``logs/<method>/`` (:func:`log_folder`; ``tensorboard --logdir OUT/logs``).
"""

from __future__ import annotations

import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

import envs
from duskill_base.distributed import on_main
from duskill_base.files import write_json
from duskill_base.provenance import loaded_code
from duskill_base.runlog import LOG_NAME, RunLog, read_jsonl
from duskill_mjx.data import device_dataset_spec, stack_datasets, to_device
from duskill_mjx.evaluate import (
    EvalConfig,
    evaluate_runs,
    evaluation_program_ahead,
    stage_breakdown,
    stage_outcomes,
    summarize_outcomes,
)
from duskill_mjx.fewshot import FewShotConfig, init_policies, make_fewshot_trainer
from duskill_mjx.methods import make_method, method_names
from envs.tasks import parse_domain
from experts import suite
from experts.dataset_format import Trajectories
from experts.manifest import load_dataset, read_manifest
from train import paper_results
from train.cells import (
    CELL_FORMAT,
    cell_config,
    cell_path,
    cell_protocol,
    check_cached_cell,
    load_cell,
    load_models,
    models_info,
    pretrain_identity,
    save_models,
)
from train.embeddings import embedding_report
from train.pretrain import PretrainConfig, pretrain
from train.table_config import TableConfig, table_method
from train.table_report import write_tables


def pretrain_cells(cfg: TableConfig, name: str, method, cells: list[tuple[str, str]],
                   train_sets: list, log: Callable[[str], None] = print):
    """The pretrained parameters of ``cells`` for method ``name``: leaves (cells x seeds,
    ...), cell-major; and per cell a dict (identity, pretrained_by, final_loss, wall_s).

    A cell whose models this method or another of the same pretraining (a twin) keeps
    under ``cfg.out/models/`` with an equal :func:`~train.cells.pretrain_identity` is loaded from
    there: SPiRL-c* from SPiRL-c's and the other way round, and a cell whose pass was cut
    off after its pretraining (or whose cell file was deleted) from its own. The others
    are pretrained in one program. Every cell's models and their record are kept under
    this method's name before the few-shot step, for the embedding figure, online RL and
    later twins; delete a cell's models folder to pretrain it again.
    """
    seeds = cfg.seeds
    manifest = read_manifest(cfg.data)
    identities = [pretrain_identity(cfg, name, method, d, lv, manifest) for d, lv in cells]
    same = identities[0]["pretrain"]
    holders = [name.lower()] + [m for m in method_names() if m != name.lower()
                                and (make_method(m).pretrain_name or m) == same]
    info, pieces, source = {}, {}, {}
    for c, (d, lv) in enumerate(cells):
        for holder in holders:
            kept = models_info(cfg.out, holder, d, lv)
            if kept is not None and kept["identity"] == identities[c]:
                t0 = time.perf_counter()
                pieces[c] = load_models(cfg.out, holder, d, lv, method)
                info[c] = dict(identity=identities[c], pretrained_by=kept["pretrained_by"],
                               final_loss=kept["final_loss"], wall_s=time.perf_counter() - t0)
                source[c] = holder
                log(f"[{method.name}] {d}/{lv}: the pretrained models kept by {holder} "
                    "(the same pretraining)")
                break
    own = [c for c in range(len(cells)) if c not in pieces]
    if own:
        t0 = time.perf_counter()
        steps = identities[0]["steps"]
        chunk = min(cfg.chunk, steps)
        if steps % chunk:
            raise ValueError(f"pretrain_steps {steps} is not a multiple of chunk {chunk}")
        log(f"[{method.name}] pretraining {len(own)} cell(s) x {seeds} seed(s), {steps} steps")
        state, plogs = pretrain(method, stack_datasets([train_sets[c] for c in own],
                                                       method.horizon),
                                PretrainConfig(steps=steps, chunk=chunk, seeds=seeds,
                                               seed=cfg.seed),
                                log=lambda m: log(f"[{method.name}] {m}"),
                                log_dir=os.path.join(log_folder(cfg.out, name), "pretrain"))
        params = jax.block_until_ready(state.params)  # leading axis: cell-major, then seed
        wall = time.perf_counter() - t0
        loss = np.asarray(plogs[-1]["loss"]) if plogs else None
        # The first chunk's time holds the program's compile; the median of the others is
        # one chunk's steady cost (the cell's wall_s shows which of the two dominates).
        chunk_s = np.diff([0.0] + [r["wall_s"] for r in plogs])
        split = dict(first_chunk_s=float(chunk_s[0]) if len(chunk_s) else None,
                     chunk_s=float(np.median(chunk_s[1:])) if len(chunk_s) > 1 else None)
        for i, c in enumerate(own):
            pieces[c] = jax.tree.map(lambda x: x[i * seeds:(i + 1) * seeds], params)
            info[c] = dict(identity=identities[c], pretrained_by=name.lower(), wall_s=wall,
                           final_loss=None if loss is None else float(
                               np.mean(loss[i * seeds:(i + 1) * seeds])), **split)
    for c, (d, lv) in enumerate(cells):
        if source.get(c) != name.lower():  # (its own kept models stay as they are)
            save_models(cfg.out, name, d, lv, pieces[c],  # (gathered to the hosts there)
                        dict(info[c], method=name.lower(), seeds=seeds))
    params = jax.tree.map(lambda *xs: jnp.concatenate(xs), *[pieces[c] for c in range(len(cells))])
    return params, [info[c] for c in range(len(cells))]


def fit_fewshot_runs(method, fewshot: FewShotConfig, params, runs: list[dict], demo_sets,
                     sources, keys):
    """Few-shot fine-tuning of ``runs`` (dicts with "pretrain_run", an index into the leading
    axis of ``params``, and "demo", an index into ``demo_sets``, host Trajectories) in one
    program; ``sources``: each run's source DeviceDataset (or None); ``keys``: (R, 2).
    Returns (params per run, fine-tuned policies, few-shot metrics), leading axis R."""
    demo_dev = [to_device(t) for t in demo_sets]
    pretrain_run = [r["pretrain_run"] for r in runs]
    policy = init_policies(method, params, pretrain_run, [demo_dev[r["demo"]] for r in runs],
                           sources)
    run_params = jax.tree.map(lambda x: x[np.asarray(pretrain_run)], params)
    train = make_fewshot_trainer(method, stack_datasets(demo_sets, method.horizon), fewshot)
    policy, metrics = jax.block_until_ready(train(
        run_params, policy, jnp.asarray([r["demo"] for r in runs], jnp.int32), keys))
    return run_params, policy, metrics


def run_id(domain: str, level: str, target: int, seed: int) -> int:
    """A few-shot run's identity as one int (for its PRNG keys): its cell, the index of
    its target among the level's and its seed."""
    return ((parse_domain(domain) * len(suite.LEVELS) + suite.LEVELS.index(level)) * 64
            + target) * 1024 + seed


def run_keys(cfg: TableConfig, ids) -> tuple[jax.Array, jax.Array]:
    """The PRNG keys of the few-shot runs of identities ``ids`` (:func:`run_id`, R of
    them): their fine-tuning's, (R, 2), and their evaluation episodes', (R, E, 2) with
    E = ``cfg.episodes``. Keys come from each run's identity, not its position in a pass,
    so a cell's result does not depend on which other cells were computed with it."""
    ids = jnp.asarray(ids)
    fkeys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 1), i))(ids)
    ekeys = jax.vmap(lambda i: jax.random.split(
        jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 2), i), cfg.episodes))(ids)
    return fkeys, ekeys


def run_shapes(method, runs: list[dict], demo_sets, train_sets):
    """The shapes and dtypes (``jax.ShapeDtypeStruct`` leaves, leading axis R = runs) of
    the parameters and fine-tuned policies that the evaluation of ``runs`` will take: the
    method's fresh parameters (pretraining keeps their structure) and its initial policy
    (the few-shot step keeps its structure), traced, not computed."""
    one = jax.eval_shape(method.init, jax.random.PRNGKey(0))
    policy = jax.eval_shape(method.init_policy, one,
                            device_dataset_spec(demo_sets[runs[0]["demo"]]),
                            device_dataset_spec(train_sets[runs[0]["cell"]]))
    lead = lambda tree: jax.tree.map(
        lambda x: jax.ShapeDtypeStruct((len(runs),) + x.shape, x.dtype), tree)
    return lead(one), lead(policy)


def run_method(cfg: TableConfig, name: str, cells: list[tuple[str, str]],
               log: Callable[[str], None] = print) -> list[dict]:
    """Computes ``cells`` ((domain, level) pairs) of one method; returns the cell records."""
    method = table_method(cfg, name)
    env = envs.MultiStageEnv()
    device = jax.devices()[0].device_kind
    seeds = cfg.seeds

    # --- 0. the runs, their tasks and keys: one few-shot run per (cell, target, seed) ---
    manifest = read_manifest(cfg.data)
    train_sets = [load_dataset(cfg.data, d, lv, "train") for d, lv in cells]
    targets = {lv: suite.configs(lv, "fewshot") for _, lv in cells}
    runs, demo_sets, tasks = [], [], []
    for c, (d, lv) in enumerate(cells):
        for j, target in enumerate(targets[lv]):
            demo_sets.append(load_dataset(cfg.data, d, lv, "fewshot", target))
            for s in range(seeds):
                runs.append(dict(cell=c, target=j, seed=s, demo=len(demo_sets) - 1,
                                 pretrain_run=c * seeds + s))
                tasks.append(envs.make_params(target.sequence, d, list(target.omega)))
    fkeys, ekeys = run_keys(cfg, [run_id(*cells[r["cell"]], r["target"], r["seed"])
                                  for r in runs])
    E = cfg.episodes
    tasks = envs.stack_params(tasks)
    # The evaluation program depends on shapes alone, known now: it compiles on a thread
    # beside the pretraining and few-shot (about a minute per method on an H100).
    eval_config = EvalConfig(max_steps=cfg.max_steps)
    program = evaluation_program_ahead(
        env, method, *run_shapes(method, runs, demo_sets, train_sets), tasks, ekeys,
        eval_config)

    # --- 1. pretraining: one run per (cell, seed), unless its models are kept -----------
    params, pretrained = pretrain_cells(cfg, name, method, cells, train_sets, log)
    if method.name == "DuSkill" and cfg.embeddings:
        _embeddings(cfg, method, cells, train_sets, params, log)

    # --- 2. few-shot ----------------------------------------------------------------
    t0 = time.perf_counter()
    source_dev = [to_device(t) for t in train_sets]
    run_params, policy, fmetrics = fit_fewshot_runs(
        method, cfg.fewshot, params, runs, demo_sets,
        [source_dev[r["cell"]] for r in runs], fkeys)
    del source_dev
    fewshot_s = time.perf_counter() - t0
    log(f"[{method.name}] few-shot: {len(runs)} runs x {cfg.fewshot.steps} steps in "
        f"{fewshot_s:.1f} s")

    # --- 3. evaluation: E episodes per few-shot run ----------------------------------
    t0 = time.perf_counter()
    eval_times = {}
    final = evaluate_runs(env, method, run_params, policy, tasks, ekeys, eval_config,
                          times=eval_times, program=program)
    final = jax.device_get(final)  # one host copy: every cell's counts below index it
    completed = np.asarray(final.completed).sum(-1)  # (R, E)
    outcomes = stage_outcomes(final, env.config.domain)  # why stages failed, (R, E[, 4])
    nonfinite = int(np.asarray(final.nonfinite).sum())
    eval_s = time.perf_counter() - t0
    log(f"[{method.name}] evaluation: {len(runs)} x {E} episodes in {eval_s:.1f} s (waiting "
        f"for its program {eval_times['compile_s']:.1f} s, episodes {eval_times['run_s']:.1f} s)")

    # --- records ----------------------------------------------------------------------
    records = []
    commit, source = loaded_code()
    fm = {k: np.asarray(v) for k, v in fmetrics.items()}
    for c, (d, lv) in enumerate(cells):
        mine = [i for i, r in enumerate(runs) if r["cell"] == c]
        per_seed = [float(completed[[i for i in mine if runs[i]["seed"] == s]].mean())
                    for s in range(seeds)]
        per_target = {targets[lv][j].name: float(completed[[i for i in mine
                                                             if runs[i]["target"] == j]].mean())
                      for j in range(len(targets[lv]))}
        paper = paper_results.fewshot(name.lower(), d, lv)
        rec = dict(
            format=CELL_FORMAT, method=method.name, key=name.lower(), domain=d, level=lv,
            mean=float(np.mean(per_seed)), std=float(np.std(per_seed)), per_seed=per_seed,
            per_target=per_target,
            all_four=float(np.mean(completed[mine] == 4)),
            paper=None if paper is None else dict(mean=paper[0], std=paper[1]),
            seeds=seeds, pretrain_steps=pretrained[c]["identity"]["steps"],
            # what a later run checks before it reuses this cell (check_cached_cell)
            **cell_protocol(cfg, name, method, d, lv, manifest),
            fewshot_loss={k: float(v[mine].mean()) for k, v in fm.items()},
            pretrain_final_loss=pretrained[c]["final_loss"],
            pretrained_by=pretrained[c]["pretrained_by"],
            nonfinite_episodes=nonfinite,
            outcomes=summarize_outcomes(outcomes, d == "energy", mine),
            stages=stage_breakdown(final, mine),  # which stages failed, by omega / sub-task
            config=cell_config(method),
            device=device, cells_in_pass=len(cells),
            # pretrain_*: this pass's whole pretraining program (all its cells), the first
            # chunk (with its compile) and a later one's median; absent for loaded models
            wall_s=dict(pretrain=pretrained[c]["wall_s"], fewshot=fewshot_s, evaluate=eval_s,
                        evaluate_compile=eval_times["compile_s"],
                        **{f"pretrain_{k}": pretrained[c][k] for k in ("first_chunk_s", "chunk_s")
                           if pretrained[c].get(k) is not None}),
            commit=commit, source=source)
        on_main(f"cell {name} {d}/{lv}", lambda: write_json(cell_path(cfg.out, name, d, lv), rec))
        records.append(rec)
        o = rec["outcomes"]
        log(f"[{method.name}] {d}/{lv}: {rec['mean']:.2f} +- {rec['std']:.2f}"
            + ("" if paper is None else f" (paper {paper[0]:.2f} +- {paper[1]:.2f})")
            + f"; per episode: {o['reached']:.2f} reached, {o['over_constraint']:.2f} over the "
            f"constraint, {o['timed_out']:.2f} timed out"
            + (f", energy / capacity {o['energy_over_capacity_median']:.2f} (median)"
               if o.get("energy_over_capacity_median") is not None else ""))
        by_omega = rec["stages"]["by_omega"]
        log(f"[{method.name}] {d}/{lv}: stages completed by omega: " + ", ".join(
            f"{w} {g['completed'] / g['stages']:.2f}" for w, g in by_omega.items()))
    _log_cells(cfg, name, records)
    return records


def log_folder(out: str, method: str) -> str:
    """A method's log folder of a table run: ``pretrain/`` (the pretraining's log.jsonl and
    TensorBoard events, per chunk) and ``cells/`` (each cell's few-shot losses and scores)."""
    return os.path.join(out, "logs", method.lower())


def _cell_scalars(row: dict) -> dict:
    cell = row["cell"]
    out = {f"eval/{cell}/{k}": row[k] for k in ("mean", "std", "all_four")}
    out.update({f"fewshot/{cell}/{k}": v for k, v in row["fewshot_loss"].items()})
    return out


def _log_cells(cfg: TableConfig, name: str, records: list[dict]) -> None:
    """Adds the cells of ``records`` to the method's cell log (``log.jsonl`` and TensorBoard
    scalars ``eval/<domain>_<level>/mean``, ``fewshot/<domain>_<level>/last_loss``, ... at
    the few-shot step count), replacing earlier rows of the same cells."""
    folder = os.path.join(log_folder(cfg.out, name), "cells")
    rows = [dict(cell=f"{r['domain']}_{r['level']}", step=cfg.fewshot.steps, mean=r["mean"],
                 std=r["std"], all_four=r["all_four"], per_seed=r["per_seed"],
                 fewshot_loss=r["fewshot_loss"]) for r in records]
    new = {r["cell"] for r in rows}
    kept = [r for r in read_jsonl(os.path.join(folder, LOG_NAME)) if r.get("cell") not in new]
    with RunLog(folder, kept, scalars=_cell_scalars, step=lambda r: r["step"]) as runlog:
        for r in rows:
            runlog.append(r)


def _embeddings(cfg: TableConfig, method, cells, train_sets, params, log) -> None:
    """The embedding figure and probes of each cell's first seed (levels with several
    omegas only: the source level's omega is 4 everywhere)."""
    for c, (d, lv) in enumerate(cells):
        if lv == "source":
            continue
        out = os.path.join(cfg.out, "embeddings", f"{d}_{lv}")
        try:
            rep = embedding_report(method.config, jax.tree.map(lambda x: x[c * cfg.seeds], params),
                                   to_device(train_sets[c]), out, key=jax.random.PRNGKey(cfg.seed),
                                   title=f"{method.name}, {d} / {lv} source datasets",
                                   overwrite=True)
            log(f"[{method.name}] embeddings {d}/{lv}: " + ", ".join(
                f"{k} {v:.2f}" for k, v in rep.items() if isinstance(v, float)))
        except Exception as e:  # a figure must not cost the table its cells
            log(f"[{method.name}] embeddings {d}/{lv} failed: {type(e).__name__}: {e}")


def first_trajectories(traj, k: int):
    """The first ``k`` trajectories of a Trajectories (every field's leading axis is N)."""
    if not 1 <= k <= traj.num_trajectories:
        raise ValueError(f"asked for {k} trajectories of a set of {traj.num_trajectories}")
    return Trajectories(**{f: v[:k] for f, v in traj.arrays().items()})


def fewshot_curve(cfg: TableConfig, name: str, domain: str, level: str, shots_data: str,
                  shots=(1, 3, 5, 10, 20), log: Callable[[str], None] = print) -> dict:
    """Few-shot sample efficiency (the paper's figure, 1 to 20 trajectories).

    From the cell's pretrained models (computed first if missing), fine-tunes on the first
    k trajectories of each target's few-shot set in ``shots_data`` (a dataset root made
    with ``duskill-mjx datasets --splits fewshot --fewshot-per-config 20``) for every k,
    target and seed in one program, evaluates, and returns {k: (mean, std over seeds)}.
    """
    method = table_method(cfg, name)
    if load_cell(cfg.out, name, domain, level) is None:
        run_method(cfg, name, [(domain, level)], log)
    params = load_models(cfg.out, name, domain, level, method)
    seeds = jax.tree.leaves(params)[0].shape[0]
    targets = suite.configs(level, "fewshot")
    full = [load_dataset(shots_data, domain, level, "fewshot", t) for t in targets]
    source_set = to_device(load_dataset(cfg.data, domain, level, "train"))
    runs, demo_sets = [], []
    for k in shots:
        for j, t in enumerate(targets):
            demo_sets.append(first_trajectories(full[j], k))
            for s_ in range(seeds):
                runs.append(dict(k=k, target=j, seed=s_, demo=len(demo_sets) - 1,
                                 pretrain_run=s_))
    t0 = time.perf_counter()
    fkeys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 3), i))(
        jnp.arange(len(runs)))
    run_params, policy, _ = fit_fewshot_runs(method, cfg.fewshot, params, runs, demo_sets,
                                             [source_set] * len(runs), fkeys)
    E = cfg.episodes
    tasks = envs.stack_params([envs.make_params(targets[r["target"]].sequence, domain,
                                                list(targets[r["target"]].omega)) for r in runs])
    ekeys = jax.random.split(jax.random.PRNGKey(cfg.seed + 4), len(runs) * E).reshape(
        len(runs), E, -1)
    completed = np.asarray(evaluate_runs(envs.MultiStageEnv(), method, run_params, policy,
                                         tasks, ekeys, EvalConfig(max_steps=cfg.max_steps)
                                         ).completed).sum(-1)
    curve = {}
    for k in shots:
        per_seed = [float(completed[[i for i, r in enumerate(runs)
                                     if r["k"] == k and r["seed"] == s_]].mean())
                    for s_ in range(seeds)]
        curve[k] = (float(np.mean(per_seed)), float(np.std(per_seed)))
        log(f"[{method.name}] {domain}/{level} with {k} trajectories: "
            f"{curve[k][0]:.2f} +- {curve[k][1]:.2f}")
    commit, source = loaded_code()
    return dict(method=method.name, domain=domain, level=level, seeds=seeds,
                episodes_per_target_and_seed=E, curve=curve,
                wall_s=time.perf_counter() - t0, device=jax.devices()[0].device_kind,
                commit=commit, source=source)


def missing_cells(cfg: TableConfig) -> dict[str, list[tuple[str, str]]]:
    """Each method's (domain, level) cells that ``cfg.out`` does not hold yet, after checking
    every cached one (:func:`check_cached_cell`) and the dataset root: what
    :func:`run_table` computes. The CLI calls it first, so that a refusal is a plain error.

    Raises:
      ValueError: a corrupt or foreign cell, or one computed otherwise; FileNotFoundError /
        ValueError: a missing or corrupt dataset root.
    """
    manifest = read_manifest(cfg.data)
    missing = {}
    for method in cfg.methods:
        built = table_method(cfg, method)
        missing[method] = []
        for d in cfg.domains:
            for lv in cfg.levels:
                cell = load_cell(cfg.out, method, d, lv)
                if cell is None:
                    missing[method].append((d, lv))
                else:
                    check_cached_cell(cell, cfg, method, built, d, lv, manifest)
    return missing


def run_table(cfg: TableConfig, log: Callable[[str], None] = print,
              name: str = "table1") -> dict:
    """Computes the missing cells of every method, then writes ``OUT/<name>.*``."""
    t0 = time.perf_counter()
    missing = missing_cells(cfg)
    for method in cfg.methods:
        if not missing[method]:
            log(f"[{method}] all {len(cfg.domains) * len(cfg.levels)} cells cached")
            continue
        run_method(cfg, method, missing[method], log)
    return write_tables(cfg, wall_s=time.perf_counter() - t0, name=name)


__all__ = ["fewshot_curve", "first_trajectories", "fit_fewshot_runs", "missing_cells",
           "pretrain_cells", "run_id", "run_keys", "run_method", "run_shapes", "run_table"]
