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
kept under ``models/`` for the embedding figure and online RL.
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

import envs
from duskill_base.files import jsonable, read_json, write_json, write_text
from duskill_base.provenance import loaded_code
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
from duskill_mjx.methods import TABLE1_METHODS, make_method, method_names
from envs.tasks import DOMAINS, parse_domain
from experts import suite
from experts.manifest import load_dataset, read_manifest
from train import paper_results
from train.pretrain import PretrainConfig, pretrain

CELL_FORMAT = "duskill-mjx-cell-v1"


@dataclasses.dataclass(frozen=True)
class TableConfig:
    """What a table run computes. Defaults: the paper's protocol (3 seeds, 1e5 steps)."""

    data: str  # dataset root (``duskill-mjx datasets``)
    out: str  # output folder: cells/, models/, table files
    methods: tuple[str, ...] = ("duskill",)
    domains: tuple[str, ...] = DOMAINS
    levels: tuple[str, ...] = suite.LEVELS
    seeds: int = 3  # paper: 3 random seeds
    episodes: int = 10  # ours: evaluation episodes per (target, seed): 30 per cell and seed
    pretrain_steps: Optional[int] = None  # None: the method's num_steps (paper: 1e5)
    chunk: int = 5000  # pretraining steps per jitted chunk (logging at its edges)
    fewshot: FewShotConfig = FewShotConfig()
    max_steps: Optional[int] = None  # evaluation episode cap; None: the env's 3000
    seed: int = 0
    method_overrides: tuple = ()  # ((method, {factory kwargs}), ...), e.g. a config
    embeddings: bool = True  # DuSkill: embedding figure + probes per non-source cell

    def __post_init__(self):
        known = method_names()
        for m in self.methods:
            if m.lower() not in known:
                raise ValueError(f"unknown method {m!r}; known: {', '.join(known)}")
        for d in self.domains:
            parse_domain(d)
        for lv in self.levels:
            suite.parse_level(lv)
        if not (self.methods and self.domains and self.levels):
            raise ValueError("TableConfig needs at least one method, domain and level")
        for name in ("seeds", "episodes", "chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"TableConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.pretrain_steps is not None and self.pretrain_steps < 1:
            raise ValueError(f"TableConfig.pretrain_steps must be >= 1, got "
                             f"{self.pretrain_steps}")


def cell_path(out: str, method: str, domain: str, level: str) -> str:
    return os.path.join(out, "cells", method.lower(), f"{domain}_{level}.json")


def load_cell(out: str, method: str, domain: str, level: str) -> Optional[dict]:
    """The cached cell, or None. A corrupt or foreign file raises ValueError naming it."""
    path = cell_path(out, method, domain, level)
    cell = read_json(path, "delete it to recompute the cell")
    if cell is None:
        return None
    if cell.get("format") != CELL_FORMAT:
        raise ValueError(f"{path} is not a {CELL_FORMAT} cell; delete it to recompute")
    return cell


def cell_config(method) -> dict:
    """What a cell records of its method: the table name and every config field, as JSON
    reads them back."""
    return json.loads(json.dumps({"method": method.name,
                                  **jsonable(dataclasses.asdict(method.config))}))


def check_cached_config(cell: dict, method, path: str) -> None:
    """Refuses a cached cell computed under another config of its method (another
    ``--config``, or a default changed since), naming the fields that differ. Cells that
    record no config (none of the project's own) pass.

    Raises:
      ValueError: the recorded config differs from ``method``'s.
    """
    kept = cell.get("config")
    if kept is None:
        return
    now = cell_config(method)
    was = lambda d, k: d.get(k, "<absent>")
    diff = sorted(k for k in set(kept) | set(now) if was(kept, k) != was(now, k))
    if diff:
        shown = ", ".join(f"{k}: cached {was(kept, k)!r}, now {was(now, k)!r}" for k in diff)
        raise ValueError(f"{path} was computed with another config of {method.name} ({shown}); "
                         "use another --out, or delete the cell to recompute it")


def _protocol_parts(cfg: TableConfig, name: str, method, domain: str, level: str,
                    manifest: dict) -> dict:
    """:func:`cell_protocol`'s fields, each as a function that computes it (a check asks
    only for the fields a cached cell records)."""
    from experts.manifest import find_entry

    return dict(
        pretrain_identity=lambda: pretrain_identity(cfg, name, method, domain, level, manifest),
        episodes_per_target_and_seed=lambda: cfg.episodes,
        max_steps=lambda: cfg.max_steps,
        fewshot=lambda: dataclasses.asdict(cfg.fewshot),
        fewshot_data=lambda: {t.name: find_entry(manifest, domain, level, "fewshot", t)["sha256"]
                              for t in suite.configs(level, "fewshot")})


def cell_protocol(cfg: TableConfig, name: str, method, domain: str, level: str,
                  manifest: dict) -> dict:
    """What a cell's numbers depend on beside its method's config, as its record keeps them
    (JSON values): the pretraining identity (program, config, steps, seeds, first seed,
    training set), the evaluation episodes per target and seed and their cap
    (``max_steps``, None: the env's), the few-shot schedule, and the sha256 of each
    target's few-shot set (``fewshot_data``)."""
    parts = _protocol_parts(cfg, name, method, domain, level, manifest)
    return {k: jsonable(f()) for k, f in parts.items()}


def check_cached_cell(cell: dict, cfg: TableConfig, name: str, method, domain: str,
                      level: str, manifest: dict) -> None:
    """Refuses a cached cell that this run would not compute the same way: another config
    of its method (:func:`check_cached_config`), or another :func:`cell_protocol` (a
    ``--seeds``, ``--seed``, ``--episodes``, ``--pretrain-steps``, ``--max-steps``, few-shot
    setting or dataset other than the cell's), naming what differs. A field the cell does
    not record (cells of older commits lack ``max_steps`` and ``fewshot_data``) is not
    compared.

    Raises:
      ValueError: the cell was computed otherwise.
    """
    path = cell_path(cfg.out, name, domain, level)
    check_cached_config(cell, method, path)
    parts = _protocol_parts(cfg, name, method, domain, level, manifest)
    now = {k: jsonable(f()) for k, f in parts.items() if k in cell}
    diff = sorted(k for k in now if cell[k] != now[k])
    if diff:
        shown = "; ".join(f"{k}: cached {cell[k]!r}, now {now[k]!r}" for k in diff)
        raise ValueError(f"{path} was computed under other settings ({shown}); use another "
                         "--out, or delete the cell to recompute it")


def parse_config_overrides(items, methods) -> tuple:
    """((method, {"config": config}), ...) from ``--config METHOD.FIELD=VALUE`` items, each
    method's paper config with the fields replaced (and validated by its __post_init__).
    A value is read as the field's current type (int, float, bool, str); "none" gives None.

    Raises:
      ValueError: an item not METHOD.FIELD=VALUE, a method not in ``methods``, a field its
        config lacks, a value of the wrong type, or one the config refuses.
    """
    names = {m.lower() for m in methods}
    bases, fields = {}, {}  # method -> its paper config, method -> {field: value}
    for item in items or ():
        target, eq, text = item.partition("=")
        method, dot, field = target.strip().lower().rpartition(".")
        text = text.strip()
        if not (eq and dot and method and field and text):
            raise ValueError(f"--config {item!r}: expected METHOD.FIELD=VALUE")
        if method not in names:
            raise ValueError(f"--config {item!r}: method {method!r} is not among --methods "
                             f"({', '.join(sorted(names))})")
        if method not in bases:
            bases[method] = make_method(method).config
        base = bases[method]
        known = {f.name for f in dataclasses.fields(base)}
        if field not in known:
            raise ValueError(f"--config {item!r}: {type(base).__name__} has no field {field!r}; "
                             f"known: {', '.join(sorted(known))}")
        if field in fields.setdefault(method, {}):
            raise ValueError(f"--config: {method}.{field} is given twice")
        current = getattr(base, field)
        try:
            if text.lower() == "none":
                value = None
            elif isinstance(current, bool):
                if text.lower() not in ("true", "false"):
                    raise ValueError
                value = text.lower() == "true"
            elif isinstance(current, int) or current is None:
                value = int(text)
            elif isinstance(current, float):
                value = float(text)
            else:
                value = text
        except ValueError:
            kind = "true or false" if isinstance(current, bool) else type(
                current).__name__ if current is not None else "an int or none"
            raise ValueError(f"--config {item!r}: {field} takes {kind}") from None
        fields[method][field] = value
    out = []
    for method, changes in fields.items():
        try:
            config = dataclasses.replace(bases[method], **changes)
        except ValueError as e:
            raise ValueError(f"--config for {method}: {e}") from None
        out.append((method, {"config": config}))
    return tuple(out)


def sampler_items(methods, steps: Optional[int]) -> list[str]:
    """``--config`` items that set ``sample_steps`` = ``steps`` for every method of
    ``methods`` whose config has that field (the diffusion decoders'); none for ``steps``
    None. Being a config field, the sampler is recorded in the cells (a cached cell of
    another sampler is refused), while :func:`pretrain_identity` ignores it.

    Raises:
      ValueError: ``steps`` < 1, or no method of ``methods`` samples a diffusion decoder.
    """
    if steps is None:
        return []
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"--sample-steps must be an int >= 1, got {steps!r}")
    takers = [m for m in methods
              if "sample_steps" in {f.name for f in dataclasses.fields(make_method(m).config)}]
    if not takers:
        raise ValueError(f"--sample-steps {steps}: none of the methods ({', '.join(methods)}) "
                         "has a diffusion decoder (those that do: duskill, duskill*, du, hdu)")
    return [f"{m.lower()}.sample_steps={steps}" for m in takers]


def pretrain_identity(cfg: TableConfig, name: str, method, domain: str, level: str,
                      manifest: dict) -> dict:
    """What a cell's pretrained models depend on: the pretraining program (the method's
    ``pretrain_name``, else its registry name, and its config), the schedule (steps, seeds,
    first seed) and the training set (its sha256). Cells of two methods with equal
    identities have the same models (a run trains as it would alone: the sampler draws a
    dataset's windows whatever is stacked beside it). The config's sampler fields
    (:data:`duskill_mjx.config.SAMPLER_FIELDS`) are recorded at their defaults, since
    pretraining does not read them: a cell evaluated with a DDIM sampler loads the models
    of the full sampler's cell."""
    from duskill_mjx.config import pretraining_view
    from experts.manifest import find_entry

    config = jsonable(dataclasses.asdict(pretraining_view(method.config)))
    return dict(pretrain=method.pretrain_name or name.lower(), config=config,
                steps=cfg.pretrain_steps or method.config.num_steps, seeds=cfg.seeds,
                seed=cfg.seed, data=find_entry(manifest, domain, level, "train")["sha256"])


def _models_path(out: str, name: str, domain: str, level: str) -> str:
    return os.path.join(out, "models", name.lower(), f"{domain}_{level}")


def models_info(out: str, name: str, domain: str, level: str) -> Optional[dict]:
    """The record kept beside a cell's models (``<models>.json``: identity, seeds, final
    loss, who pretrained them), or None where there is none (models kept before commit
    3610f27 have only their cell's record)."""
    return read_json(_models_path(out, name, domain, level) + ".json",
                      "delete it and its models folder")


def _save_models(out: str, name: str, domain: str, level: str, params, info: dict) -> None:
    """The models first, then their record: a record always names models that exist."""
    path = _models_path(out, name, domain, level)
    if os.path.exists(path + ".json"):
        os.remove(path + ".json")
    _save_params(path, params)
    write_json(path + ".json", info)


def pretrain_cells(cfg: TableConfig, name: str, method, cells: list[tuple[str, str]],
                   train_sets: list, log: Callable[[str], None] = print):
    """The pretrained parameters of ``cells`` for method ``name``: leaves (cells x seeds,
    ...), cell-major; and per cell a dict (identity, pretrained_by, final_loss, wall_s).

    A cell whose models this method or another of the same pretraining (a twin) keeps
    under ``cfg.out/models/`` with an equal :func:`pretrain_identity` is loaded from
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
                                log=lambda m: log(f"[{method.name}] {m}"))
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
            _save_models(cfg.out, name, d, lv, jax.tree.map(np.asarray, pieces[c]),
                         dict(info[c], method=name.lower(), seeds=seeds))
    params = jax.tree.map(lambda *xs: jnp.concatenate(xs), *[pieces[c] for c in range(len(cells))])
    return params, [info[c] for c in range(len(cells))]


def _save_params(path: str, params) -> None:
    import orbax.checkpoint as ocp

    if os.path.exists(path):  # a recomputed cell replaces its own models only
        import shutil
        shutil.rmtree(path)
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save(os.path.abspath(path), params)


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


def _run_id(domain: str, level: str, target: int, seed: int) -> int:
    """A few-shot run's identity as one int (for its PRNG keys)."""
    return ((parse_domain(domain) * len(suite.LEVELS) + suite.LEVELS.index(level)) * 64
            + target) * 1024 + seed


def _method(name: str, cfg: TableConfig):
    overrides = {m.lower(): kw for m, kw in cfg.method_overrides}.get(name.lower(), {})
    return make_method(name, **overrides)


def _run_shapes(method, runs: list[dict], demo_sets, train_sets):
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
    method = _method(name, cfg)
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
    # Keys from each run's identity, not its position in this pass, so a cell's result does
    # not depend on which other cells were computed with it.
    ids = jnp.asarray([_run_id(*cells[r["cell"]], r["target"], r["seed"]) for r in runs])
    fkeys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 1), i))(ids)
    E = cfg.episodes
    ekeys = jax.vmap(lambda i: jax.random.split(
        jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 2), i), E))(ids)
    tasks = envs.stack_params(tasks)
    # The evaluation program depends on shapes alone, known now: it compiles on a thread
    # beside the pretraining and few-shot (about a minute per method on an H100).
    eval_config = EvalConfig(max_steps=cfg.max_steps)
    program = evaluation_program_ahead(
        env, method, *_run_shapes(method, runs, demo_sets, train_sets), tasks, ekeys,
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
        write_json(cell_path(cfg.out, name, d, lv), rec)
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
    return records


def _embeddings(cfg: TableConfig, method, cells, train_sets, params, log) -> None:
    """The embedding figure and probes of each cell's first seed (levels with several
    omegas only: the source level's omega is 4 everywhere)."""
    from train.embeddings import embedding_report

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


def load_models(out: str, name: str, domain: str, level: str, method=None):
    """The pretrained parameters a table run kept for a cell: leaves (seeds, ...).

    Raises:
      FileNotFoundError: the cell was not computed (or its models were deleted).
    """
    import orbax.checkpoint as ocp

    path = _models_path(out, name, domain, level)
    # their record says how many seeds; models kept before it existed have their cell's
    kept = models_info(out, name, domain, level) or load_cell(out, name, domain, level)
    if kept is None or not os.path.isdir(path):
        raise FileNotFoundError(f"no pretrained models for {name} {domain}/{level} in {out}; "
                                "run the table for that cell first")
    method = method or make_method(name)
    one = jax.eval_shape(method.init, jax.random.PRNGKey(0))
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct((kept["seeds"],) + x.shape, x.dtype),
                            one)
    with ocp.StandardCheckpointer() as ckpt:
        return ckpt.restore(os.path.abspath(path), abstract)


def first_trajectories(traj, k: int):
    """The first ``k`` trajectories of a Trajectories (every field's leading axis is N)."""
    from experts.dataset_format import Trajectories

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
    method = _method(name, cfg)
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
        built = _method(method, cfg)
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


def stage_share(group: dict) -> str:
    """"completed (timed out)": a stage group's shares of its stages
    (:func:`duskill_mjx.evaluate.stage_breakdown`'s counts), as the tables print them."""
    return (f"{group['completed'] / group['stages']:.2f} "
            f"({group['timed_out'] / group['stages']:.2f})")


def stage_lines(cells: dict, names: dict) -> list[str]:
    """Markdown lines: per cell, the share of stages completed, by the stage's omega, by
    its sub-task and by its position in the sequence (1 to 4), with the share timed out in
    parentheses (cells recorded since the per-stage counts were; none: no lines)."""
    rows = [(m, d, lv, c["stages"]) for (m, d, lv), c in cells.items() if c and c.get("stages")]
    if not rows:
        return []
    omegas = sorted({w for *_, st in rows for w in st["by_omega"]}, key=float)
    subtasks = [t for t in envs.SUBTASKS if any(t in st["by_subtask"] for *_, st in rows)]
    positions = sorted({p for *_, st in rows for p in st.get("by_position", {})}, key=int)
    share = lambda g: "" if g is None else stage_share(g)
    lines = ["", "Per stage: share of stages completed (share timed out), by the stage's "
                 "omega, by its sub-task and by its position in the sequence.", "",
             "| method | domain | level | " + " | ".join(
                 [f"omega {w}" for w in omegas] + subtasks + [f"stage {p}" for p in positions])
             + " |",
             "|---|---|---|" + "---:|" * (len(omegas) + len(subtasks) + len(positions))]
    for m, d, lv, st in rows:
        groups = ([st["by_omega"].get(w) for w in omegas]
                  + [st["by_subtask"].get(t) for t in subtasks]
                  + [st.get("by_position", {}).get(p) for p in positions])
        lines.append(f"| {names.get(m, m)} | {d} | {lv} | "
                     + " | ".join(share(g) for g in groups) + " |")
    return lines


def source_wall(src: str, name: str = "table1") -> Optional[float]:
    """The ``wall_s`` of the table that the run in ``src`` wrote (``src/<name>.json``), or
    None where it wrote none or was itself gathered. A corrupt file raises ValueError."""
    record = read_json(os.path.join(src, f"{name}.json"), "delete it or gather without it")
    wall = (record or {}).get("wall_s")
    return float(wall) if isinstance(wall, (int, float)) else None


def gather_cells(sources, out: str, overwrite: bool = False, methods=None, domains=None,
                 levels=None) -> list[tuple[str, str, str]]:
    """Copies the cells of table runs made elsewhere (other machines, other calls) into
    ``out/cells/``, so that :func:`write_tables` can make one table of them all.

    Args:
      sources: folders that each hold a ``cells/`` folder (a table run's ``--out``).
      out: the folder to gather into (created if missing; may be one of ``sources``).
      overwrite: replace a cell that ``out`` already holds with different content.
      methods, domains, levels: gather only the cells of these method keys, domains and
        levels (None: every one). The others are still checked but neither copied nor
        compared, so a source may hold cells of another table.

    Returns:
      (method key, domain, level) of every cell now in ``out`` from ``sources``, sorted.

    Raises:
      ValueError, before anything is written: a source without ``cells/``; a file under
        it that is not ``<method>/<domain>_<level>.json`` of a known method, domain and
        level; a corrupt or foreign cell; one cell in two sources with different
        content; or, without ``overwrite``, a different cell already in ``out``.
    """
    found = {}  # (method, domain, level) -> (path, text)
    for src in sources:
        root = os.path.join(src, "cells")
        if not os.path.isdir(root):
            raise ValueError(f"{src} has no cells/ folder (it should be a table run's --out)")
        for method in sorted(os.listdir(root)):
            if method.lower() not in method_names() or not os.path.isdir(
                    os.path.join(root, method)):
                raise ValueError(f"{os.path.join(root, method)}: not a folder of a known "
                                 f"method ({', '.join(method_names())})")
            for fname in sorted(os.listdir(os.path.join(root, method))):
                stem, ext = os.path.splitext(fname)
                domain, _, level = stem.partition("_")
                path = os.path.join(root, method, fname)
                try:
                    if ext != ".json":
                        raise ValueError("not a .json file")
                    parse_domain(domain)
                    suite.parse_level(level)
                except ValueError as e:
                    raise ValueError(f"{path} is not a cell <domain>_<level>.json ({e})") from None
                load_cell(src, method, domain, level)  # refuses corrupt and foreign files
                key = (method.lower(), domain, level)
                if any(sel is not None and k not in sel
                       for k, sel in zip(key, (methods, domains, levels))):
                    continue
                with open(path) as f:
                    text = f.read()
                if key in found and found[key][1] != text:
                    raise ValueError(f"{found[key][0]} and {path} are the same cell with "
                                     f"different content; gather from one of them")
                found.setdefault(key, (path, text))
    pending = []  # (dest, text): the cells out lacks or holds with other content
    for key, (path, text) in found.items():
        dest = cell_path(out, *key)
        if os.path.exists(dest):
            with open(dest) as f:
                if f.read() == text:
                    continue  # already there (e.g. out is one of the sources)
            if not overwrite:
                raise ValueError(f"{dest} exists and differs from {path}; pass overwrite "
                                 f"to replace it")
        pending.append((dest, text))
    for dest, text in pending:
        write_text(dest, text)
    return sorted(found)


def passes(cells: dict) -> dict:
    """The cells grouped by the pass (one ``run_method`` call) that computed them:
    {(method, pass index): [cells]}. A pass's cells share its few-shot and evaluation
    times, which are measured once per pass."""
    out: dict = {}
    for (m, _, _), c in cells.items():
        if c and "wall_s" in c:  # (records made by hand, as in tests, may have no times)
            w = c["wall_s"]
            out.setdefault((m, w.get("fewshot"), w.get("evaluate")), []).append(c)
    return {(m, i): v for i, ((m, *_), v) in enumerate(out.items())}


def time_lines(cells: dict, names: dict) -> list[str]:
    """Markdown lines: the table's time by method and phase, summed over its passes
    (pretraining counted once per pass, with its first chunk, which holds the compile;
    evaluation with the wait for its program, compiled ahead)."""
    rows, total = [], dict(pretrain=0.0, first=0.0, fewshot=0.0, evaluate=0.0, compile=0.0)
    by_method: dict = {}
    for (m, _), group in passes(cells).items():
        w = group[0]["wall_s"]
        # The pass's own pretraining program is one time shared by its cells; loaded
        # models (a twin's) each took their own loading time.
        mine = lambda c: c.get("pretrained_by", m) == m
        program = {c["wall_s"]["pretrain"]: c["wall_s"].get("pretrain_first_chunk_s", 0.0)
                   for c in group if mine(c)}
        t = by_method.setdefault(m, dict(passes=0, cells=0, **{k: 0.0 for k in total}))
        t["passes"] += 1
        t["cells"] += len(group)
        t["pretrain"] += sum(program.keys()) + sum(c["wall_s"]["pretrain"] for c in group
                                                   if not mine(c))
        t["first"] += sum(program.values())
        t["fewshot"] += w["fewshot"]
        t["evaluate"] += w["evaluate"]
        t["compile"] += w.get("evaluate_compile") or 0.0
    if not by_method:
        return []
    lines = ["", "Time (s) by phase, summed over each method's passes; pretraining's first "
                 "chunk holds its compile, evaluation's compile is the wait for its program "
                 "(compiled on a thread beside the pretraining and few-shot, so only what "
                 "they did not cover; process start, data loading and the embedding figure "
                 "are not counted):", "",
             "| method | passes | cells | pretrain (first chunk) | few-shot | evaluation "
             "(compile) | total |", "|---|---:|---:|---:|---:|---:|---:|"]
    for m, t in by_method.items():
        for k in total:
            total[k] += t[k]
        rows.append((names.get(m, m), t))
    for label, t in rows + [("all", dict(passes=sum(r["passes"] for _, r in rows),
                                         cells=sum(r["cells"] for _, r in rows), **total))]:
        lines.append(f"| {label} | {t['passes']} | {t['cells']} | {t['pretrain']:.0f} "
                     f"({t['first']:.0f}) | {t['fewshot']:.0f} | {t['evaluate']:.0f} "
                     f"({t['compile']:.0f}) | "
                     f"{t['pretrain'] + t['fewshot'] + t['evaluate']:.0f} |")
    return lines


def settings_lines(cells: dict, names: dict) -> list:
    """Markdown lines naming the settings the table's cells were computed under (from each
    cell's :func:`cell_protocol`), so that a table gathered from several runs
    (:func:`gather_cells`) says where they differ: the evaluation episodes per target and
    seed, their cap, the few-shot schedule, and each method's pretraining steps and first
    seed. A setting no cell records (cells of older commits) is left out.

    Args:
      cells: (method key, domain, level) -> the cell's record, or None where missing.
      names: method key -> the method's display name.
    """
    done = {k: c for k, c in cells.items() if c}
    shown = lambda v: "env's" if v is None else json.dumps(v, sort_keys=True)
    order = lambda values: sorted(values, key=lambda v: (len(v), v))  # 2 before 10
    parts, differ = [], []
    for field, label in (("episodes_per_target_and_seed", "episodes per target and seed"),
                         ("max_steps", "evaluation cap (steps)"), ("fewshot", "few-shot")):
        values = order({shown(c[field]) for c in done.values() if field in c})
        if values:
            parts.append(f"{label}: {' / '.join(values)}")
            differ += [label] if len(values) > 1 else []
    for m in dict.fromkeys(k[0] for k in done):
        ids = [c["pretrain_identity"] for k, c in done.items()
               if k[0] == m and "pretrain_identity" in c]
        for field, label in (("steps", "pretraining steps"), ("seed", "first seed")):
            values = order({str(i[field]) for i in ids})
            if values:
                parts.append(f"{names.get(m, m)} {label}: {' / '.join(values)}")
                differ += [f"{names.get(m, m)} {label}"] if len(values) > 1 else []
    if not parts:
        return []
    lines = ["", "settings: " + "; ".join(parts)]
    if differ:
        lines.append(f"**The cells were computed under different settings** ({', '.join(differ)}): "
                     "compare them with care, or recompute the odd ones.")
    return lines


def write_tables(cfg: TableConfig, wall_s: Optional[float] = 0.0, name: str = "table1",
                 gathered_from: Optional[dict] = None) -> dict:
    """<name>.md / .csv / .json from the cached cells (ours beside the paper's).

    Args:
      wall_s: the run's seconds, recorded in the JSON; None for a gathered table, whose
        cells were computed by other runs.
      gathered_from: for a gathered table, each source folder's own ``wall_s`` (None where
        the source holds no ``<name>.json``), recorded in the JSON and listed in the
        Markdown, so that the table's time is the sum of its runs'.
    """
    cells = {(m.lower(), d, lv): load_cell(cfg.out, m, d, lv)
             for m in cfg.methods for d in cfg.domains for lv in cfg.levels}
    names = {m.lower(): (c or {}).get("method", m) for (m, _, _), c in cells.items() if c}
    fmt = lambda mean, std: f"{mean:.2f} ± {std:.2f}"
    header = "| domain | level | " + " | ".join(
        f"{names.get(m.lower(), m)} (ours) | paper" for m in cfg.methods) + " |"
    lines = [header, "|---|---|" + "---:|---:|" * len(cfg.methods)]
    csv = ["method,domain,level,mean,std,paper_mean,paper_std,seeds,episodes_per_seed,device"]
    for d in cfg.domains:
        for lv in cfg.levels:
            row = [d, lv]
            for m in cfg.methods:
                c = cells[(m.lower(), d, lv)]
                p = paper_results.fewshot(m.lower(), d, lv)
                row.append("—" if c is None else fmt(c["mean"], c["std"]))
                row.append("—" if p is None else fmt(*p))
                if c is not None:
                    eps = c["episodes_per_target_and_seed"] * len(c["per_target"])
                    csv.append(",".join(str(x) for x in (
                        m.lower(), d, lv, f"{c['mean']:.4f}", f"{c['std']:.4f}",
                        "" if p is None else p[0], "" if p is None else p[1], c["seeds"],
                        eps, c["device"])))
            lines.append("| " + " | ".join(row) + " |")
    # Robustness: drop from Source to Level 3, per method and domain, ours and the paper's.
    drops = {}
    for m in cfg.methods:
        for d in cfg.domains:
            src, l3 = cells.get((m.lower(), d, "source")), cells.get((m.lower(), d, "level3"))
            if src and l3 and src["mean"] > 0:
                drops[f"{m.lower()}/{d}"] = 1.0 - l3["mean"] / src["mean"]
    if drops:
        lines += ["", "Drop from Source to Level 3 (1 - L3 / Source), ours:"]
        lines += [f"- {k}: {v:.1%}" for k, v in drops.items()]
    # Why stages failed (cells computed since the outcomes were recorded).
    why = [(m, d, lv, c["outcomes"]) for (m, d, lv), c in cells.items()
           if c and c.get("outcomes")]
    if why:
        lines += ["", "Per episode (mean): stages reached, reached but over the domain's "
                      "constraint, timed out; energy: median stage energy / capacity.", "",
                  "| method | domain | level | reached | over constraint | timed out | "
                  "energy / capacity |", "|---|---|---|---:|---:|---:|---:|"]
        for m, d, lv, o in why:
            e = o.get("energy_over_capacity_median")
            lines.append(f"| {names.get(m, m)} | {d} | {lv} | {o['reached']:.2f} | "
                         f"{o['over_constraint']:.2f} | {o['timed_out']:.2f} | "
                         f"{'' if e is None else f'{e:.2f}'} |")
    lines += stage_lines(cells, names)
    lines += time_lines(cells, names)
    done = [c for c in cells.values() if c]
    devices = sorted({c["device"] for c in done})
    lines += ["", f"cards: {', '.join(devices) or '—'}; seeds per cell: "
                  f"{sorted({c['seeds'] for c in done})}; commits: "
                  f"{sorted({str(c.get('commit')) for c in done})}; sources: "
                  f"{sorted({str(c.get('source')) for c in done})}"]
    lines += settings_lines(cells, names)
    if gathered_from:
        lines += ["", "gathered from (each run's wall time): " + "; ".join(
            f"{src} ({'—' if w is None else f'{w:.1f} s'})" for src, w in gathered_from.items())]
    for ext, text in (("md", lines), ("csv", csv)):
        write_text(os.path.join(cfg.out, f"{name}.{ext}"), "\n".join(text) + "\n")
    record = dict(config=jsonable(dataclasses.asdict(cfg)),
                  wall_s=wall_s, drops=drops,
                  cells=[c for c in done])
    if gathered_from is not None:
        record["gathered_from"] = dict(gathered_from)
    write_json(os.path.join(cfg.out, f"{name}.json"), record)
    return record


__all__ = ["TableConfig", "cell_path", "fewshot_curve", "fit_fewshot_runs", "first_trajectories",
           "gather_cells", "load_cell", "load_models", "run_method", "run_table",
           "sampler_items", "source_wall", "stage_share", "write_tables", "TABLE1_METHODS"]
