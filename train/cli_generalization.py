"""The ``duskill-mjx generalization`` command (:mod:`train.generalization`):
:func:`add_generalization_parser` adds it to the parser of :mod:`train.cli_tables`."""

from __future__ import annotations

import argparse
import os
import time

from duskill_base.progress import log
from duskill_base.xla import enable_compilation_cache
from duskill_mjx.methods import TABLE1_METHODS, method_names
from envs.tasks import DOMAINS, NUM_STAGES, OMEGA_MAX, OMEGA_MIN, parse_sequence, sequence_name
from experts import suite
from experts.heldout import SUITE_ORDERS, UNSEEN_ORDERS
from train.cli_args import check_folder, check_outputs, count, fail, flag_errors, lower, seed
from train.generalization import check_inputs, run_generalization
from train.generalization_config import SHIFT_OMEGAS, GeneralizationConfig
from train.generalization_report import REPORT_NAME, output_names

# GeneralizationConfig's names in library messages -> the flags
_FLAGS = {f"GeneralizationConfig.{field}": flag for field, flag in (
    ("shift_targets", "--shift-targets"), ("shift_stages", "--shift-stages"),
    ("shift_omegas", "--shift-omegas"), ("demos_per_target", "--demos-per-target"),
    ("demo_seed", "--demos-seed"))}


def omega(text: str) -> float:
    """An argparse type: an omega, a number in [0, 8]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not OMEGA_MIN <= value <= OMEGA_MAX:  # NaN fails too
        raise argparse.ArgumentTypeError(f"omega {text!r} is outside the range "
                                         f"[{OMEGA_MIN:g}, {OMEGA_MAX:g}]")
    return value


def order(text: str) -> str:
    """An argparse type: a held-out order, one of the orders no dataset holds."""
    try:
        name = sequence_name(parse_sequence(text))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    if name in SUITE_ORDERS:
        raise argparse.ArgumentTypeError(f"order {text!r} is one of the suite's orders, which a "
                                         f"dataset holds; held-out orders: "
                                         f"{', '.join(UNSEEN_ORDERS)}")
    return name


def cmd_generalization(args) -> int:
    """``duskill-mjx generalization``: see :func:`add_generalization_parser`."""
    with flag_errors(names=_FLAGS):
        cfg = GeneralizationConfig(
            table1=args.table1, data=args.data, out=args.out, methods=tuple(args.methods),
            domains=tuple(args.domains), levels=tuple(args.levels),
            orders=None if args.orders is None else tuple(args.orders),
            demos_per_target=args.demos_per_target, demo_seed=args.demos_seed,
            shift_level=args.shift_level, shift_targets=args.shift_targets,
            shift_stages=tuple(args.shift_stages), shift_omegas=tuple(args.shift_omegas))
    check_outputs("--out", args.out, output_names(cfg), args.overwrite)
    for flag, path in (("--table1", args.table1), ("--data", args.data)):
        if not os.path.isdir(path):
            fail(f"{flag} {path!r} is not a folder")
    check_folder("--table1", args.table1)
    with flag_errors(names=_FLAGS):
        _, missing = check_inputs(cfg)  # Table 1's cells and models, the cached records
    todo = sum(len(v) for v in missing.values())
    log(f"{todo} of {len(cfg.methods) * len(cfg.domains)} (method, domain) records to compute "
        f"on the models of {args.table1}")
    enable_compilation_cache()
    t0 = time.time()
    try:
        with flag_errors(names=_FLAGS):
            record = run_generalization(cfg, log=log)
    except RuntimeError as e:  # the expert missed a held-out target's count of episodes
        fail(str(e))
    for r in record["summary"]:
        ratio = r["farthest_over_own"]
        log(f"{r['method']} {r['domain']}: shift area / span {r['auc']:.2f}, farthest / "
            f"target's {'—' if ratio is None else f'{ratio:.2f}'}; odd omegas "
            f"{r['odd_omega']['mean']:.2f}, unseen orders {r['unseen_order']['mean']:.2f} "
            f"(Table 1 {r['odd_omega']['table1']:.2f})")
    log(f"wrote {', '.join(os.path.join(args.out, n) for n in output_names(cfg))} in "
        f"{time.time() - t0:.1f} s")
    return 0


def add_generalization_parser(sub) -> argparse.ArgumentParser:
    """Registers ``generalization`` on an argparse ``subparsers`` object; returns its parser."""
    methods, levels = list(method_names()), list(suite.LEVELS)
    g = sub.add_parser(
        "generalization", help="held-out targets and domain shift on a Table-1 run's models",
        description="On the pretrained models a `duskill-mjx table1` run keeps (nothing is "
        "pretrained): (a) each level's few-shot targets at odd omegas (every even omega moved "
        "by one, 8 to 7) and on the 15 sub-task orders no dataset holds, each fine-tuned from "
        "its own expert demonstrations (made once into OUT/heldout) and evaluated as Table 1; "
        "(b) Table 1's few-shot policies of one level, fine-tuned again with its keys, "
        "evaluated while one stage's omega sweeps 0 to 8 (each swept stage on its own). "
        "Table 1's settings are read from its cells. Writes OUT/"
        f"{REPORT_NAME}.{{md,json}} and a shift plot per domain; each (method, domain) "
        "record is cached in OUT/records and reused by a rerun.")
    g.add_argument("--table1", required=True,
                   help="a `duskill-mjx table1` output folder (its cells/ and models/)")
    g.add_argument("--data", required=True, help="the dataset folder that Table 1 ran on")
    g.add_argument("--out", default="out/generalization", help="output folder (default "
                   "%(default)s)")
    g.add_argument("--methods", nargs="+", default=list(TABLE1_METHODS), type=lower,
                   choices=methods, metavar="METHOD",
                   help=f"of {', '.join(methods)} (default: Table 1's, {' '.join(TABLE1_METHODS)})")
    g.add_argument("--domains", nargs="+", default=list(DOMAINS), choices=list(DOMAINS),
                   metavar="DOMAIN", help="of speed, energy, wind (default: all)")
    g.add_argument("--levels", nargs="+", default=levels, choices=levels, metavar="LEVEL",
                   help=f"levels of the held-out targets, of {', '.join(levels)} (default: all)")
    g.add_argument("--orders", nargs="+", default=None, type=order, metavar="ORDER",
                   help="held-out orders, e.g. door-puck-drawer-button, of those no dataset "
                   f"holds (default: all {len(UNSEEN_ORDERS)})")
    g.add_argument("--demos-per-target", type=count(1, 1000), default=3,
                   help="expert demonstrations per held-out target (default %(default)s, as "
                   "the suite's few-shot sets)")
    g.add_argument("--demos-seed", type=seed, default=0,
                   help="the demonstrations' seed (default %(default)s)")
    g.add_argument("--shift-level", default="source", choices=levels,
                   help="the level whose Table-1 few-shot policies are swept (default "
                   "%(default)s: every stage of its targets is at omega 4)")
    g.add_argument("--shift-targets", type=count(1, 64), default=None,
                   help="sweep the first N of the level's targets (default: all)")
    g.add_argument("--shift-stages", nargs="+", type=int, default=list(range(1, NUM_STAGES + 1)),
                   choices=range(1, NUM_STAGES + 1), metavar="STAGE",
                   help="the stages swept, each on its own (default: 1 2 3 4)")
    g.add_argument("--shift-omegas", nargs="+", type=omega, default=list(SHIFT_OMEGAS),
                   metavar="OMEGA", help="the sweep, increasing, in [0, 8], holding the "
                   "target's omega of each swept stage (default: 0 to 8 in steps of 0.5)")
    g.add_argument("--overwrite", action="store_true",
                   help="replace the report files in OUT (default: refuse; cached records "
                   "are reused either way)")
    g.set_defaults(func=cmd_generalization)
    return g


__all__ = ["add_generalization_parser", "cmd_generalization", "omega", "order"]
