"""Table 2's records and report: a method's record from its runs' logs (:func:`summarize`),
records made elsewhere read back (:func:`load_records`), and the Markdown, CSV, curves and
JSON of a table (:func:`write_table2`) and of a sweep (:func:`sweep_table`)."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
from typing import Optional

import jax
import numpy as np

from duskill_base.files import jsonable, write_text
from duskill_base.provenance import loaded_code
from duskill_mjx.method import Method
from duskill_mjx.methods import make_method
from duskill_mjx.online_config import OnlineConfig
from train import paper_results
from train.cells import cell_config
from train.plots import learning_curves_figure, save_figure
from train.table2_config import (
    RESULT_FORMAT,
    ROW_NAMES,
    TABLE2_COLUMNS,
    TABLE2_LEVELS,
    Table2Config,
    level_targets,
    sweep_variants,
)


def table2_method(cfg: Table2Config, name: str) -> Method:
    """The Method of registry name ``name`` with ``cfg``'s model config for it."""
    return make_method(name, dict(cfg.model_configs).get(name))


# ---- records -------------------------------------------------------------------------------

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
            start=stats(logs[0]["start_score"], runs),
            learner=_learner_medians(logs, runs),
            # final minus the warmed-up policy's score, per run (the same initial states)
            change=stats(final.astype(np.float64)
                         - np.asarray(logs[0]["eval_score"], np.float64), runs),
            # stages whose goal the warmed-up and the final policy reached, within the
            # domain's constraint or not
            reached=dict(start=stats(logs[0]["eval_reached"], runs),
                         final=stats(logs[-1]["eval_reached"], runs)),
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


def _learner_medians(logs: list, runs: list) -> Optional[dict]:
    """Median over ``runs`` (indices) of the last training chunk's training score (over
    the runs where a training episode ended; None if none did), reward per transition,
    temperature, regularizer c(s) (KL to the prior, or log pi), Q, critic loss, and the
    policy's spread and the replay's gap from its mode (means over the chunk); None
    without a trained chunk."""
    if len(logs) < 2 or not runs:
        return None
    last = logs[-1]
    # the training score over the runs where an episode ended, the rest over all runs
    over = {k: runs for k in LEARNER_KEYS}
    over["train_score"] = [i for i in runs if last["train_episodes"][i] > 0]
    return {k: float(np.median([last[k][i] for i in over[k]])) if over[k] else None
            for k in LEARNER_KEYS}


def load_records(cfg: Table2Config, paths) -> dict:
    """Finished methods' records made elsewhere (``online/<method>/result.json`` of another
    run, e.g. another GPU call or machine), checked against ``cfg`` so that they join its
    table: {method key: record}.

    A record must be finished, of one of ``cfg.methods`` (one record per method), and made
    with the same domain, seeds, levels x targets x seeds, online settings, model config
    and pretraining steps as ``cfg`` would use. Its few-shot data is not checked: a record
    of another machine was made on that machine's dataset suite, as with ``duskill-mjx
    tables``.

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
        method = table2_method(cfg, key)
        want = dict(domain=cfg.domain, seeds=cfg.seeds, online=online,
                    config=cell_config(method), runs=expected,
                    pretrain_steps=cfg.pretrain_steps or method.config.num_steps)
        try:
            have = dict(rec, runs=[[r["level"], r["target"], r["seed"]] for r in rec["runs"]])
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


# ---- report --------------------------------------------------------------------------------

def fmt_mean_std(m, s) -> str:
    return f"{m:.2f} ± {s:.2f}"


def settings_note(online: dict, swept=()) -> str:
    """One line naming the online settings of ``online`` (a record's ``online``:
    ``jsonable(asdict(OnlineConfig))``) that differ from the defaults, the paper's, so
    that a table read alone says what it ran under. ``swept``: SAC names a sweep's
    variants set, left out (each variant's label gives them)."""
    base = jsonable(dataclasses.asdict(OnlineConfig()))
    have = online["sac"]
    sac = {k: have[k] for k in base["sac"]  # SACConfig's field order
           if k not in swept and have[k] != base["sac"][k]}
    rest = {k: v for k, v in online.items()
            if k != "sac" and k in base and v != base[k]}
    fmt = lambda d: ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"  # noqa: E731
                              for k, v in d.items())
    line = ("SAC: the paper's settings" if not sac else
            f"SAC settings other than the paper's: {fmt(sac)}")
    if swept:
        line += f" ({', '.join(swept)}: the variant's)"
    if rest:
        line += f"; schedule other than the default: {fmt(rest)}"
    return line + ".\n"


def _start_note(records: list[dict], levels) -> str:
    """A line with each method's policy before the warm-up (the priors, or BC's pretrained
    policy), per level."""
    parts = [f"{r['column']} {ROW_NAMES.get(lv, lv)} "
             f"{fmt_mean_std(r['levels'][lv]['start']['mean'], r['levels'][lv]['start']['std'])}"
             for r in records for lv in levels]
    return ("Before the warm-up (the priors, or BC's pretrained policy): "
            + "; ".join(parts) + ".\n") if parts else ""


def write_table2(cfg: Table2Config, records: list[dict], wall_s: float) -> dict:
    """Writes table2.md, table2.csv, curves.csv, curves.png (.pdf) and table2.json into cfg.out,
    and with a sweep sweep_<method>.md (every variant's curve per level; the others show
    the first variant); returns the JSON record."""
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
                cells.append(fmt_mean_std(c["mean"], c["std"]))
                rows_csv.append([lv, TABLE2_COLUMNS[k], f"{c['mean']:.4f}", f"{c['std']:.4f}",
                                 " ".join(f"{v:.4f}" for v in c["per_seed"]),
                                 "" if pm is None else pm[0], "" if pm is None else pm[1]])
            else:
                cells.append("not run")
            cells.append("—" if pm is None else fmt_mean_std(*pm))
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
    for r in records:
        for lv in cfg.levels:
            for steps, c in zip(r["env_steps"], r["levels"][lv]["curve"]):
                curves.append([r["column"], lv, steps, f"{c['mean']:.4f}", f"{c['std']:.4f}",
                               " ".join(f"{v:.4f}" for v in c["per_seed"])])
    buf = io.StringIO()
    csv.writer(buf).writerows(curves)
    write_text(os.path.join(cfg.out, "curves.csv"), buf.getvalue())
    save_figure(learning_curves_figure(records, levels=cfg.levels),
                os.path.join(cfg.out, "curves.png"))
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
            [v["label"]] + [f"{p['mean']:.2f}" for p in c["curve"]]
            + [fmt_mean_std(c["mean"], c["std"])]
            + [fmt_mean_std(c["change"]["mean"], c["change"]["std"])]
            + [f"{c['reached'][k]['mean']:.2f}" for k in ("start", "final")]
            + [f"{learner[k]:.3g}" if learner and learner[k] is not None else "—"
               for k in LEARNER_KEYS]) + " |")
    note = _SWEEP_NOTE.format(column=record["column"], level=level, seeds=record["seeds"],
                              episodes=record["eval_episodes_per_run"], card=record["device"])
    return ("\n".join(lines) + "\n\n" + note + "\n"
            + settings_note(record["online"], tuple(record["variants"][0]["values"]))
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
    "dense_reward), alpha, c(s) (the regularizer: KL to the prior, or log pi at the action "
    "level), Q, critic loss, spread (the mean |u - mode| of the "
    "policy's samples, per action dim) and gap (the replayed actions' mean |u - mode|): the "
    "last training chunk's means, median over the variant's runs; card: {card}.")


__all__ = ["LEARNER_COLUMNS", "fmt_mean_std", "load_records", "settings_note", "summarize",
           "sweep_table", "table2_method", "write_table2"]
