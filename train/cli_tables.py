"""The ``duskill-mjx`` commands of the few-shot tables: ``table1`` (Table 1; Table 3 with
the ablations), ``tables`` (one table from the cells of several runs), ``embeddings``
(the embedding figure and probes of a pretrained DuSkill), ``generalization`` (held-out
targets and domain shift on a Table-1 run's models, :mod:`train.cli_generalization`) and
``reproduce`` (Tables 1-3 and the few-shot curve in one command). :mod:`train.cli` adds
them to its parser."""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

from duskill_base.progress import log, working
from duskill_base.xla import enable_compilation_cache
from duskill_mjx.data import to_device
from duskill_mjx.fewshot import FewShotConfig
from duskill_mjx.methods import method_names
from envs.tasks import DOMAINS
from experts import suite
from experts.dataset_format import concat_trajectories
from experts.manifest import load_dataset, read_manifest
from experts.suite import LEVELS
from train import reproduce
from train.cells import gather_cells
from train.cli_args import (
    check_data,
    check_folder,
    check_outputs,
    count,
    fail,
    flag_errors,
    integer,
    lower,
    seed,
)
from train.cli_generalization import add_generalization_parser
from train.embeddings import (
    OUTPUT_FILES,
    PROJECTIONS,
    embedding_report,
    fmt_score,
    load_pretrained,
)
from train.presets import TABLE_PRESETS, table_preset
from train.table1 import missing_cells, run_table
from train.table_config import TableConfig, parse_config_overrides, sampler_items, table_method
from train.table_report import source_wall, write_tables

# TableConfig's and PretrainConfig's names in library messages -> table1's flags
_TABLE1_FLAGS = {"TableConfig.pretrain_steps": "--pretrain-steps",
                 "TableConfig.chunk": "--pretrain-chunk",
                 "PretrainConfig.chunk": "--pretrain-chunk",
                 "pretrain_steps": "--pretrain-steps", "TableConfig.seeds": "--seeds",
                 "TableConfig.episodes": "--episodes", "FewShotConfig.steps": "--fewshot-steps"}


def table_needs(domains, levels) -> list:
    """(domain, level, split, target) of every dataset a table of ``domains`` x
    ``levels`` reads: each level's train set and each of its few-shot sets."""
    return [(d, lv, split, t.name if split == "fewshot" else None)
            for d in domains for lv in levels
            for split in ("train", "fewshot")
            for t in (suite.configs(lv, "fewshot") if split == "fewshot" else [None])]


def cmd_table1(args) -> int:
    """Few-shot tables (Table 1, and Table 3 with --methods du hdu duskill)."""
    check_folder("--out", args.out)
    with flag_errors(names=_TABLE1_FLAGS):
        items = list(args.config or []) + sampler_items(args.methods, args.sample_steps)
        overrides = {m: dict(kw) for m, kw in parse_config_overrides(items, args.methods)}
        cfg = TableConfig(data=args.data, out=args.out, methods=tuple(args.methods),
                          domains=tuple(args.domains), levels=tuple(args.levels),
                          seeds=args.seeds, episodes=args.episodes,
                          pretrain_steps=args.pretrain_steps, chunk=args.pretrain_chunk,
                          fewshot=FewShotConfig(steps=args.fewshot_steps),
                          max_steps=args.max_steps, seed=args.seed,
                          method_overrides=tuple(overrides.items()))
    for m in cfg.methods:
        steps = (args.pretrain_steps if args.pretrain_steps is not None
                 else table_method(cfg, m).config.num_steps)
        if steps % min(args.pretrain_chunk, steps):
            fail(f"--pretrain-steps {steps} is not a multiple of --pretrain-chunk "
                 f"{args.pretrain_chunk}; give a --pretrain-chunk that divides it")
    check_data(args.data, table_needs(cfg.domains, cfg.levels),
               f"--domains {' '.join(cfg.domains)} --levels {' '.join(cfg.levels)}")
    with flag_errors(f"--out {args.out!r}", _TABLE1_FLAGS):
        missing_cells(cfg)  # every cached cell, checked before any work
    enable_compilation_cache()

    t0 = time.time()
    with flag_errors(names=_TABLE1_FLAGS):
        run_table(cfg, log=log)
    with open(os.path.join(cfg.out, "table1.md")) as f:
        log(f.read())
    log(f"wrote {cfg.out}/table1.md, table1.csv, table1.json in {time.time() - t0:.1f} s")
    return 0


def cmd_tables(args) -> int:
    """Gathers the cells of several table runs into --out and writes one table of them."""
    check_folder("--out", args.out)
    if os.sep in args.name or "/" in args.name or args.name in ("", ".", ".."):
        fail(f"--name {args.name!r} must be a file name without a folder")
    paths = check_outputs("--out", args.out, [f"{args.name}.{ext}" for ext in ("md", "csv",
                                                                            "json")],
                          args.overwrite)
    for src in args.sources:
        if not os.path.isdir(src):
            fail(f"SOURCE {src!r} is not a folder")
    with flag_errors():
        # --methods, --domains, --levels and the sources' own tables are checked before
        # any cell is copied
        walls = {src: source_wall(src, args.name) for src in args.sources}
        TableConfig(data="-", out=args.out, methods=tuple(args.methods or ["duskill"]),
                    domains=tuple(args.domains), levels=tuple(args.levels))
        keys = gather_cells(args.sources, args.out, overwrite=args.overwrite,
                            methods=tuple(args.methods or ()) or None,
                            domains=tuple(args.domains),
                            levels=tuple(args.levels))
        if not keys:
            raise ValueError(f"no cells of the selected methods, domains and levels in "
                             f"{', '.join(args.sources)}")
        found = {m for m, _, _ in keys}
        methods = args.methods or [m for m in method_names() if m in found]
        cfg = TableConfig(data="-", out=args.out, methods=tuple(methods),
                          domains=tuple(args.domains), levels=tuple(args.levels))
    write_tables(cfg, wall_s=None, name=args.name, gathered_from=walls)
    with open(paths[0]) as f:
        log(f.read())
    log(f"gathered {len(keys)} cells into {args.out}/cells; wrote {args.out}/{args.name}.md, "
        f".csv, .json")
    return 0


def cmd_embeddings(args) -> int:
    """``duskill-mjx embeddings``: see :func:`add_embeddings_parser`."""
    check_outputs("--out", args.out, OUTPUT_FILES, args.overwrite)
    domains = list(dict.fromkeys(args.domains))
    check_data(args.data, [(d, args.level, "train", None) for d in domains],
               f"--domains {' '.join(domains)} --level {args.level}")
    enable_compilation_cache()
    with flag_errors(f"--checkpoint {args.checkpoint!r}",
                     {"seed_index": "--seed-index", "step": "--step"}):
        model_config, params, info = load_pretrained(args.checkpoint, step=args.step,
                                                     seed_index=args.seed_index)
    with flag_errors(f"--data {args.data!r}"):
        traj = concat_trajectories([load_dataset(args.data, d, args.level, "train")
                                    for d in domains])
    dataset = to_device(traj)
    title = (f"DuSkill, {'+'.join(domains)} / {args.level}, seed {info['seed']}, "
             f"step {info['step']}")
    log(f"{traj.num_trajectories} trajectories of {'+'.join(domains)}/{args.level}; "
        f"checkpoint {info['checkpoint']} step {info['step']} seed index "
        f"{info['seed_index']}; {args.windows} windows, {args.projection}")
    with working(f"embeddings of {args.windows} windows, {args.projection} and probes"):
        with flag_errors(names={"windows": "--windows", "projection": "--projection"}):
            report = embedding_report(
                model_config, params, dataset, args.out, key=jax.random.PRNGKey(args.seed),
                windows=args.windows, title=title, projection=args.projection,
                overwrite=args.overwrite, traj_domain=np.asarray(traj.domain),
                extra={**info, "data": os.path.abspath(args.data), "domains": domains,
                       "level": args.level, "split": "train", "seed": args.seed})
    p = {k: fmt_score(report["probes"][k]) for k in (
        "subtask_from_z_rho", "subtask_from_z_sigma", "chance_subtask", "omega_from_z_rho",
        "omega_from_z_sigma", "chance_omega")}
    log(f"linear probe test accuracy (chance): sub-task from z_rho "
        f"{p['subtask_from_z_rho']}, from z_sigma {p['subtask_from_z_sigma']} "
        f"({p['chance_subtask']}); omega from z_rho {p['omega_from_z_rho']}, "
        f"from z_sigma {p['omega_from_z_sigma']} ({p['chance_omega']})")
    log(f"wrote {', '.join(os.path.join(args.out, n) for n in OUTPUT_FILES)}")
    return 0


def cmd_reproduce(args) -> int:
    check_folder("--out", args.out)
    with flag_errors(names={"curve_methods": "--curve-methods"}):
        if "curve" in args.parts:  # a bad method name, before reading any data
            table_preset("paper", args.data, args.out, args.curve_methods, ("level3",))
    with flag_errors(f"--data {args.data!r}"):
        read_manifest(args.data)
    if args.shots_data:
        with flag_errors(f"--shots-data {args.shots_data!r}"):
            read_manifest(args.shots_data)
    enable_compilation_cache()
    with flag_errors(names={"shots_data": "--shots-data"}):
        rec = reproduce.reproduce(args.data, args.out, preset=args.preset,
                                  shots_data=args.shots_data or None, parts=tuple(args.parts),
                                  curve_methods=tuple(args.curve_methods), log=log)
    log(json.dumps(rec, indent=1))
    return 0


def add_table_parsers(sub) -> None:
    """Adds ``table1``, ``tables``, ``embeddings`` and ``generalization`` to an argparse
    ``subparsers`` object."""
    methods = list(method_names())
    tb = sub.add_parser("table1", help="few-shot imitation table (the paper's Table 1 / 3)",
                        description="For every method, domain and level: pretrain on the "
                        "level's source datasets (all cells' seeds vmapped in one program), "
                        "fine-tune on each target's few-shot set, evaluate in MJX; writes "
                        "OUT/table1.{md,csv,json} beside the paper's numbers. Finished cells "
                        "are cached in OUT/cells and skipped on a rerun.")
    tb.add_argument("--data", required=True, help="dataset folder (from `duskill-mjx datasets`)")
    tb.add_argument("--out", default="out/table1", help="output folder (default %(default)s)")
    tb.add_argument("--methods", nargs="+", default=["duskill"], type=lower, choices=methods,
                    metavar="METHOD", help=f"of {', '.join(methods)} (default duskill)")
    tb.add_argument("--domains", nargs="+", default=list(DOMAINS), choices=list(DOMAINS),
                    metavar="DOMAIN", help="of speed, energy, wind (default: all)")
    tb.add_argument("--levels", nargs="+", default=list(LEVELS), choices=list(LEVELS),
                    metavar="LEVEL", help=f"of {', '.join(LEVELS)} (default: all)")
    tb.add_argument("--seeds", type=count(1, 4096), default=3,
                    help="seeds per cell (default %(default)s)")
    tb.add_argument("--episodes", type=count(1, 100_000), default=10,
                    help="evaluation episodes per target and seed (default %(default)s)")
    tb.add_argument("--pretrain-steps", type=count(), default=None,
                    help="pretraining steps (default: the method's, 1e5)")
    tb.add_argument("--pretrain-chunk", type=count(), default=5000,
                    help="pretraining steps per jitted chunk (default %(default)s; fewer "
                    "pretraining steps make one chunk)")
    tb.add_argument("--fewshot-steps", type=count(), default=2000,
                    help="few-shot Adam steps (default %(default)s)")
    tb.add_argument("--max-steps", type=count(), default=None,
                    help="evaluation episode cap (default: the env's episode length, 3000)")
    tb.add_argument("--sample-steps", type=integer, default=None,
                    help="the diffusion decoders' sampler steps at evaluation (DuSkill, "
                         "DU, HDU; default: the full K-step DDPM, fewer: DDIM): "
                         "METHOD.sample_steps=N of --config for each of them, so the cells "
                         "record it, and they load the full sampler's pretrained models")
    tb.add_argument("--seed", type=seed, default=0, help="default %(default)s")
    tb.add_argument("--config", action="append", metavar="METHOD.FIELD=VALUE",
                    help="a config field of one of --methods, e.g. fist*.negatives=batch "
                         "(repeatable; default: none; a cached cell of another config is "
                         "refused, so use a fresh --out)")
    tb.set_defaults(func=cmd_table1)

    ts = sub.add_parser("tables", help="one table from the cells of several table runs",
                        description="Copies the cells of table runs made elsewhere (each "
                        "SOURCE a `table1 --out` folder, or any folder with a cells/ inside) "
                        "into OUT/cells and writes OUT/NAME.{md,csv,json} from them, as "
                        "`table1` would; nothing is computed. A cell found twice with "
                        "different content is refused.")
    ts.add_argument("sources", nargs="+", metavar="SOURCE", help="folders holding cells/")
    ts.add_argument("--out", required=True, help="output folder (cells/ and the table files)")
    ts.add_argument("--methods", nargs="+", default=None, type=lower, choices=methods,
                    metavar="METHOD",
                    help="the table's columns, in order (default: every method found)")
    ts.add_argument("--domains", nargs="+", default=list(DOMAINS), choices=list(DOMAINS),
                    metavar="DOMAIN", help="of speed, energy, wind (default: all)")
    ts.add_argument("--levels", nargs="+", default=list(LEVELS), choices=list(LEVELS),
                    metavar="LEVEL", help=f"of {', '.join(LEVELS)} (default: all)")
    ts.add_argument("--name", default="table1", help="file name (default %(default)s; e.g. "
                    "table3 with --methods du hdu duskill --levels level3)")
    ts.add_argument("--overwrite", action="store_true",
                    help="replace the table files and cells of OUT that differ (default: "
                    "refuse)")
    ts.set_defaults(func=cmd_tables)

    add_embeddings_parser(sub)
    add_generalization_parser(sub)


def add_embeddings_parser(subparsers) -> argparse.ArgumentParser:
    """Registers ``embeddings`` on an argparse ``subparsers`` object; returns its parser."""
    e = subparsers.add_parser(
        "embeddings", help="embedding figure and linear probes of a pretrained DuSkill",
        description="Encodes windows of DATA/{domain}/{level}/train.npz with a pretrained "
        "DuSkill (posterior means), draws OUT/embeddings.png (z_rho by sub-task, z_sigma by "
        "omega; scikit-learn's t-SNE or PCA) and writes linear-probe accuracies of sub-task "
        "and omega from each embedding to OUT/embeddings.json and OUT/embeddings.md. Several "
        "--domains are concatenated and add a domain-type probe.")
    e.add_argument("--checkpoint", required=True,
                   help="a `duskill-mjx pretrain` run folder (or its checkpoints folder)")
    e.add_argument("--data", required=True, help="dataset folder (from `duskill-mjx datasets`)")
    # the singular --domain is accepted too
    e.add_argument("--domains", "--domain", nargs="+", default=["speed"], dest="domains",
                   choices=list(DOMAINS), metavar="DOMAIN",
                   help="domain(s) of the windows (default: %(default)s)")
    e.add_argument("--level", default="source", choices=list(LEVELS), help="default %(default)s")
    e.add_argument("--step", type=count(), default=None,
                   help="checkpoint step (default: the latest)")
    e.add_argument("--seed-index", type=count(0, 2**20), default=0,
                   help="which of the run's vmapped seeds (default %(default)s)")
    e.add_argument("--windows", type=count(1, 10**7), default=2000,
                   help="windows drawn (default %(default)s)")
    e.add_argument("--projection", default="tsne", choices=list(PROJECTIONS),
                   help="2-D projection of the figure (default %(default)s)")
    e.add_argument("--seed", type=seed, default=0,
                   help="PRNG seed of the window draw and split (default %(default)s)")
    e.add_argument("--out", default="out/embeddings", help="output folder (default %(default)s)")
    e.add_argument("--overwrite", action="store_true",
                   help="replace existing output files (default: refuse)")
    e.set_defaults(func=cmd_embeddings)
    return e


def add_reproduce_parser(sub) -> None:
    p = sub.add_parser("reproduce", help="Tables 1-3 and the sample-efficiency figure",
                       description=reproduce.__doc__.split("\n\n")[0] + " Finished cells "
                       "are cached; a rerun computes only what is missing.")
    p.add_argument("--data", required=True, help="dataset folder (`duskill-mjx datasets`)")
    p.add_argument("--shots-data", default="",
                   help="dataset folder with 20 few-shot trajectories per target, for the "
                   "sample-efficiency curve (`duskill-mjx datasets --splits fewshot "
                   "--fewshot-per-config 20`; default: none, and the curve is skipped)")
    p.add_argument("--out", default="out/reproduce", help="output folder (default %(default)s)")
    p.add_argument("--preset", default="paper", choices=list(TABLE_PRESETS),
                   help="paper: the paper's protocol (GPU); cpu: tiny networks and budgets "
                   "on speed Source / Level 3 (a smoke test, not a result) (default "
                   "%(default)s)")
    p.add_argument("--parts", nargs="+", default=list(reproduce.PARTS),
                   choices=list(reproduce.PARTS), metavar="PART",
                   help="what to compute: table1 (Table 1), table3 (Table 3, the ablations at "
                   "Level 3), table2 (Table 2, online RL), curve (the few-shot "
                   "sample-efficiency figure, with --shots-data) (default: all four)")
    p.add_argument("--curve-methods", nargs="+", default=list(reproduce.CURVE_METHODS),
                   type=lower, choices=list(method_names()), metavar="METHOD",
                   help="the sample-efficiency curve's methods (default: the paper's figure's, "
                   "%(default)s)")
    p.set_defaults(func=cmd_reproduce)


__all__ = ["add_embeddings_parser", "add_reproduce_parser", "add_table_parsers", "cmd_embeddings",
           "cmd_reproduce", "cmd_table1", "cmd_tables"]
