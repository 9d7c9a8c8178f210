"""Table 2 (the paper's online RL, speed domain) and the ``online`` / ``table2`` commands.

For each method of Table 2 (BC+SAC, SPiRL-c and DuSkill; registry names ``bc``,
``spirl-c``, ``duskill``), :func:`run_method` pretrains it on each level's training set
(or reuses a Table-1 output folder's pretrained models) and runs every online run
(levels x few-shot targets x seeds, and x every combination of a ``sweep`` of per-run SAC
settings, the same seeds in each) side by side in one program of :mod:`train.online`
(:func:`train.online.make_train`, :func:`train.online.run_online`), each run warmed up on
one trajectory of its target's few-shot set; its record goes to
``online/<method>/result.json``. :func:`summarize` gives per level the final evaluation's
mean and std over seeds (each seed averaged over its targets) and the learning curve (the
same statistic at every chunk edge); :func:`write_table2` writes table2.md / .csv beside the
paper's numbers, curves.csv / .png and table2.json (and with a sweep sweep_<method>.md).

``duskill-mjx table2`` is :func:`run_table2` over Source and Target (= Level 3);
``duskill-mjx online`` is :func:`run_method` for one method on one target. Both resume
from the checkpoints in their output folder.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import json
import os
import time
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from duskill_base.files import jsonable, write_bytes, write_text
from duskill_base.provenance import loaded_code
from duskill_mjx.config import DuSkillConfig, is_positive_int
from duskill_mjx.method import Method
from duskill_mjx.sac import SWEEPABLE, SACConfig, check_level, sac_hyper
from train.online import (
    ONLINE_LEVELS,
    SAC_PRESETS,
    STATIC_SAC,
    OnlineConfig,
    RunInputs,
    make_train,
    online_agent,
    parse_assignments,
    run_online,
    sac_preset,
    upgraded_online,
)
from train.cells import cell_config, load_models

RESULT_FORMAT = "duskill-mjx-online-v1"


# ---- methods of Table 2 ------------------------------------------------------------------

# registry name -> Table 2 column
TABLE2_COLUMNS = {"bc": "BC+SAC", "spirl-c": "SPiRL-c", "duskill": "DuSkill"}
TABLE2_METHODS = ("bc", "spirl-c", "duskill")
TABLE2_LEVELS = ("source", "level3")  # rows: Source, Target (= Level 3)
ROW_NAMES = {"source": "Source", "level3": "Target"}


# ---- Table 2 -----------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Table2Config:
    """What a Table 2 (or single online) run computes. Defaults: the paper's protocol."""

    data: str  # dataset root (``duskill-mjx datasets``)
    out: str  # output folder
    methods: tuple[str, ...] = TABLE2_METHODS
    levels: tuple[str, ...] = TABLE2_LEVELS
    targets: Optional[tuple[str, ...]] = None  # target config names; None: all few-shot
    #   configurations of each level (Source 3, Level 3 9: 36 runs per method with 3 seeds)
    targets_per_level: Optional[int] = None  # keep the first N targets of each level
    seeds: int = 3  # paper: 3 seeds
    seed: int = 0
    domain: str = "speed"  # paper: Table 2 is the speed domain
    pretrain_steps: Optional[int] = None  # None: the method's num_steps (paper 1e5)
    pretrain_chunk: int = 5000
    models: Optional[str] = None  # a Table-1 output folder whose models/<method>/
    #   <domain>_<level> pretrained parameters are reused instead of pretraining
    model_configs: tuple = ()  # ((method, config), ...) overriding the paper defaults
    online: OnlineConfig = OnlineConfig()
    checkpoint_every: int = 1
    sweep: tuple = ()  # ((SACConfig field of sac.SWEEPABLE, (value, ...)), ...): every
    #   combination of the values runs beside the others, with the same seeds (a variant
    #   sets those fields of online.sac); (): online.sac alone

    def __post_init__(self):
        from experts import suite

        for m in self.methods:
            if m.lower() not in TABLE2_COLUMNS:
                raise ValueError(f"unknown online method {m!r}; known: {', '.join(TABLE2_COLUMNS)}")
        for lv in self.levels:
            suite.parse_level(lv)
        if not self.methods or not self.levels:
            raise ValueError("Table2Config needs at least one method and one level")
        for name in ("seeds", "pretrain_chunk", "checkpoint_every"):
            v = getattr(self, name)
            if not is_positive_int(v):
                raise ValueError(f"Table2Config.{name} must be an int >= 1, got {v!r}")
        if self.targets_per_level is not None and self.targets_per_level < 1:
            raise ValueError(f"Table2Config.targets_per_level must be >= 1, got "
                             f"{self.targets_per_level}")
        names = [n for n, _ in self.sweep]
        for n, vals in self.sweep:
            if n not in SWEEPABLE:
                raise ValueError(f"Table2Config.sweep: {n!r} is not a per-run SAC setting; "
                                 f"known: {', '.join(SWEEPABLE)}")
            if not isinstance(vals, tuple) or not vals:
                raise ValueError(f"Table2Config.sweep: {n} needs a non-empty tuple of values, "
                                 f"got {vals!r}")
        if len(set(names)) != len(names):
            raise ValueError(f"Table2Config.sweep names a field twice: {names}")
        # each combination is a valid SACConfig, and one for each method's agent level
        for _, v in sweep_variants(self):
            for m in self.methods:
                try:
                    check_level(ONLINE_LEVELS[m.lower()],
                                dataclasses.replace(self.online.sac, **v))
                except ValueError as e:
                    raise ValueError(f"{e}: run {m} in a command of its own") from None


def sweep_variants(cfg: Table2Config) -> list[tuple[str, dict]]:
    """(label, {SACConfig field: value}) of every combination of ``cfg.sweep``, the first
    values of every field first; [("", {})] without a sweep.

    Raises:
      ValueError: a combination that is no valid SACConfig (the field is named).
    """
    if not cfg.sweep:
        return [("", {})]
    names = [n for n, _ in cfg.sweep]
    out = []
    for combo in itertools.product(*[vals for _, vals in cfg.sweep]):
        values = dict(zip(names, combo))
        dataclasses.replace(cfg.online.sac, **values)  # validates
        out.append((" ".join(f"{n}={v}" for n, v in values.items()), values))
    return out


def level_targets(cfg: Table2Config) -> dict:
    """level -> the TaskConfigs of its few-shot split that the run uses.

    Raises:
      ValueError: a requested target name that is in none of the levels.
    """
    from experts import suite

    out = {}
    for lv in cfg.levels:
        ts = list(suite.configs(lv, "fewshot"))
        if cfg.targets is not None:
            ts = [t for t in ts if t.name in cfg.targets]
        out[lv] = ts[:cfg.targets_per_level] if cfg.targets_per_level else ts
    if cfg.targets is not None:
        known = {t.name for ts in out.values() for t in ts}
        missing = [t for t in cfg.targets if t not in known]
        if missing:
            raise ValueError(f"targets {missing} are not few-shot configs of levels "
                             f"{list(cfg.levels)}")
    for lv, ts in out.items():
        if not ts:
            raise ValueError(f"level {lv!r} has no target left to run")
    return out


def _pretrained(cfg: Table2Config, name: str, method: Method, log) -> Any:
    """The method's pretrained params (L x seeds, ...) for cfg.levels, level-major."""
    from duskill_mjx.data import stack_datasets, to_device
    from experts.manifest import load_dataset
    from train.pretrain import PretrainConfig, pretrain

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
                        log=lambda m: log(f"[{method.name}] pretrain {m}"))
    return state.params


def _demo_stack(cfg: Table2Config, targets: dict, horizon: int):
    """(DatasetStack of one trajectory per (level, target, seed), run descriptions)."""
    from duskill_mjx.data import stack_datasets, to_device
    from experts.manifest import load_dataset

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


def _method(cfg: Table2Config, name: str) -> Method:
    from duskill_mjx.methods import make_method

    return make_method(name, dict(cfg.model_configs).get(name))


def run_method(cfg: Table2Config, name: str, log: Callable[[str], None] = print) -> dict:
    """All online runs of one method (levels x targets x seeds, one program); writes and
    returns its record (``online/<method>/result.json``)."""
    return train_method(cfg, name, log)[0]


def train_method(cfg: Table2Config, name: str, log: Callable[[str], None] = print):
    """:func:`run_method`, returning also what its record cannot hold: ``(record,
    trainer, state)``, the :class:`train.online.OnlineTrainer` and the final state of
    its runs (leading axis: run, in the record's ``runs`` order), for diagnostics that
    read the critics or the replay (``benchmarks/critic_check.py``)."""
    import envs

    method = _method(cfg, name)
    agent = online_agent(name, method, cfg.online)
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
    trainer = make_train(cfg.online, env, method, agent, demos)
    sch = trainer.schedule
    log(f"[{method.name}] {R} online runs in one program on {jax.devices()[0].device_kind}: "
        f"{cfg.online.num_envs} envs each, {sch.num_chunks} chunks x "
        f"{sch.iterations_per_chunk} iterations x {sch.env_steps_per_iteration} env steps, "
        f"{sch.updates_per_iteration} updates per iteration")
    identity = {"method": name, "model": dataclasses.asdict(method.config),
                "runs": run_info, "domain": cfg.domain, "pretrain_steps": cfg.pretrain_steps,
                "models": cfg.models, "sweep": jsonable(cfg.sweep)}
    t1 = time.perf_counter()
    state, logs = run_online(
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
    write_text(os.path.join(cfg.out, "online", name, "result.json"),
                  json.dumps(record, indent=1))
    return record, trainer, state


def _log_groups(run_info: list) -> list[tuple[str, list[int]]]:
    """(label, run indices) of each (sweep variant, level), in run order, for the log."""
    groups: dict[str, list[int]] = {}
    for i, r in enumerate(run_info):
        label = f"{r['variant']}, {r['level']}" if "variant" in r else r["level"]
        groups.setdefault(label, []).append(i)
    return list(groups.items())


def summarize(cfg: Table2Config, name: str, method: Method, run_info: list, logs: list) -> dict:
    """Per level: the final evaluation's mean and std over seeds (each seed averaged over
    its targets), and the learning curve (the same statistic at every chunk edge). With a
    sweep, ``levels`` is the first variant's and ``variants`` lists every variant's."""
    steps = [int(np.max(r["env_steps"])) for r in logs]
    variants = sweep_variants(cfg)
    finished = len(logs) == (cfg.online.total_env_steps // cfg.online.chunk_env_steps) + 1
    record = dict(format=RESULT_FORMAT, method=method.name, key=name,
                  column=TABLE2_COLUMNS[name], domain=cfg.domain, seeds=cfg.seeds,
                  levels=_level_stats(cfg, name, run_info, logs, variants[0][0]),
                  env_steps=steps, finished=finished,
                  eval_episodes_per_run=cfg.online.eval_envs, runs=run_info)
    if cfg.sweep:
        record["variants"] = [dict(label=label, values=values,
                                   levels=_level_stats(cfg, name, run_info, logs, label))
                              for label, values in variants]
    return record


def _level_stats(cfg: Table2Config, name: str, run_info: list, logs: list, variant: str) -> dict:
    """summarize's per-level statistics over the runs of one sweep ``variant`` label ("":
    no sweep)."""
    from train import paper_results

    levels = {}
    mine = [i for i, ri in enumerate(run_info) if ri.get("variant", "") == variant]

    def stats(score, runs):  # mean and std over seeds of each seed's mean over its targets
        score = np.asarray(score)
        per_seed = [float(np.mean([score[i] for i in runs
                                   if run_info[i]["seed"] == cfg.seed + s]))
                    for s in range(cfg.seeds)]
        return dict(mean=float(np.mean(per_seed)), std=float(np.std(per_seed)),
                    per_seed=per_seed)

    for lv in cfg.levels:
        runs = [i for i in mine if run_info[i]["level"] == lv]  # this level's runs
        curve = [stats(r["eval_score"], runs) for r in logs]
        final = np.asarray(logs[-1]["eval_score"])
        per_target = {}
        for i in runs:
            per_target.setdefault(run_info[i]["target"], []).append(float(final[i]))
        paper_key = "bc+sac" if name == "bc" else name
        paper = paper_results.TABLE2.get(paper_key)
        row = TABLE2_LEVELS.index(lv) if lv in TABLE2_LEVELS else None
        levels[lv] = dict(
            row=ROW_NAMES.get(lv, lv), mean=curve[-1]["mean"], std=curve[-1]["std"],
            per_seed=curve[-1]["per_seed"],
            per_target={k: float(np.mean(v)) for k, v in per_target.items()},
            curve=curve,
            # the policy before the warm-up (the priors; BC's pretrained policy)
            start=stats(logs[0]["start_score"], runs) if "start_score" in logs[0] else None,
            learner=_learner_medians(logs, runs),
            # final minus the warmed-up policy's score, per run (the same initial states)
            change=stats(final.astype(np.float64)
                         - np.asarray(logs[0]["eval_score"], np.float64), runs),
            # stages whose goal the warmed-up and the final policy reached, within the
            # domain's constraint or not (records before session 39 have none)
            reached=(dict(start=stats(logs[0]["eval_reached"], runs),
                          final=stats(logs[-1]["eval_reached"], runs))
                     if "eval_reached" in logs[-1] else None),
            paper=(dict(mean=paper[row][0], std=paper[row][1])
                   if paper is not None and row is not None else None))
    return levels


# sweep tables' learner columns (record key: header): train_score and train_reward are
# what the sampling policy achieves (stages over the training episodes that ended in the
# last chunk; reward per transition), which tells "explores nothing useful" from "learns
# the wrong thing"
LEARNER_COLUMNS = {"train_score": "train", "train_reward": "reward", "alpha": "alpha",
                   "cost": "c(s)", "q": "Q", "critic_loss": "critic loss",
                   "policy_spread": "spread", "replay_gap": "gap"}
LEARNER_KEYS = tuple(LEARNER_COLUMNS)
# learner columns that records made before session 40 lack ("—" there)
_LEARNER_ADDED = ("policy_spread", "replay_gap")


def _learner_medians(logs: list, runs: list) -> Optional[dict]:
    """Median over ``runs`` (indices) of the last training chunk's training score (over
    the runs where a training episode ended; None if none did), reward per transition,
    temperature, regularizer c(s) (KL to the prior, or log pi), Q, critic loss, and the
    policy's spread and the replay's gap from its mode (means over the chunk; None for the
    last two in records that predate them); None without a trained chunk or the others."""
    if len(logs) < 2 or not runs:
        return None
    last = logs[-1]
    if any(k not in last for k in LEARNER_KEYS + ("train_episodes",)
           if k not in _LEARNER_ADDED):
        return None
    # the training score over the runs where an episode ended, the rest over all runs
    over = {k: runs if k in last else [] for k in LEARNER_KEYS}
    over["train_score"] = [i for i in runs if last["train_episodes"][i] > 0]
    return {k: float(np.median([last[k][i] for i in over[k]])) if over[k] else None
            for k in LEARNER_KEYS}


def _fmt(m, s) -> str:
    return f"{m:.2f} ± {s:.2f}"


def settings_note(online: dict, swept=()) -> str:
    """One line naming the online settings of ``online`` (a record's ``online``:
    ``jsonable(asdict(OnlineConfig))``) that differ from the defaults, the paper's, and the
    SAC preset they are, so that a table read alone says what it ran under. ``swept``: SAC
    names a sweep's variants set, left out (each variant's label gives them). An older
    record is read as :func:`load_records` reads it (``upgraded_online``: the historical
    value of a SAC field added since); any other field it lacks counts as its default."""
    base = jsonable(dataclasses.asdict(OnlineConfig()))
    online = upgraded_online(online)
    have = online.get("sac") or {}
    sac = {k: have[k] for k in base["sac"]  # SACConfig's field order
           if k in have and k not in swept and have[k] != base["sac"][k]}
    rest = {k: v for k, v in online.items()
            if k != "sac" and k in base and v != base[k]}
    preset = next((n for n, p in SAC_PRESETS.items() if p and p == sac), None)
    fmt = lambda d: ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"  # noqa: E731
                              for k, v in d.items())
    line = ("SAC: the paper's settings" if not sac else
            f"SAC settings other than the paper's: {fmt(sac)}"
            + (f" (--sac-preset {preset})" if preset else ""))
    if swept:
        line += f" ({', '.join(swept)}: the variant's)"
    if rest:
        line += f"; schedule other than the default: {fmt(rest)}"
    return line + ".\n"


def _start_note(records: list[dict], levels) -> str:
    """A line with each method's policy before the warm-up (the priors, or BC's pretrained
    policy; what the regularizer pulls towards unless kl_to_warmup), per level."""
    parts = [f"{r['column']} {ROW_NAMES.get(lv, lv)} "
             f"{_fmt(r['levels'][lv]['start']['mean'], r['levels'][lv]['start']['std'])}"
             for r in records for lv in levels if r["levels"][lv].get("start") is not None]
    return ("Before the warm-up (the priors, or BC's pretrained policy): "
            + "; ".join(parts) + ".\n") if parts else ""


def write_table2(cfg: Table2Config, records: list[dict], wall_s: float) -> dict:
    """Writes table2.md, table2.csv, curves.csv, curves.png and table2.json into cfg.out,
    and with a sweep sweep_<method>.md (every variant's curve per level; the others show
    the first variant); returns the JSON record."""
    from train import paper_results

    if cfg.sweep:
        for r in records:
            write_text(os.path.join(cfg.out, f"sweep_{r['key']}.md"),
                       "\n".join(sweep_table(r, lv) for lv in cfg.levels))
    by = {r["key"]: r for r in records}
    cols = [k for k in TABLE2_COLUMNS if k in by or k == "spirl-c"]
    head = ["Level"]
    for k in cols:
        head += [f"{TABLE2_COLUMNS[k]} (ours)", f"{TABLE2_COLUMNS[k]} (paper)"]
    md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows_csv = [["level", "method", "mean", "std", "per_seed", "paper_mean", "paper_std"]]
    for lv in cfg.levels:
        cells = [ROW_NAMES.get(lv, lv)]
        for k in cols:
            paper = paper_results.TABLE2.get("bc+sac" if k == "bc" else k)
            row = TABLE2_LEVELS.index(lv) if lv in TABLE2_LEVELS else None
            pm = paper[row] if paper is not None and row is not None else None
            if k in by:
                c = by[k]["levels"][lv]
                cells.append(_fmt(c["mean"], c["std"]))
                rows_csv.append([lv, TABLE2_COLUMNS[k], f"{c['mean']:.4f}", f"{c['std']:.4f}",
                                 " ".join(f"{v:.4f}" for v in c["per_seed"]),
                                 "" if pm is None else pm[0], "" if pm is None else pm[1]])
            else:
                cells.append("not run")
            cells.append("—" if pm is None else _fmt(*pm))
        md.append("| " + " | ".join(cells) + " |")
    device = jax.devices()[0].device_kind
    cards = sorted({r.get("device", device) for r in records})
    given = [r for r in records if "_path" in r]  # from load_records, not computed here
    elsewhere = "; ".join(f"{r['key']} from {r['_path']} on {r['device']}" for r in given)
    note = (f"\nMean stages completed (0..4) at the last evaluation "
            f"({cfg.online.total_env_steps:,} env steps), {cfg.online.eval_envs} episodes per "
            f"run; mean ± std over {cfg.seeds} seed(s), each seed averaged over its targets. "
            f"Speed domain; Source = source level, Target = Level 3. Targets: "
            + "; ".join(f"{ROW_NAMES.get(lv, lv)} {', '.join(t.name for t in ts)}"
                        for lv, ts in level_targets(cfg).items())
            + f". Card{'s' if len(cards) > 1 else ''}: {', '.join(cards)}; wall {wall_s:.0f} s"
            + (f" (records made elsewhere: {elsewhere})" if given else "")
            + ".\n" + settings_note(jsonable(dataclasses.asdict(cfg.online)),
                                     tuple(name for name, _ in cfg.sweep))
            + (f"SAC settings: the sweep's first variant ({sweep_variants(cfg)[0][0]}); every "
               f"variant in sweep_<method>.md.\n" if cfg.sweep else "")
            + _start_note(records, cfg.levels))
    write_text(os.path.join(cfg.out, "table2.md"), "\n".join(md) + "\n" + note)
    buf = io.StringIO()
    csv.writer(buf).writerows(rows_csv)
    write_text(os.path.join(cfg.out, "table2.csv"), buf.getvalue())
    curves = [["method", "level", "env_steps", "mean", "std", "per_seed"]]
    series = []
    for r in records:
        for lv in cfg.levels:
            pts = []
            for steps, c in zip(r["env_steps"], r["levels"][lv]["curve"]):
                curves.append([r["column"], lv, steps, f"{c['mean']:.4f}", f"{c['std']:.4f}",
                               " ".join(f"{v:.4f}" for v in c["per_seed"])])
                pts.append((steps, c["mean"], c["std"]))
            series.append((r["column"], lv, pts))
    buf = io.StringIO()
    csv.writer(buf).writerows(curves)
    write_text(os.path.join(cfg.out, "curves.csv"), buf.getvalue())
    png = draw_curves(series, [ROW_NAMES.get(lv, lv) for lv in cfg.levels], list(cfg.levels),
                      cfg.online.total_env_steps)
    write_bytes(os.path.join(cfg.out, "curves.png"), png)
    commit, source = loaded_code()
    record = dict(format="duskill-mjx-table2-v1", device=device, cards=cards, seeds=cfg.seeds,
                  seed=cfg.seed, domain=cfg.domain, wall_s=wall_s, commit=commit,
                  source=source,
                  online=jsonable(dataclasses.asdict(cfg.online)),
                  methods={r["key"]: {**{k: v for k, v in r.items() if k not in ("logs", "_path")},
                                      **({"record_from": r["_path"]} if "_path" in r else {})}
                           for r in records})
    write_text(os.path.join(cfg.out, "table2.json"), json.dumps(record, indent=1))
    return record


_COLORS = {"BC+SAC": (214, 39, 40), "SPiRL-c": (31, 119, 180), "DuSkill": (44, 160, 44),
           "SPiRL-c*": (255, 127, 14), "FIST*": (148, 103, 189)}


def draw_curves(series, titles, levels, max_steps: int, width: int = 900,
                height: int = 380, x_label: str = "env steps", x_ticks=None) -> bytes:
    """PNG (bytes) of learning curves: one panel per level, stages completed (0..4)
    against ``x_label`` (env steps; few-shot trajectories for the few-shot curve), a line
    per method with a band of +- std over seeds. Every band is drawn before every line,
    so that no method's band hides another's line, and the legend sits above the plot.

    ``series``: [(method column, level, [(env_steps, mean, std), ...]), ...].
    ``x_ticks``: the x values to mark (None: 7 evenly spaced from 0 to ``max_steps``).
    """
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (width, height), "white")
    d = ImageDraw.Draw(img)
    n = len(levels)
    pw = width // n
    for p, (lv, title) in enumerate(zip(levels, titles)):
        x0, x1 = p * pw + 55, (p + 1) * pw - 15
        y0, y1 = 46, height - 50

        def xy(s, v):
            return (x0 + (x1 - x0) * s / max(max_steps, 1), y1 - (y1 - y0) * v / 4.0)

        d.rectangle([x0, y0, x1, y1], outline=(0, 0, 0))
        for v in range(5):
            y = xy(0, v)[1]
            d.line([x0, y, x1, y], fill=(225, 225, 225))
            d.text((x0 - 18, y - 6), str(v), fill=(0, 0, 0))
        ticks = [max_steps * k / 6 for k in range(7)] if x_ticks is None else x_ticks
        for s in ticks:
            x = xy(s, 0)[0]
            d.line([x, y1, x, y1 + 4], fill=(0, 0, 0))
            d.text((x - 12, y1 + 8), f"{s / 1000:.0f}k" if max_steps >= 6000 else f"{s:.3g}",
                   fill=(0, 0, 0))
        d.text(((x0 + x1) // 2 - 30, 10), f"{title} ({lv})", fill=(0, 0, 0))
        d.text(((x0 + x1) // 2 - 25, height - 22), x_label, fill=(0, 0, 0))
        d.text((p * pw + 2, (y0 + y1) // 2), "stages", fill=(0, 0, 0))
        shown = [(col, pts, _COLORS.get(col, (90, 90, 90))) for col, slv, pts in series
                 if slv == lv and pts]
        for col, pts, color in shown:
            light = tuple(int(c + (255 - c) * 0.75) for c in color)
            band = [xy(s, min(4, m + sd)) for s, m, sd in pts] + \
                   [xy(s, max(0, m - sd)) for s, m, sd in reversed(pts)]
            if len(pts) > 1:
                d.polygon(band, fill=light)
        legend_x = x0
        for col, pts, color in shown:
            line = [xy(s, m) for s, m, _ in pts]
            if len(line) > 1:
                d.line(line, fill=color, width=2)
            for q in line:
                d.ellipse([q[0] - 2, q[1] - 2, q[0] + 2, q[1] + 2], fill=color)
            d.line([legend_x, 32, legend_x + 20, 32], fill=color, width=2)  # one row above
            d.text((legend_x + 25, 26), col, fill=(0, 0, 0))
            legend_x += 40 + 7 * len(col)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def load_records(cfg: Table2Config, paths) -> dict:
    """Finished methods' records made elsewhere (``online/<method>/result.json`` of another
    run, e.g. another GPU call or machine), checked against ``cfg`` so that they join its
    table: {method key: record}.

    A record must be finished, of one of ``cfg.methods`` (one record per method), and made
    with the same domain, seeds, levels x targets x seeds, online settings and model config
    as ``cfg`` would use, and the same pretraining steps where it records them (records
    made before that field existed do not). Its few-shot data is not checked: a record of another machine was
    made on that machine's dataset suite, as with ``duskill-mjx tables``.

    Raises:
      ValueError: before any work, naming the file and what differs.
    """
    if paths and cfg.sweep:
        raise ValueError("--records cannot be combined with a sweep")
    targets = level_targets(cfg)
    expected = [[lv, t.name, cfg.seed + s] for lv in cfg.levels for t in targets[lv]
                for s in range(cfg.seeds)]
    online = json.loads(json.dumps(jsonable(dataclasses.asdict(cfg.online))))
    methods = [m.lower() for m in cfg.methods]
    out = {}
    for path in paths:
        try:
            with open(path) as f:
                rec = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: not a readable online record ({e})") from None
        if not isinstance(rec, dict) or rec.get("format") != RESULT_FORMAT:
            raise ValueError(f"{path} is not a {RESULT_FORMAT} record")
        key = rec.get("key")
        if key not in methods:
            raise ValueError(f"{path} is a record of {key!r}, which --methods lacks "
                             f"({', '.join(methods)})")
        if key in out:
            raise ValueError(f"two records of {key!r}: {out[key]['_path']} and {path}")
        if not rec.get("finished"):
            raise ValueError(f"{path} is an unfinished run; finish it (run table2 on its "
                             "folder again) first")
        method = _method(cfg, key)
        want = dict(domain=cfg.domain, seeds=cfg.seeds, online=online,
                    config=cell_config(method), runs=expected)
        if "pretrain_steps" in rec:  # recorded since session 33's runs
            want["pretrain_steps"] = cfg.pretrain_steps or method.config.num_steps
        try:
            have = dict(rec, runs=[[r["level"], r["target"], r["seed"]] for r in rec["runs"]],
                        online=upgraded_online(rec.get("online")))
        except (KeyError, TypeError):
            raise ValueError(f"{path}: its runs are not a list of level/target/seed "
                             "records") from None
        diff = [k for k in want if have.get(k) != want[k]]
        if diff:
            raise ValueError(f"{path} was made with other settings ({', '.join(diff)}) than "
                             "this table's; pass the same --targets-per-level, --seeds and "
                             "online settings as its run")
        out[key] = {**rec, "_path": path}
    return out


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
    return write_table2(cfg, done, time.perf_counter() - t0)


# ---- presets and CLI ---------------------------------------------------------------------

def tiny_preset() -> dict:
    """Settings small enough for a CPU in a few minutes (a smoke test of the whole path,
    not a result): small networks, 20-step pretraining, 2 envs, 40-step episodes."""
    from duskill_mjx.methods.bc import BCConfig
    from duskill_mjx.methods.spirl import SPiRLConfig

    return dict(
        online=OnlineConfig(total_env_steps=80, num_envs=2, chunk_env_steps=40,
                            updates_per_iteration=2, learning_starts=4, eval_envs=1,
                            max_steps=40, warmup_steps=5,
                            sample_steps=None,
                            sac=SACConfig(hidden=32, depth=2, batch_size=16)),
        model_configs=(("duskill", DuSkillConfig(hidden=32, depth=2, diffusion_steps=5,
                                                 batch_size=32, latent_rho=8, latent_sigma=8)),
                       ("bc", BCConfig(hidden=32, depth=2, batch_size=32)),
                       ("spirl-c", SPiRLConfig(hidden=32, depth=2, batch_size=32, latent=8))),
        pretrain_steps=20, pretrain_chunk=10, targets_per_level=1)


def _online_config(args, base: OnlineConfig) -> OnlineConfig:
    """``base`` with the command's OnlineConfig flags and ``--sac`` settings applied."""
    over = {}
    for arg, field in (("env_steps", "total_env_steps"), ("num_envs", "num_envs"),
                       ("chunk_env_steps", "chunk_env_steps"), ("eval_envs", "eval_envs"),
                       ("max_steps", "max_steps"), ("sample_steps", "sample_steps"),
                       ("warmup_steps", "warmup_steps"), ("updates", "updates_per_iteration")):
        v = getattr(args, arg, None)
        if v is not None:
            over[field] = v
    # the preset first, so that a --sac item overrides one of its settings
    sac = sac_preset(getattr(args, "sac_preset", "paper"), base.sac)
    over["sac"] = dataclasses.replace(sac, **dict(parse_assignments(getattr(args, "sac", None),
                                                                    many=False)))
    return dataclasses.replace(base, **over)


def _table2_config(args, methods, levels, targets=None) -> Table2Config:
    preset = tiny_preset() if args.tiny else {}
    online = _online_config(args, preset.get("online", OnlineConfig()))
    return Table2Config(
        data=args.data, out=args.out, methods=tuple(methods), levels=tuple(levels),
        targets=targets,
        targets_per_level=(preset.get("targets_per_level") if getattr(args, "targets_per_level",
                                                                        None) is None
                           else args.targets_per_level),
        seeds=args.seeds, seed=args.seed,
        pretrain_steps=args.pretrain_steps or preset.get("pretrain_steps"),
        pretrain_chunk=args.pretrain_chunk or preset.get("pretrain_chunk", 5000),
        models=args.models or None, model_configs=preset.get("model_configs", ()),
        online=online, checkpoint_every=args.checkpoint_every,
        sweep=parse_assignments(getattr(args, "sweep", None), many=True))


def cmd_online(args) -> int:
    """``duskill-mjx online``: one method on one target, N seeds vmapped."""
    from duskill_base.xla import enable_compilation_cache

    try:
        cfg = _table2_config(args, [args.method], [args.level],
                             targets=(args.target,) if args.target else None)
        if not args.target:
            cfg = dataclasses.replace(cfg, targets_per_level=1)
        args.target = level_targets(cfg)[args.level][0].name
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    enable_compilation_cache()
    try:
        rec = run_method(cfg, args.method.lower(), log=lambda m: print(m, flush=True))
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    folder = os.path.join(cfg.out, "online", args.method.lower())
    if cfg.sweep:
        table = sweep_table(rec, args.level)
        write_text(os.path.join(folder, "sweep.md"), table)
        print(table, end="")
    c = rec["levels"][args.level]
    print(f"{rec['column']} on {args.target} ({args.level}): {_fmt(c['mean'], c['std'])} "
          f"stages after {rec['env_steps'][-1]} env steps"
          + (" (the sweep's first variant)" if cfg.sweep else "")
          + f"; {os.path.join(folder, 'result.json')}")
    return 0


def sweep_table(record: dict, level: str) -> str:
    """Markdown: one row per sweep variant of ``record`` (run_method's, with a sweep): the
    mean stages completed at every evaluation, the last one's mean ± std over seeds, and
    the learner at the last training chunk (medians over the variant's runs)."""
    steps = record["env_steps"]
    head = ["variant"] + [f"{s // 1000}k" if s % 1000 == 0 and s else str(s) for s in steps] \
        + ["final", "final - 0", "reached 0", "reached"] + list(LEARNER_COLUMNS.values())
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for v in record["variants"]:
        c = v["levels"][level]
        learner = c.get("learner")
        lines.append("| " + " | ".join(
            [v["label"]] + [f"{p['mean']:.2f}" for p in c["curve"]] + [_fmt(c["mean"], c["std"])]
            + [_fmt(c["change"]["mean"], c["change"]["std"]) if c.get("change") else "—"]
            + ([f"{c['reached'][k]['mean']:.2f}" for k in ("start", "final")]
               if c.get("reached") else ["—", "—"])
            + [f"{learner[k]:.3g}" if learner and learner[k] is not None else "—"
               for k in LEARNER_KEYS]) + " |")
    note = _SWEEP_NOTE.format(column=record["column"], level=level, seeds=record["seeds"],
                              episodes=record["eval_episodes_per_run"], card=record["device"])
    return ("\n".join(lines) + "\n\n" + note + "\n"
            + (settings_note(record["online"], tuple(record["variants"][0]["values"]))
               if "online" in record else "")
            + _start_note([record], [level]))


# The sweep table's footnote: what each column is (filled in by sweep_table).
_SWEEP_NOTE = (
    "{column}, {level}, {seeds} seed(s) per variant, {episodes} evaluation episodes per run "
    "and evaluation; final - 0: the final score minus the warmed-up policy's, per run, on "
    "the same initial states (mean ± std over seeds); reached 0, reached: the stages whose "
    "goal the warmed-up and the final policy reached, within the domain's constraint or "
    "not (reached minus the score: the stages the constraint cost); train (the sampling "
    "policy's mean stages in the training episodes that ended in the last chunk; the "
    "training envs reset together, so those episodes are of one phase: compare it between "
    "variants, not chunks), reward "
    "(its replayed reward per transition: the env's, the shaping part weighted by "
    "dense_reward), alpha, c(s) (the regularizer: KL to the prior, or to the warmed-up "
    "policy with kl_to_warmup=1), Q, critic loss, spread (the mean |u - mode| of the "
    "policy's samples, per action dim) and gap (the replayed actions' mean |u - mode|): the "
    "last training chunk's means, median over the variant's runs; card: {card}.")


def cmd_table2(args) -> int:
    """``duskill-mjx table2``: Table 2 (speed; Source and Target) for each method."""
    from duskill_base.xla import enable_compilation_cache

    try:
        cfg = _table2_config(args, args.methods, TABLE2_LEVELS)
        level_targets(cfg)
        load_records(cfg, args.records)  # refused before any work
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    enable_compilation_cache()
    try:
        run_table2(cfg, log=lambda m: print(m, flush=True), records=args.records)
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    with open(os.path.join(cfg.out, "table2.md")) as f:
        print(f.read())
    print(f"wrote table2.md, table2.csv, curves.csv, curves.png, table2.json to {cfg.out}")
    return 0


def _common_args(p) -> None:
    p.add_argument("--data", required=True, help="dataset folder (from `duskill-mjx datasets`)")
    p.add_argument("--seeds", type=int, default=3, help="seeds per target (default 3)")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--models", default="", help="a Table-1 output folder: reuse its "
                   "models/<method>/speed_<level> pretrained parameters instead of pretraining")
    p.add_argument("--pretrain-steps", type=int, default=0, help="default: the method's (1e5)")
    p.add_argument("--pretrain-chunk", type=int, default=0, help="default 5000")
    p.add_argument("--env-steps", type=int, default=None, help="env steps per run (3e5)")
    p.add_argument("--num-envs", type=int, default=None, help="training envs per run (50)")
    p.add_argument("--chunk-env-steps", type=int, default=None,
                   help="env steps between evaluations/checkpoints (50000)")
    p.add_argument("--eval-envs", type=int, default=None, help="evaluation episodes (10)")
    p.add_argument("--max-steps", type=int, default=None, help="episode cap (env's 3000)")
    p.add_argument("--sample-steps", type=int, default=None,
                   help="DuSkill decoder sampler steps (default: the full K = 50)")
    p.add_argument("--warmup-steps", type=int, default=None, help="warm-up updates (1000)")
    p.add_argument("--updates", type=int, default=None, help="SAC updates per iteration")
    p.add_argument("--checkpoint-every", type=int, default=1, help="chunks between checkpoints")
    p.add_argument("--sac-preset", default="paper", choices=list(SAC_PRESETS),
                   help="a bundle of SAC settings, applied before --sac: paper (the default, "
                   "the paper's SAC) or awac (" + ", ".join(
                       f"{k}={v:g}" for k, v in SAC_PRESETS["awac"].items())
                   + ": the setting that held the warm-up in Table 2 on the H100)")
    p.add_argument("--sac", action="append", metavar="NAME=VALUE",
                   help="a SAC setting for every run (repeatable): "
                   + ", ".join(SWEEPABLE + STATIC_SAC))
    p.add_argument("--sweep", action="append", metavar="NAME=V1,V2",
                   help="run every combination of these SAC settings side by side in one "
                        "program, the same seeds in each (repeatable; names as --sac); "
                        "writes sweep.md (online) or sweep_<method>.md (table2), and the "
                        "tables and curves show the first combination")
    p.add_argument("--tiny", action="store_true", help="CPU smoke-test preset: tiny networks, "
                   "80 env steps, 40-step episodes, 1 target per level (not a result)")


def add_online_parsers(subparsers) -> None:
    """Registers ``online`` and ``table2`` on the CLI's subparsers."""
    from experts.suite import LEVELS

    o = subparsers.add_parser(
        "online", help="online SAC from a pretrained model on one target",
        description="Pretrains the method on DATA/speed/<level>/train.npz (or reuses "
        "--models), warms its policy up on one trajectory of the target's few-shot set, then "
        "trains it online with SAC in MJX (skill level with the KL to the priors for DuSkill, "
        "action level for BC), N seeds vmapped in one program; evaluations every "
        "--chunk-env-steps. Running it again on the same --out resumes.")
    _common_args(o)
    o.add_argument("--method", default="duskill", choices=list(TABLE2_METHODS))
    o.add_argument("--level", default="level3", choices=list(LEVELS))
    o.add_argument("--target", default="",
                   help="few-shot config name of the level, e.g. puck-button-drawer-door_0-6-2-2 "
                        "(default: the level's first)")
    o.add_argument("--out", default="out/online", help="run folder (default %(default)s)")
    o.set_defaults(func=cmd_online)

    t = subparsers.add_parser(
        "table2", help="the paper's Table 2 (online RL, speed) and learning curves",
        description="For each method (default BC+SAC and DuSkill): pretraining on the source "
        "and Level-3 training sets (or --models), then every online run (both levels x their "
        "few-shot targets x seeds) in one program; writes table2.md/.csv with the paper's "
        "numbers, curves.csv/.png (evaluation vs env steps) and table2.json. Resumes from "
        "--out.")
    _common_args(t)
    t.add_argument("--methods", nargs="+", default=list(TABLE2_METHODS),
                   choices=list(TABLE2_METHODS))
    t.add_argument("--targets-per-level", type=int, default=None,
                   help="run only each level's first N few-shot targets (default: all, "
                        "Source 3 and Level 3 9)")
    t.add_argument("--records", nargs="+", default=[], metavar="RESULT_JSON",
                   help="finished methods' records made elsewhere (another call's or "
                        "machine's online/<method>/result.json), used instead of computing "
                        "those methods; each must match this run's settings")
    t.add_argument("--out", default="out/table2", help="output folder (default %(default)s)")
    t.set_defaults(func=cmd_table2)


__all__ = ["TABLE2_COLUMNS", "TABLE2_LEVELS", "TABLE2_METHODS", "Table2Config",
           "add_online_parsers", "cmd_online", "cmd_table2", "draw_curves", "level_targets",
           "load_records", "run_method", "run_table2", "summarize", "sweep_table", "sweep_variants",
           "tiny_preset", "train_method", "write_table2"]
