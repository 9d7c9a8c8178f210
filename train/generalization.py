"""Generalization of Table 1's methods beyond their few-shot targets, on the pretrained
models that a Table-1 run keeps (``duskill-mjx table1 --out T``: ``T/models/``; nothing
is pretrained here).

For every method and domain, two parts:

(a) held-out targets (:mod:`experts.heldout`): each level's few-shot targets at odd omegas
    and the orders that no dataset holds, each fine-tuned on its own few-shot set of
    expert demonstrations (generated once into ``OUT/heldout/``, as the suite's few-shot
    sets are) from the level's pretrained models as Table 1 fine-tunes its targets, and
    evaluated as Table 1 evaluates them (its episodes per target and seed, its cap).
(b) shift without re-adapting: Table 1's few-shot policies of one level's targets
    (``shift_level``; default Source, where every stage of every target is at omega 4, so
    the curve has one target omega), evaluated while one stage's omega sweeps
    ``shift_omegas`` (0 to 8 in steps of 0.5) and the other stages keep the target's.
    Each stage of ``shift_stages`` (default all four) is swept on its own; the curve is
    the mean over those stages, the targets and the episodes (per seed). Table 1 keeps no
    few-shot policies, so they are fine-tuned again here from the kept models with Table
    1's own keys (:func:`train.table1.run_keys`): its policies, up to the float rounding
    of another batch. Every sweep point replays Table 1's episode keys, so the curve's
    points share their layouts and its point at the target's omega is Table 1's episodes.

Table 1's settings (seeds, first seed, pretraining steps, the method's config, few-shot
schedule, episodes and cap) are read from its cells, and every cell and its models are
checked as ``table1`` checks what it reuses (:func:`train.cells.check_cached_cell`, the
models' :func:`train.cells.pretrain_identity`). Each (method, domain) record is cached as
``OUT/records/<method>/<domain>.json`` with what it was computed from
(:func:`record_protocol`): a rerun reuses the records of the same protocol and refuses the
others before any work. The settings are :mod:`train.generalization_config`'s, the report
files :mod:`train.generalization_report`'s.
"""

from __future__ import annotations

import dataclasses
import os
import time
import zlib
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

import envs
from duskill_base.distributed import on_main
from duskill_base.files import jsonable, read_json, write_json
from duskill_base.provenance import loaded_code
from duskill_mjx.data import to_device
from duskill_mjx.evaluate import (
    EvalConfig,
    evaluate_runs,
    evaluation_program_ahead,
    stage_breakdown,
    stage_outcomes,
    summarize_outcomes,
)
from duskill_mjx.fewshot import FewShotConfig
from duskill_mjx.methods import make_method
from experts.datasets import SuiteRequest, generate_suite
from experts.generate import CollectorConfig
from experts.heldout import KINDS, heldout_targets, parse_orders, shifted
from experts.manifest import find_entry, load_dataset, manifest_path, read_manifest
from train.cells import (
    cell_config,
    cell_protocol,
    check_cached_cell,
    load_cell,
    load_models,
    models_info,
    models_path,
    pretrain_identity,
)
from train.cells import cell_path as table1_cell_path
from train.generalization_config import (
    RECORD_FORMAT,
    GeneralizationConfig,
    demo_targets,
    heldout_root,
    needed_levels,
    record_path,
    shift_configs,
)
from train.generalization_report import robustness, write_report
from train.table1 import fit_fewshot_runs, run_id, run_keys, run_shapes
from train.table_config import TableConfig, table_method

# The held-out runs' keys: PRNGKey(seed + 5) for the few-shot, seed + 6 for the episodes,
# beside Table 1's seed + 1 and + 2 and the few-shot curve's + 3 and + 4.
_FEWSHOT_KEY, _EPISODE_KEY = 5, 6


# ---- Table 1's settings, cells and models ---------------------------------------------------

def _setting(cell: dict, path: str) -> dict:
    ident = cell.get("pretrain_identity")
    if not ident or "fewshot" not in cell or "episodes_per_target_and_seed" not in cell:
        raise ValueError(f"{path} records no pretraining identity or few-shot protocol; "
                         "recompute that cell with `duskill-mjx table1`")
    return {"seeds": ident["seeds"], "seed": ident["seed"], "pretrain_steps": ident["steps"],
            "fewshot": cell["fewshot"], "episodes": cell["episodes_per_target_and_seed"],
            "max_steps": cell.get("max_steps"), "config": cell.get("config")}


def table1_config(cfg: GeneralizationConfig, name: str) -> TableConfig:
    """The TableConfig under which Table 1 computed method ``name``'s cells of ``cfg``'s
    domains and levels, read from those cells, after checking each cell against it
    (:func:`train.cells.check_cached_cell`) and its kept models' pretraining identity.

    Raises:
      FileNotFoundError: a cell or its models are missing from ``cfg.table1``.
      ValueError: cells of other settings than each other's, or a cell or its models
        that Table 1 would not reuse under those settings (another dataset root, say).
    """
    cells = {}
    for d in cfg.domains:
        for lv in needed_levels(cfg):
            cell = load_cell(cfg.table1, name, d, lv)
            if cell is None:
                raise FileNotFoundError(
                    f"{table1_cell_path(cfg.table1, name, d, lv)} not found: the Table-1 folder "
                    f"has no {name} {d}/{lv} cell; run `duskill-mjx table1 --methods {name} "
                    f"--domains {d} --levels {lv} --out {cfg.table1}` first")
            cells[(d, lv)] = cell
    paths = {k: table1_cell_path(cfg.table1, name, *k) for k in cells}
    first = next(iter(cells))
    ref = _setting(cells[first], paths[first])
    for k, cell in cells.items():
        now = _setting(cell, paths[k])
        diff = sorted(f for f in ref if now[f] != ref[f])
        if diff:
            raise ValueError(f"{paths[k]} and {paths[first]} were computed under other settings "
                             f"({', '.join(diff)}); give levels and domains of one setting")
    base = make_method(name).config
    fields = {f.name for f in dataclasses.fields(base)}
    try:
        config = dataclasses.replace(base, **{k: v for k, v in (ref["config"] or {}).items()
                                              if k in fields})
        fewshot = FewShotConfig(**ref["fewshot"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"{paths[first]}: its config or few-shot schedule is not this code's "
                         f"({e}); recompute the cell with `duskill-mjx table1`") from None
    tcfg = TableConfig(data=cfg.data, out=cfg.table1, methods=(name,), domains=cfg.domains,
                       levels=needed_levels(cfg), seeds=ref["seeds"], episodes=ref["episodes"],
                       pretrain_steps=ref["pretrain_steps"], fewshot=fewshot,
                       max_steps=ref["max_steps"], seed=ref["seed"],
                       method_overrides=((name, {"config": config}),), embeddings=False)
    manifest = read_manifest(cfg.data)
    method = table_method(tcfg, name)
    for (d, lv), cell in cells.items():
        check_cached_cell(cell, tcfg, name, method, d, lv, manifest)
        kept = models_info(cfg.table1, name, d, lv)
        if kept is None or not os.path.isdir(models_path(cfg.table1, name, d, lv)):
            raise FileNotFoundError(f"no pretrained models for {name} {d}/{lv} in "
                                    f"{cfg.table1}/models; run its Table-1 cell first")
        if kept["identity"] != pretrain_identity(tcfg, name, method, d, lv, manifest):
            raise ValueError(f"the models in {models_path(cfg.table1, name, d, lv)} were "
                             f"pretrained otherwise than its cell {paths[(d, lv)]} says")
    return tcfg


# ---- the held-out demonstrations --------------------------------------------------------------

def _demos_manifest(cfg: GeneralizationConfig) -> dict | None:
    """``OUT/heldout``'s manifest (None where there is none), refused if its sets were
    made with another seed or count than ``cfg``'s."""
    root = heldout_root(cfg)
    if not os.path.exists(manifest_path(root)):
        return None
    manifest = read_manifest(root)
    request = manifest["generator"].get("request", {})
    for field, mine, flag in (("seed", cfg.demo_seed, "--demos-seed"),
                              ("fewshot_per_config", cfg.demos_per_target,
                               "--demos-per-target")):
        if request.get(field) != mine:
            raise ValueError(f"{root} holds demonstrations made with {field} "
                             f"{request.get(field)!r}, not {mine!r}; give {flag} "
                             f"{request.get(field)!r} or another --out")
    return manifest


def missing_demos(cfg: GeneralizationConfig) -> dict[str, dict[str, list]]:
    """{domain: {level: [held-out targets whose few-shot set ``OUT/heldout`` lacks]}}."""
    manifest = _demos_manifest(cfg)

    def kept(d, lv, t) -> bool:
        try:
            return manifest is not None and bool(find_entry(manifest, d, lv, "fewshot", t))
        except ValueError:
            return False

    missing: dict = {}
    for d in cfg.domains:
        for lv, targets in demo_targets(cfg).items():
            for t in targets:
                if not kept(d, lv, t):
                    missing.setdefault(d, {}).setdefault(lv, []).append(t)
    return missing


def make_demos(cfg: GeneralizationConfig, log: Callable[[str], None] = print, *,
               env: envs.MultiStageEnv | None = None,
               collector_config: CollectorConfig | None = None) -> None:
    """Generates the few-shot sets of the held-out targets that ``OUT/heldout`` lacks, with
    the scripted expert, as the suite's few-shot sets are made (the episodes that complete
    all four stages, failures replaced): one call per group of domains that lack the same
    sets, so that a full run compiles its collector once."""
    groups: dict = {}
    for d, per_level in missing_demos(cfg).items():
        key = tuple((lv, tuple(ts)) for lv, ts in per_level.items())
        groups.setdefault(key, []).append(d)
    for targets, domains in groups.items():
        env = env or envs.MultiStageEnv()
        n = sum(len(ts) for _, ts in targets) * len(domains)
        log(f"held-out demonstrations: {n} few-shot sets of {cfg.demos_per_target} "
            f"({', '.join(domains)}) into {heldout_root(cfg)}")
        request = SuiteRequest(domains=tuple(domains), levels=tuple(lv for lv, _ in targets),
                               splits=("fewshot",), fewshot_per_config=cfg.demos_per_target,
                               spare_per_config=cfg.demo_spares, seed=cfg.demo_seed,
                               max_steps=cfg.demo_max_steps, fewshot_targets=targets)
        generate_suite(heldout_root(cfg), request, overwrite=True, env=env,
                       collector_config=collector_config or CollectorConfig(), log=log)


# ---- records and their protocol ----------------------------------------------------------------

def record_protocol(cfg: GeneralizationConfig, tcfg: TableConfig, name: str, method,
                    domain: str, manifest: dict, demos: dict) -> dict:
    """What a (method, domain) record depends on, as JSON: Table 1's protocol of each level
    read (:func:`train.cells.cell_protocol`), the method's config, the held-out levels and
    orders, the sha256 of each held-out few-shot set, and the shift's level, targets,
    stages and omegas."""
    shift = {"level": cfg.shift_level, "targets": [t.name for t in shift_configs(cfg)],
             "stages": list(cfg.shift_stages), "omegas": [float(w) for w in cfg.shift_omegas]}
    return jsonable({
        "table1": {lv: cell_protocol(tcfg, name, method, domain, lv, manifest)
                   for lv in needed_levels(cfg)},
        "config": cell_config(method), "levels": list(cfg.levels),
        "orders": list(parse_orders(cfg.orders)),
        "demos": {f"{lv}/{t.name}": find_entry(demos, domain, lv, "fewshot", t)["sha256"]
                  for lv, ts in demo_targets(cfg).items() for t in ts},
        "shift": shift})


def missing_records(cfg: GeneralizationConfig, tcfgs: dict) -> dict[str, list[str]]:
    """Each method's domains that ``OUT/records`` holds no record of yet, after checking every
    cached one against this run's :func:`record_protocol`.

    Raises:
      ValueError: a corrupt record, or one computed under another protocol (naming what
        differs), or one whose held-out demonstrations ``OUT/heldout`` no longer holds.
    """
    manifest = read_manifest(cfg.data)
    demos = _demos_manifest(cfg)
    missing = {}
    for name in cfg.methods:
        missing[name] = []
        method = table_method(tcfgs[name], name)
        for d in cfg.domains:
            path = record_path(cfg.out, name, d)
            rec = read_json(path, "delete it to recompute the record")
            if rec is None:
                missing[name].append(d)
                continue
            if rec.get("format") != RECORD_FORMAT:
                raise ValueError(f"{path} is not a {RECORD_FORMAT} record; delete it")
            try:
                now = record_protocol(cfg, tcfgs[name], name, method, d, manifest, demos or {
                    "datasets": []})
            except ValueError as e:
                raise ValueError(f"{path}: {heldout_root(cfg)} lacks what it was computed "
                                 f"from ({e}); delete the record to recompute it") from None
            kept = rec.get("protocol", {})
            diff = sorted(k for k in set(kept) | set(now) if kept.get(k) != now.get(k))
            if diff:
                raise ValueError(f"{path} was computed under other settings ({', '.join(diff)} "
                                 "differ); use another --out, or delete it to recompute it")
    return missing


def check_inputs(cfg: GeneralizationConfig) -> tuple[dict, dict]:
    """Everything checked before any work: Table 1's cells and models of every method
    (:func:`table1_config`), the held-out demonstrations kept so far and the cached records.
    Returns ({method: its TableConfig}, {method: its domains to compute})."""
    tcfgs = {name: table1_config(cfg, name) for name in cfg.methods}
    return tcfgs, missing_records(cfg, tcfgs)


# ---- one method's pass -------------------------------------------------------------------------

def _heldout_keys(tcfg: TableConfig, runs: list[dict]) -> tuple[jax.Array, jax.Array]:
    """The held-out runs' keys, from each run's identity (domain, level, target, seed):
    their fine-tuning's, (R, 2), and their episodes', (R, E, 2)."""
    ids = jnp.asarray(np.asarray([zlib.crc32(
        f"{r['domain']}/{r['level']}/{r['target'].name}/{r['seed']}".encode()) for r in runs],
        np.uint32))
    base_f = jax.random.PRNGKey(tcfg.seed + _FEWSHOT_KEY)
    base_e = jax.random.PRNGKey(tcfg.seed + _EPISODE_KEY)
    fkeys = jax.vmap(lambda i: jax.random.fold_in(base_f, i))(ids)
    ekeys = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(base_e, i),
                                                tcfg.episodes))(ids)
    return fkeys, ekeys


def _plan(cfg: GeneralizationConfig, runs: list[dict], domain: str) -> list[dict]:
    """A domain's evaluation runs: each held-out few-shot run on its target, then each
    shift run on every (stage, omega) of the sweep. Every domain's plan has one length."""
    plan = []
    for i, r in enumerate(runs):
        if r["domain"] == domain and r["part"] == "heldout":
            plan.append(dict(r, run=i, config=r["target"]))
    for i, r in enumerate(runs):
        if r["domain"] == domain and r["part"] == "shift":
            for s in cfg.shift_stages:
                for j, w in enumerate(cfg.shift_omegas):
                    plan.append(dict(r, run=i, config=shifted(r["target"], s, float(w)),
                                     stage=s, omega_index=j))
    return plan


def run_method(cfg: GeneralizationConfig, tcfg: TableConfig, name: str, domains: list[str],
               log: Callable[[str], None] = print) -> list[dict]:
    """Computes and writes the records of method ``name`` for ``domains``, on Table 1's kept
    models: one few-shot program for every held-out and shift run, then one evaluation
    program per domain (the same compiled one: every domain's runs have one shape)."""
    method = table_method(tcfg, name)
    env = envs.MultiStageEnv()
    S = tcfg.seeds
    manifest, demos = read_manifest(cfg.data), read_manifest(heldout_root(cfg))
    cells = [(d, lv) for d in domains for lv in needed_levels(cfg)]
    t0 = time.perf_counter()
    params = jax.tree.map(lambda *xs: jnp.concatenate(xs),
                          *[load_models(cfg.table1, name, d, lv, method) for d, lv in cells])
    log(f"[{method.name}] the pretrained models of {len(cells)} Table-1 cell(s) x {S} seed(s) "
        f"from {cfg.table1}/models")
    train_sets = [load_dataset(cfg.data, d, lv, "train") for d, lv in cells]
    runs, demo_sets = [], []
    for c, (d, lv) in enumerate(cells):
        parts = []
        if lv in cfg.levels:
            parts += [("heldout", kind, heldout_root(cfg), j, t)
                      for kind, ts in heldout_targets(lv, cfg.orders).items()
                      for j, t in enumerate(ts)]
        if lv == cfg.shift_level:
            parts += [("shift", None, cfg.data, j, t) for j, t in enumerate(shift_configs(cfg))]
        for part, kind, root, j, t in parts:
            demo_sets.append(load_dataset(root, d, lv, "fewshot", t))
            runs += [{"cell": c, "domain": d, "level": lv, "part": part, "kind": kind,
                      "index": j, "target": t, "seed": s, "demo": len(demo_sets) - 1,
                      "pretrain_run": c * S + s} for s in range(S)]
    load_s = time.perf_counter() - t0
    fkeys = np.zeros((len(runs), 2), np.uint32)
    ekeys = np.zeros((len(runs), tcfg.episodes, 2), np.uint32)
    held = [i for i, r in enumerate(runs) if r["part"] == "heldout"]
    shift = [i for i, r in enumerate(runs) if r["part"] == "shift"]
    if held:
        fkeys[held], ekeys[held] = _heldout_keys(tcfg, [runs[i] for i in held])
    if shift:  # Table 1's own keys: its few-shot policies and its episodes
        fkeys[shift], ekeys[shift] = run_keys(tcfg, [
            run_id(runs[i]["domain"], runs[i]["level"], runs[i]["index"], runs[i]["seed"])
            for i in shift])
    plans = {d: _plan(cfg, runs, d) for d in domains}
    eval_config = EvalConfig(max_steps=tcfg.max_steps)
    first = plans[domains[0]]
    tasks_of = lambda plan, d: envs.stack_params([envs.make_params(
        e["config"].sequence, d, list(e["config"].omega)) for e in plan])
    # The evaluation program depends on shapes alone: it compiles beside the few-shot.
    program = evaluation_program_ahead(
        env, method, *run_shapes(method, first, demo_sets, train_sets),
        tasks_of(first, domains[0]), jnp.asarray(ekeys[[e["run"] for e in first]]),
        eval_config)

    t0 = time.perf_counter()
    source_dev = [to_device(t) for t in train_sets]
    run_params, policy, fmetrics = fit_fewshot_runs(
        method, tcfg.fewshot, params, runs, demo_sets, [source_dev[r["cell"]] for r in runs],
        jnp.asarray(fkeys))
    del source_dev
    fewshot_s = time.perf_counter() - t0
    log(f"[{method.name}] few-shot: {len(held)} held-out and {len(shift)} Table-1 runs x "
        f"{tcfg.fewshot.steps} steps in {fewshot_s:.1f} s")
    fm = {k: np.asarray(v) for k, v in fmetrics.items()}
    commit, source = loaded_code()
    records = []
    for d in domains:
        plan = plans[d]
        idx = np.asarray([e["run"] for e in plan])
        t0 = time.perf_counter()
        times: dict = {}
        final = jax.device_get(evaluate_runs(
            env, method, _take(run_params, idx), _take(policy, idx), tasks_of(plan, d),
            jnp.asarray(ekeys[idx]), eval_config, times=times, program=program))
        eval_s = time.perf_counter() - t0
        log(f"[{method.name}] {d}: {len(plan)} x {tcfg.episodes} episodes in {eval_s:.1f} s "
            f"(waiting for its program {times['compile_s']:.1f} s)")
        rec = {
            "format": RECORD_FORMAT, "method": method.name, "key": name.lower(), "domain": d,
            "heldout": _heldout_record(cfg, tcfg, name, d, plan, final, runs, fm, env),
            "shift": _shift_record(cfg, tcfg, name, d, plan, final),
            "seeds": S, "episodes_per_target_and_seed": tcfg.episodes,
            "max_steps": tcfg.max_steps,
            "fewshot": dataclasses.asdict(tcfg.fewshot),
            "nonfinite_episodes": int(np.asarray(final.nonfinite).sum()),
            "protocol": record_protocol(cfg, tcfg, name, method, d, manifest, demos),
            "device": jax.devices()[0].device_kind,
            "wall_s": {"load": load_s, "fewshot": fewshot_s, "evaluate": eval_s,
                       "evaluate_compile": times["compile_s"]},
            "commit": commit, "source": source}
        on_main(f"generalization record {name} {d}",
                lambda: write_json(record_path(cfg.out, name, d), rec))
        records.append(rec)
        log(f"[{method.name}] {d}: held-out " + "; ".join(
            f"{lv} " + ", ".join(f"{k} {v[k]['mean']:.2f} (Table 1 {v[k]['table1']['mean']:.2f})"
                                 for k in KINDS) for lv, v in rec["heldout"].items())
            + f"; shift: area {rec['shift']['summary']['auc']:.2f}, farthest / own "
            + _ratio(rec["shift"]["summary"]["farthest_over_own"]))
    return records


def _take(tree, idx: np.ndarray):
    """The rows ``idx`` of every leaf's leading axis."""
    return jax.tree.map(lambda x: x[idx], tree)


def _ratio(v) -> str:
    return "—" if v is None else f"{v:.2f}"


def _mean_over(score: np.ndarray, plan: list[dict], mine: list[int], key: str, values) -> list:
    return [float(score[[i for i in mine if plan[i][key] == v]].mean()) for v in values]


def _heldout_record(cfg, tcfg, name, domain, plan, final, runs, fm, env) -> dict:
    """{level: {kind: scores}} of the held-out targets: mean and std over seeds, per seed,
    per target, Table 1's cell beside, why stages failed and which (per stage)."""
    score = np.asarray(final.completed).sum(-1)  # (R, E)
    outcomes = stage_outcomes(final, env.config.domain)
    out: dict = {}
    for lv in cfg.levels:
        cell = load_cell(cfg.table1, name, domain, lv)
        for kind, targets in heldout_targets(lv, cfg.orders).items():
            mine = [i for i, e in enumerate(plan) if e["part"] == "heldout"
                    and e["level"] == lv and e["kind"] == kind]
            per_seed = _mean_over(score, plan, mine, "seed", range(tcfg.seeds))
            mean = float(np.mean(per_seed))
            fs = sorted({plan[i]["run"] for i in mine})
            out.setdefault(lv, {})[kind] = {
                "mean": mean, "std": float(np.std(per_seed)), "per_seed": per_seed,
                "per_target": dict(zip([t.name for t in targets], _mean_over(
                    score, plan, mine, "config", targets))),
                "all_four": float(np.mean(score[mine] == 4)),
                "table1": {"mean": cell["mean"], "std": cell["std"],
                           "per_seed": cell["per_seed"]},
                "relative": mean / cell["mean"] if cell["mean"] > 0 else None,
                "outcomes": summarize_outcomes(outcomes, domain == "energy", mine),
                "stages": stage_breakdown(final, mine),
                "fewshot_loss": {k: float(v[fs].mean()) for k, v in fm.items()}}
    return out


def _shift_record(cfg, tcfg, name, domain, plan, final) -> dict:
    """The sweep: per swept stage, the score at every omega (mean, per seed, per target)
    and every stage's fate there (the swept one's included); the curve over the stages;
    the robustness summary (:func:`train.generalization_report.robustness`)."""
    score = np.asarray(final.completed).sum(-1)  # (R, E)
    targets, stages, omegas = shift_configs(cfg), list(cfg.shift_stages), cfg.shift_omegas
    scores = np.zeros((len(targets), len(stages), tcfg.seeds, len(omegas)))
    groups: dict = {}
    for i, e in enumerate(plan):
        if e["part"] == "shift":
            scores[e["index"], stages.index(e["stage"]), e["seed"], e["omega_index"]] = \
                score[i].mean()
            groups.setdefault((e["stage"], e["omega_index"]), []).append(i)
    cell = load_cell(cfg.table1, name, domain, cfg.shift_level)
    own = np.asarray([[t.omega[s - 1] for s in stages] for t in targets], float)
    per_stage = {}
    for k, s in enumerate(stages):
        per_seed = scores[:, k].mean(0)  # (S, W)
        per_stage[str(s)] = {
            "mean": per_seed.mean(0).tolist(), "std": per_seed.std(0).tolist(),
            "per_seed": per_seed.tolist(),
            "per_target": {t.name: scores[j, k].mean(0).tolist() for j, t in enumerate(targets)},
            "target_omegas": [float(t.omega[s - 1]) for t in targets],
            "stages": [stage_breakdown(final, groups[(s, j)])["by_position"]
                       for j in range(len(omegas))]}
    curve = scores.mean(axis=(0, 1))  # (S, W)
    at_own = {t.name: float(np.mean([scores[j, k, :, list(omegas).index(own[j, k])].mean()
                                     for k in range(len(stages))]))
              for j, t in enumerate(targets)}
    return {
        "level": cfg.shift_level, "targets": [t.name for t in targets], "stages": stages,
        "omegas": [float(w) for w in omegas], "per_stage": per_stage,
        "curve": {"mean": curve.mean(0).tolist(), "std": curve.std(0).tolist(),
                  "per_seed": curve.tolist()},
        "target_omegas": sorted({float(w) for w in own.ravel()}),
        "at_target_omega": at_own,
        "table1_per_target": {t.name: cell["per_target"].get(t.name) for t in targets},
        "summary": robustness(scores, omegas, own)}


def run_generalization(cfg: GeneralizationConfig, log: Callable[[str], None] = print, *,
                       env: envs.MultiStageEnv | None = None,
                       collector_config: CollectorConfig | None = None) -> dict:
    """The whole run: checks, the held-out demonstrations that are missing, every method's
    missing records, then the report files (:func:`train.generalization_report.write_report`).
    ``env`` / ``collector_config``: the expert collector's (the tests share one)."""
    t0 = time.perf_counter()
    tcfgs, _ = check_inputs(cfg)
    make_demos(cfg, log, env=env, collector_config=collector_config)
    missing = missing_records(cfg, tcfgs)
    for name in cfg.methods:
        if missing[name]:
            run_method(cfg, tcfgs[name], name, missing[name], log)
        else:
            log(f"[{name}] all {len(cfg.domains)} domain record(s) cached")
    records = [read_json(record_path(cfg.out, m, d), "delete it to recompute it")
               for m in cfg.methods for d in cfg.domains]
    return write_report(cfg, tcfgs, records, wall_s=time.perf_counter() - t0)


__all__ = ["check_inputs", "make_demos", "missing_demos", "missing_records", "record_protocol",
           "run_generalization", "run_method", "table1_config"]
