"""The ``online`` and ``table2`` commands: their flags (:func:`add_online_parsers`, which
``train.cli`` calls with its subparsers), the parsing of their values into typed configs
(:func:`parse_assignments`, :func:`online_config`, :func:`table2_config`) and their
``cmd_`` functions."""

from __future__ import annotations

import argparse
import dataclasses
import os
import typing

from duskill_base.distributed import on_main
from duskill_base.files import write_text
from duskill_base.progress import log
from duskill_base.xla import enable_compilation_cache
from duskill_mjx.online_config import OnlineConfig, schedule
from duskill_mjx.sac import SWEEPABLE, SACConfig
from experts import suite
from experts.suite import LEVELS
from train.cli_args import (
    check_data,
    check_folder,
    count,
    fail,
    flag_errors,
    lower,
    remove_run,
    seed,
)
from train.presets import tiny_preset
from train.table2 import run_method, run_table2
from train.table2_config import TABLE2_LEVELS, TABLE2_METHODS, Table2Config, level_targets
from train.table2_report import fmt_mean_std, load_records, sweep_table, table2_method

# the configs' names in library messages -> the flags of online and table2
FLAGS = {"OnlineConfig.total_env_steps": "--env-steps", "total_env_steps": "--env-steps",
         "OnlineConfig.chunk_env_steps": "--chunk-env-steps",
         "OnlineConfig.num_envs": "--num-envs", "num_envs": "--num-envs",
         "OnlineConfig.eval_envs": "--eval-envs", "OnlineConfig.max_steps": "--max-steps",
         "OnlineConfig.sample_steps": "--sample-steps",
         "OnlineConfig.warmup_steps": "--warmup-steps",
         "OnlineConfig.updates_per_iteration": "--updates",
         "Table2Config.seeds": "--seeds", "Table2Config.pretrain_chunk": "--pretrain-chunk",
         "PretrainConfig.chunk": "--pretrain-chunk",
         "Table2Config.checkpoint_every": "--checkpoint-every",
         "Table2Config.targets_per_level": "--targets-per-level",
         "targets_per_level": "--targets-per-level", "seeds=": "--seeds ",
         "SACConfig.": "--sac / --sweep setting "}

# the per-run SAC settings that are ints (SACConfig's annotations); the others are floats
INT_SETTINGS = frozenset(n for n in SWEEPABLE if typing.get_type_hints(SACConfig)[n] is int)


def _sac_value(name: str, text: str):
    """A --sac / --sweep value of SACConfig field ``name`` (an int for an int field, else a
    float); ValueError naming both if ``name`` is no per-run SAC setting or ``text`` no
    number of that kind."""
    if name not in SWEEPABLE:
        raise ValueError(f"unknown SAC setting {name!r}; known: {', '.join(SWEEPABLE)}")
    kind, what = (int, "an integer") if name in INT_SETTINGS else (float, "a number")
    try:
        return kind(text)
    except ValueError:
        raise ValueError(f"{name}={text!r}: the value must be {what}") from None


def parse_assignments(items, many: bool) -> tuple:
    """((name, value), ...) from ``--sac NAME=VALUE`` items, or ((name, (value, ...)), ...)
    from ``--sweep NAME=V1,V2`` items (``many``).

    Raises:
      ValueError: an item without '=', an unknown name, a value that is no number, or a
        name given twice; the message names the flag and the item.
    """
    flag = "--sweep" if many else "--sac"
    out, seen = [], set()
    for item in items or ():
        name, eq, text = item.partition("=")
        name = name.strip().replace("-", "_")
        if not eq or not text.strip():
            raise ValueError(f"{flag} {item!r}: expected NAME=VALUE" + (",VALUE..." if many
                                                                         else ""))
        if name in seen:
            raise ValueError(f"{flag} {item!r}: {name} is given twice")
        seen.add(name)
        try:
            if many:
                out.append((name, tuple(_sac_value(name, t.strip()) for t in text.split(","))))
            else:
                out.append((name, _sac_value(name, text.strip())))
        except ValueError as e:
            raise ValueError(f"{flag} {item!r}: {e}") from None
    return tuple(out)


def online_config(args: argparse.Namespace, base: OnlineConfig) -> OnlineConfig:
    """``base`` with the command's OnlineConfig flags and ``--sac`` settings applied."""
    over = {}
    for arg, field in (("env_steps", "total_env_steps"), ("num_envs", "num_envs"),
                       ("chunk_env_steps", "chunk_env_steps"), ("eval_envs", "eval_envs"),
                       ("max_steps", "max_steps"), ("sample_steps", "sample_steps"),
                       ("warmup_steps", "warmup_steps"), ("updates", "updates_per_iteration")):
        v = getattr(args, arg, None)
        if v is not None:
            over[field] = v
    over["sac"] = dataclasses.replace(base.sac, **dict(parse_assignments(
        getattr(args, "sac", None), many=False)))
    return dataclasses.replace(base, **over)


def table2_config(args: argparse.Namespace, methods, levels, targets=None) -> Table2Config:
    """The Table2Config of a command's flags (``--tiny``: :func:`train.presets.tiny_preset`
    under them) for ``methods`` at ``levels`` (``targets``: target names, None: all)."""
    preset = tiny_preset() if args.tiny else {}
    online = online_config(args, preset.get("online", OnlineConfig()))

    def flag(name, default=None):  # a flag's value, else the preset's, else the default
        v = getattr(args, name, None)
        return v if v is not None else preset.get(name, default)

    return Table2Config(
        data=args.data, out=args.out, methods=tuple(methods), levels=tuple(levels),
        targets=targets, targets_per_level=flag("targets_per_level"),
        seeds=args.seeds, seed=args.seed,
        pretrain_steps=flag("pretrain_steps"), pretrain_chunk=flag("pretrain_chunk", 5000),
        models=args.models or None, model_configs=preset.get("model_configs", ()),
        online=online, checkpoint_every=args.checkpoint_every,
        sweep=parse_assignments(getattr(args, "sweep", None), many=True))


def check_run(cfg: Table2Config) -> None:
    """Checks what a run of ``cfg`` would refuse only after work: each method's online
    schedule (the chunk's env steps against its envs and horizon) and pretraining chunk,
    the --models folder, and the datasets it reads."""
    for name in cfg.methods:
        method = table2_method(cfg, name.lower())
        if method.online_agent is None:
            fail(f"--method {name}: the method has no online (SAC) variant")
        agent = method.online_agent(sample_steps=cfg.online.sample_steps)
        with flag_errors(names=FLAGS):
            schedule(cfg.online, agent.horizon, 1 << 30)
        steps = cfg.pretrain_steps or method.config.num_steps
        if not cfg.models and steps % cfg.pretrain_chunk:
            fail(f"--pretrain-steps {steps} is not a multiple of --pretrain-chunk "
                 f"{cfg.pretrain_chunk}; give a --pretrain-chunk that divides it")
    if cfg.models and not os.path.isdir(cfg.models):
        fail(f"--models {cfg.models!r} is not a folder")
    with flag_errors(names=FLAGS):
        targets = level_targets(cfg)
    needs = [(cfg.domain, lv, "fewshot", t.name) for lv, ts in targets.items() for t in ts]
    if not cfg.models:
        needs += [(cfg.domain, lv, "train", None) for lv in cfg.levels]
    check_data(cfg.data, needs, "the run")


def cmd_online(args) -> int:
    """``duskill-mjx online``: one method on one target, N seeds vmapped."""
    check_folder("--out", args.out)
    with flag_errors(names=FLAGS):
        cfg = table2_config(args, [args.method], [args.level],
                            targets=(args.target,) if args.target else None)
        if not args.target:
            cfg = dataclasses.replace(cfg, targets_per_level=1)
    known = [t.name for t in suite.configs(args.level, "fewshot")]
    if args.target and args.target not in known:
        fail(f"--target {args.target!r} is no few-shot target of --level {args.level}; "
             f"known: {', '.join(known)}")
    check_run(cfg)
    args.target = level_targets(cfg)[args.level][0].name
    runs = [os.path.join(cfg.out, part, args.method) for part in ("online", "pretrain")]
    def start() -> str:  # process 0 alone removes a run (several processes: one folder)
        if args.overwrite and any(os.path.isdir(r) for r in runs):
            for r in runs:
                remove_run(r)
            return "deleted"
        return "resuming" if os.path.isdir(runs[0]) else "new"

    how = on_main("online-out", start)
    if how == "deleted":
        log(f"--overwrite: deleted the {args.method} run in {cfg.out}; starting afresh")
    elif how == "resuming":
        log(f"resuming the {args.method} run in {cfg.out} (--overwrite starts it afresh)")
    enable_compilation_cache()
    with flag_errors(names=FLAGS):
        rec = run_method(cfg, args.method, log=log)
    folder = os.path.join(cfg.out, "online", args.method)
    if cfg.sweep:
        table = sweep_table(rec, args.level)
        on_main("online-sweep", lambda: write_text(os.path.join(folder, "sweep.md"), table))
        log(table.rstrip("\n"))
    c = rec["levels"][args.level]
    log(f"{rec['column']} on {args.target} ({args.level}): {fmt_mean_std(c['mean'], c['std'])} "
        f"stages after {rec['env_steps'][-1]} env steps"
        + (" (the sweep's first variant)" if cfg.sweep else "")
        + f"; {os.path.join(folder, 'result.json')}")
    return 0


def cmd_table2(args) -> int:
    """``duskill-mjx table2``: Table 2 (speed; Source and Target) for each method."""
    check_folder("--out", args.out)
    with flag_errors(names=FLAGS):
        cfg = table2_config(args, args.methods, TABLE2_LEVELS)
        load_records(cfg, args.records)  # refused before any work
    check_run(cfg)
    enable_compilation_cache()
    with flag_errors(names=FLAGS):
        run_table2(cfg, log=log, records=args.records)
    def table() -> str:  # process 0 wrote it (another host may not see the folder)
        with open(os.path.join(cfg.out, "table2.md")) as f:
            return f.read()

    log(on_main("table2-md", table))
    log(f"wrote table2.md, table2.csv, curves.csv, curves.png, table2.json to {cfg.out}")
    return 0


def common_args(p: argparse.ArgumentParser) -> None:
    """The flags ``online`` and ``table2`` share. Those of OnlineConfig default to None:
    the config's value (the paper's), or with --tiny the tiny preset's."""
    p.add_argument("--data", required=True, help="dataset folder (from `duskill-mjx datasets`)")
    p.add_argument("--seeds", type=count(1, 4096), default=3,
                   help="seeds per target (default %(default)s)")
    p.add_argument("--seed", type=seed, default=0, help="first seed (default %(default)s)")
    p.add_argument("--models", default="", help="a Table-1 output folder: reuse its "
                   "models/<method>/speed_<level> pretrained parameters instead of pretraining "
                   "(default: pretrain)")
    p.add_argument("--pretrain-steps", type=count(), default=None,
                   help="pretraining steps (default: the method's, 1e5; --tiny 20)")
    p.add_argument("--pretrain-chunk", type=count(), default=None,
                   help="pretraining steps per chunk (default 5000; --tiny 10)")
    p.add_argument("--env-steps", type=count(), default=None,
                   help="env steps per run (default 3e5; --tiny 80)")
    p.add_argument("--num-envs", type=count(1, 1 << 20), default=None,
                   help="training envs per run (default 50; --tiny 2)")
    p.add_argument("--chunk-env-steps", type=count(), default=None,
                   help="env steps between evaluations and checkpoints, dividing --env-steps "
                   "(default 50000; --tiny 40)")
    p.add_argument("--eval-envs", type=count(1, 1 << 20), default=None,
                   help="evaluation episodes (default 10; --tiny 1)")
    p.add_argument("--max-steps", type=count(), default=None,
                   help="episode cap (default: the env's 3000; --tiny 40)")
    p.add_argument("--sample-steps", type=count(), default=None,
                   help="DuSkill decoder sampler steps (default: the full K = 50)")
    p.add_argument("--warmup-steps", type=count(0), default=None,
                   help="warm-up updates, 0 for none (default 1000; --tiny 5)")
    p.add_argument("--updates", type=count(), default=None,
                   help="SAC updates per iteration (default: the number of envs for a skill "
                   "agent, 8 for an action agent; --tiny 2)")
    p.add_argument("--checkpoint-every", type=count(), default=1,
                   help="chunks between checkpoints (default %(default)s)")
    p.add_argument("--sac", action="append", metavar="NAME=VALUE",
                   help="a SAC setting for every run (repeatable; default: none): "
                   + ", ".join(SWEEPABLE))
    p.add_argument("--sweep", action="append", metavar="NAME=V1,V2",
                   help="run every combination of these SAC settings side by side in one "
                        "program, the same seeds in each (repeatable; names as --sac; "
                        "default: none); writes sweep.md (online) or sweep_<method>.md "
                        "(table2), and the tables and curves show the first combination")
    p.add_argument("--tiny", action="store_true", help="CPU smoke-test preset: tiny networks, "
                   "80 env steps, 40-step episodes, 1 target per level (not a result; "
                   "default: off)")


def add_online_parsers(subparsers) -> None:
    """Registers ``online`` and ``table2`` on the CLI's subparsers (the object
    ``ArgumentParser.add_subparsers`` returns)."""
    o = subparsers.add_parser(
        "online", help="online SAC from a pretrained model on one target",
        description="Pretrains the method on DATA/speed/<level>/train.npz (or reuses "
        "--models), warms its policy up on one trajectory of the target's few-shot set, then "
        "trains it online with SAC in MJX (skill level, a residual on the warmed-up policy, "
        "for DuSkill and SPiRL-c; action level for BC), N seeds vmapped in one program; "
        "evaluations every --chunk-env-steps. Running it again on the same --out resumes; "
        "--overwrite deletes the method's run there (OUT/online/METHOD, OUT/pretrain/METHOD) "
        "and starts afresh.")
    common_args(o)
    o.add_argument("--method", default="duskill", type=lower, choices=list(TABLE2_METHODS),
                   help="default %(default)s")
    o.add_argument("--level", default="level3", choices=list(LEVELS), help="default %(default)s")
    o.add_argument("--target", default="",
                   help="few-shot config name of the level, e.g. puck-button-drawer-door_0-6-2-2 "
                        "(default: the level's first)")
    o.add_argument("--out", default="out/online", help="run folder (default %(default)s)")
    o.add_argument("--overwrite", action="store_true",
                   help="delete the method's run in OUT and start afresh (default: resume it)")
    o.set_defaults(func=cmd_online)

    t = subparsers.add_parser(
        "table2", help="the paper's Table 2 (online RL, speed) and learning curves",
        description="For each method (default BC+SAC, SPiRL-c and DuSkill): pretraining on "
        "the source and Level-3 training sets (or --models), then every online run (both "
        "levels x their few-shot targets x seeds) in one program; writes table2.md/.csv with "
        "the paper's numbers, curves.csv/.png (evaluation vs env steps) and table2.json. "
        "Resumes from --out.")
    common_args(t)
    t.add_argument("--methods", nargs="+", default=list(TABLE2_METHODS), type=lower,
                   choices=list(TABLE2_METHODS), metavar="METHOD",
                   help=f"of {', '.join(TABLE2_METHODS)} (default: all)")
    t.add_argument("--targets-per-level", type=count(), default=None,
                   help="run only each level's first N few-shot targets (default: all, "
                        "Source 3 and Level 3 9; --tiny 1)")
    t.add_argument("--records", nargs="+", default=[], metavar="RESULT_JSON",
                   help="finished methods' records made elsewhere (another call's or "
                        "machine's online/<method>/result.json), used instead of computing "
                        "those methods; each must match this run's settings (default: none)")
    t.add_argument("--out", default="out/table2", help="output folder (default %(default)s)")
    t.set_defaults(func=cmd_table2)


__all__ = ["FLAGS", "add_online_parsers", "check_run", "cmd_online", "cmd_table2", "common_args",
           "online_config", "parse_assignments", "table2_config"]
