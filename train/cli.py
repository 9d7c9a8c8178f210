"""The ``duskill-mjx`` command line.

Subcommands:
  quickstart  the README's main job: the scripted expert runs one episode in each
              domain, prints per-stage results and writes a picture of the scene.
  render      a PNG of the scene of a task after reset (and a GIF of an expert episode).
  datasets    the paper's expert datasets (all domains and levels by default).
  pretrain    pretraining of a method on a level's training set (resumes a checkpoint).
  fewshot     fine-tune a pretraining run's policies on one target's few-shot set.
  evaluate    evaluate a few-shot folder's policies in the MJX env.
  table1      the few-shot imitation table (Table 1; Table 3 with the ablations).
  tables      one table from the cells of table runs made elsewhere (no computing).
  generalization  held-out targets and domain shift on a Table-1 run's cached models.
  embeddings  figure and linear probes of a pretrained DuSkill's z_rho / z_sigma.
  online      one online-RL run (SAC with skill priors, or BC+SAC) on a target.
  table2      the online-RL table (Table 2, speed domain) and its learning curves.
  reproduce   Tables 1-3 and the few-shot sample-efficiency figure in one command.

The flags' conventions are :mod:`train.cli_args`'s: every value is checked before any
work and a bad one is a one-line error naming the flag; ``--out`` is a folder; nothing
in it is replaced without ``--overwrite``; long jobs show tqdm progress bars where
stderr is a terminal.

In a run of several processes (:mod:`duskill_base.distributed`) every process runs the
same command; process 0 alone prints (:mod:`duskill_base.progress`), looks at ``--out``
and writes there, and the others learn what it found (:func:`distributed.on_main`).
"""

from __future__ import annotations

import contextlib
import ctypes.util
import importlib
import io
import os


def _headless_gl() -> None:
    """MuJoCo reads its GL backend at import: choose a headless one before that.

    Only a backend whose library is present: ``import mujoco`` itself fails when
    MUJOCO_GL names a missing one. With none, pictures fall back to a schematic.
    """
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        if ctypes.util.find_library("OSMesa"):
            os.environ["MUJOCO_GL"] = "osmesa"
        elif ctypes.util.find_library("EGL"):
            os.environ["MUJOCO_GL"] = "egl"
    if os.environ.get("MUJOCO_GL") == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


_headless_gl()  # before the imports below, which import mujoco

# mujoco.mjx prints a line for each optional backend (warp) it cannot import: not this
# project's concern, and noise before every command's output
with contextlib.redirect_stdout(io.StringIO()) as _mjx_notes:
    importlib.import_module("mujoco.mjx")
for _line in _mjx_notes.getvalue().splitlines():
    if not _line.startswith("Failed to import"):
        print(_line)

import dataclasses  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from duskill_base import distributed, xla  # noqa: E402
from duskill_base.files import write_json  # noqa: E402
from duskill_base.progress import log, redrawing, working  # noqa: E402
from duskill_base.xla import enable_compilation_cache  # noqa: E402
from duskill_mjx.data import to_device  # noqa: E402
from duskill_mjx.fewshot import FewShotConfig  # noqa: E402
from duskill_mjx.methods import make_method, method_names  # noqa: E402
from envs.tasks import DOMAINS  # noqa: E402
from experts import suite  # noqa: E402
from experts.datasets import (  # noqa: E402
    SCHEDULES,
    SuiteRequest,
    check_output_root,
    generate_suite,
    plan,
)
from experts.manifest import load_dataset  # noqa: E402
from experts.suite import LEVELS, SPLITS  # noqa: E402
from train.adapt import evaluate_run, fewshot_run  # noqa: E402
from train.cli_args import (  # noqa: E402
    Parser,
    check_folder,
    check_outputs,
    count,
    fail,
    flag_errors,
    is_empty,
    lower,
    positive,
    remove_run,
    seed,
)
from train.cli_online import add_online_parsers  # noqa: E402
from train.cli_scene import add_scene_parsers  # noqa: E402
from train.cli_tables import add_reproduce_parser, add_table_parsers  # noqa: E402
from train.pretrain import (  # noqa: E402
    PretrainConfig,
    data_identity,
    load_pretrained,
    pretrain,
)


def cmd_datasets(args) -> int:
    check_folder("--out", args.out)
    if not is_empty(args.out) and not args.overwrite:
        fail(f"--out {args.out!r} is not empty; pass --overwrite to write into it (datasets "
             "of the same file are replaced, the manifest keeps listing the others)")
    with flag_errors():
        request = SuiteRequest(domains=tuple(args.domains), levels=tuple(args.levels),
                               splits=tuple(args.splits),
                               train_per_config=args.train_per_config,
                               fewshot_per_config=args.fewshot_per_config, seed=args.seed,
                               spare_per_config=args.spare_per_config,
                               max_steps=args.max_steps, schedule=args.schedule)
    with flag_errors(f"--out {args.out!r}"):
        check_output_root(args.out, args.overwrite, request)
    enable_compilation_cache()
    jobs = plan(request)
    n_eps = sum(j.per_config * len(j.configs) for j in jobs)
    log(f"{len(jobs)} datasets, {n_eps} expert episodes on {jax.devices()[0].device_kind}; "
        "the first round compiles first (a minute or more)")
    t0 = time.time()
    try:
        manifest = generate_suite(args.out, request, overwrite=args.overwrite, log=log)
    except RuntimeError as e:
        if distributed.is_main():
            print(f"error: {e}", file=sys.stderr)
        return 1
    if distributed.is_main():  # the files are process 0's
        _datasets_summary(args, manifest, time.time() - t0)
    return 0


def _datasets_summary(args, manifest: dict, wall: float) -> None:
    """The table of the datasets a `datasets` command wrote."""
    log(f"\n{'dataset':58s} {'traj':>5s} {'tries':>6s} {'failed':>6s} {'success':>7s} "
        f"{'T':>5s} {'MB':>7s}")
    kept = manifest["generator"].get("previous", {}).get("files", [])
    for e in (e for e in manifest["datasets"] if e["file"] not in kept):
        size = os.path.getsize(os.path.join(args.out, e["file"])) / 2**20
        log(f"{e['file']:58s} {e['trajectories']:5d} {e['attempts']:6d} {e['failed']:6d} "
            f"{e['success_rate']:7.1%} {e['shape']['T']:5d} {size:7.1f}")
    log(f"\nwrote {len(manifest['datasets']) - len(kept)} datasets and manifest.json to "
        f"{args.out} in {wall:.1f} s" + (f"; the manifest also lists the {len(kept)} other "
                                         "datasets already there" if kept else ""))


def _method(name: str, **fields):
    """Method ``name`` with the config fields that are not None replaced (each flag was
    checked by its type)."""
    method = make_method(name)
    changes = {k: v for k, v in fields.items() if v is not None}
    if not changes:
        return method
    with flag_errors(f"--method {name}"):
        return make_method(name, dataclasses.replace(method.config, **changes))


def _check_steps(steps: int, chunk: int, steps_flag: str, chunk_flag: str) -> None:
    if steps % chunk:
        fail(f"{steps_flag} {steps} is not a multiple of {chunk_flag} {chunk}; give a "
             f"{chunk_flag} that divides it (e.g. {chunk_flag} {np.gcd(steps, chunk)})")


def cmd_pretrain(args) -> int:
    method = _method(args.method, batch_size=args.batch_size, lr=args.lr)
    steps = method.config.num_steps if args.steps is None else args.steps
    _check_steps(steps, args.chunk, "--steps", "--chunk")
    if args.seed + args.seeds > 2**31:
        fail(f"--seed {args.seed} with --seeds {args.seeds}: the seeds run past 2**31 - 1")
    check_folder("--out", args.out)
    ckdir = os.path.join(args.out, "checkpoints")
    is_run, empty = distributed.on_main("pretrain --out", lambda: [os.path.isdir(ckdir),
                                                                   is_empty(args.out)])
    if not empty and not is_run:
        fail(f"--out {args.out!r} is not empty and holds no pretraining run (no checkpoints/ "
             "folder); choose a new folder")
    cfg = PretrainConfig(steps=steps, chunk=args.chunk, seeds=args.seeds, seed=args.seed,
                         checkpoint_dir=ckdir)
    with flag_errors(f"--data {args.data!r}"):
        traj = load_dataset(args.data, args.domain, args.level, "train")
    if is_run and args.overwrite:
        distributed.on_main("pretrain --overwrite", lambda: remove_run(args.out))
        log(f"--overwrite: deleted the run in {args.out}; pretraining afresh")
    elif is_run:
        log(f"resuming the run in {args.out} (--overwrite starts it afresh)")
    enable_compilation_cache()
    log(f"{method.name}: {traj.num_trajectories} trajectories ({int(traj.lengths.sum())} "
        f"steps) of {args.domain}/{args.level}; {cfg.seeds} seed(s), {steps} steps in chunks "
        f"of {cfg.chunk}")
    names = {"PretrainConfig.chunk": "--chunk", "PretrainConfig.steps": "--steps",
             "checkpoint_dir": "--out", "PretrainConfig.seeds": "--seeds"}
    with flag_errors(f"--out {args.out!r}", names):
        state, logs = pretrain(method, to_device(traj), cfg, log=log,
                               data_id=data_identity(args.data, args.domain, args.level))
    log(f"checkpoints in {cfg.checkpoint_dir}; log in {os.path.join(args.out, 'log.jsonl')} "
        f"({len(logs)} chunks) and TensorBoard events in {args.out}")
    return 0


def _fewshot_target(level: str, name: str) -> suite.TaskConfig:
    targets = suite.configs(level, "fewshot")
    for t in targets:
        if t.name == name:
            return t
    fail(f"--target {name!r} is no few-shot target of --level {level}; known: "
         f"{', '.join(t.name for t in targets)}")


def cmd_fewshot(args) -> int:
    """Few-shot fine-tuning of a pretraining run's seeds on one target."""
    target = _fewshot_target(args.level, args.target)
    check_folder("--out", args.out)
    is_run, empty = distributed.on_main("fewshot --out", lambda: [
        any(os.path.exists(os.path.join(args.out, n)) for n in ("checkpoints", "fewshot.json")),
        is_empty(args.out)])
    if not empty and not is_run:
        fail(f"--out {args.out!r} is not empty and holds no few-shot run (no checkpoints/ or "
             "fewshot.json); choose a new folder")
    cfg = FewShotConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr)
    with flag_errors(f"--checkpoint {args.checkpoint!r}"):
        method, _, _ = load_pretrained(args.checkpoint)
    if args.method is not None and make_method(args.method).name != method.name:
        fail(f"--method {args.method}: the checkpoint {args.checkpoint} was pretrained with "
             f"{method.name} (leave --method out, or give {method.name.lower()})")
    with flag_errors(f"--data {args.data!r}"):
        load_dataset(args.data, args.domain, args.level, "fewshot", target)
    enable_compilation_cache()
    replace = is_run and args.overwrite
    if replace:  # the run there is replaced only once the new one is whole
        log(f"--overwrite: fine-tuning afresh; the run in {args.out} is replaced at the end")
    elif is_run:
        log(f"resuming the few-shot run in {args.out} (--overwrite starts it afresh)")
    # one folder for every process: named by process 0
    dest = distributed.on_main("fewshot folder", lambda: f"{os.path.normpath(args.out)}.new-"
                               f"{os.getpid()}") if replace else args.out

    def put_in_place():
        shutil.rmtree(args.out)
        os.replace(dest, args.out)

    try:
        with flag_errors(f"--out {args.out!r}"):
            fewshot_run(args.checkpoint, args.data, args.domain, args.level, target.name, dest,
                        cfg, seed=args.seed, log=log)
        if replace:
            distributed.on_main("fewshot replace", put_in_place)
    finally:
        if replace and distributed.is_main() and os.path.isdir(dest):
            shutil.rmtree(dest)
    log(f"policies in {args.out}/policy; record in {args.out}/fewshot.json")
    return 0


def cmd_evaluate(args) -> int:
    """Evaluates a `duskill-mjx fewshot` folder on its target in the MJX env."""
    paths = (check_outputs("--out", args.out, ["evaluation.json"], args.overwrite)
             if args.out is not None else None)
    if not os.path.isfile(os.path.join(args.fewshot, "fewshot.json")):
        fail(f"--fewshot {args.fewshot!r} is not a `duskill-mjx fewshot` folder (no "
             "fewshot.json)")
    enable_compilation_cache()
    with working(f"evaluating {args.episodes} episode(s) per seed (compiling, then running)"):
        with flag_errors(f"--fewshot {args.fewshot!r}"):
            out = evaluate_run(args.fewshot, args.episodes, args.max_steps, args.seed, log=log)
    if paths:
        distributed.on_main("evaluate --out", lambda: write_json(paths[0], out))
        log(f"wrote {paths[0]}")
    return 0


def _add_datasets_parser(sub) -> None:
    d = sub.add_parser("datasets", help="generate the paper's expert datasets",
                       description="Generates the expert datasets of the paper's appendix "
                       "(training sets: 20 trajectories per source configuration; few-shot "
                       "sets: 3 per target configuration) in one jitted call per round, "
                       "replacing failed episodes with fresh seeds, and writes one .npz per "
                       "dataset plus manifest.json. Use a GPU for the full suite; on a CPU "
                       "shrink it, e.g. --domains speed --levels source --train-per-config 1 "
                       "--fewshot-per-config 1 --spare-per-config 0.")
    d.add_argument("--domains", nargs="+", default=list(DOMAINS), choices=list(DOMAINS),
                   metavar="DOMAIN", help="of speed, energy, wind (default: all)")
    d.add_argument("--levels", nargs="+", default=list(LEVELS), choices=list(LEVELS),
                   metavar="LEVEL", help=f"of {', '.join(LEVELS)} (default: all)")
    d.add_argument("--splits", nargs="+", default=list(SPLITS), choices=list(SPLITS),
                   metavar="SPLIT", help="of train, fewshot (default: both)")
    d.add_argument("--train-per-config", type=count(1, 100_000), default=20,
                   help="trajectories per source configuration (default %(default)s)")
    d.add_argument("--fewshot-per-config", type=count(1, 100_000), default=3,
                   help="trajectories per target configuration (default %(default)s)")
    d.add_argument("--spare-per-config", type=count(0, 100_000), default=1,
                   help="extra episodes per configuration in the first round, so that a rare "
                   "failure needs no replacement round (default %(default)s; 0 on a CPU "
                   "halves a run of one trajectory per configuration)")
    d.add_argument("--max-steps", type=count(), default=None,
                   help="episode cap (default: the env's episode length, 3000)")
    d.add_argument("--schedule", default="auto", choices=("auto",) + SCHEDULES,
                   help="first round's schedule on the device: lockstep (every episode at "
                   "once) or queue (longest first through fewer slots; same episodes; faster "
                   "on a GPU, but on a CPU, where lockstep runs one lane at a time, the "
                   "queue's vmapped slots are several times slower); default %(default)s: "
                   "lockstep on a CPU, queue on a GPU")
    d.add_argument("--seed", type=seed, default=0,
                   help="seed of the episodes' keys, in [0, 2**31) (default %(default)s)")
    d.add_argument("--out", default="out/datasets", help="output folder (default %(default)s)")
    d.add_argument("--overwrite", action="store_true",
                   help="write into a non-empty folder: datasets of the same file are "
                   "replaced, the manifest keeps listing the others (default: refuse)")
    d.set_defaults(func=cmd_datasets)


def _add_run_parsers(sub) -> None:
    """pretrain, fewshot and evaluate."""
    t = sub.add_parser("pretrain", help="pretrain a method on a level's training set",
                       description="Pretrains a method (default DuSkill; the paper's "
                       "defaults: 1e5 steps, batch 128, lr 1e-3) on "
                       "DATA/{domain}/{level}/train.npz, N seeds vmapped in one program, "
                       "logging and checkpointing every --chunk steps into OUT. Running it "
                       "again on the same --out resumes the latest checkpoint; --overwrite "
                       "deletes that run and starts afresh.")
    t.add_argument("--data", required=True, help="dataset folder (from `duskill-mjx datasets`)")
    t.add_argument("--method", default="duskill", type=lower, choices=list(method_names()),
                   metavar="METHOD", help=f"of {', '.join(method_names())} "
                   "(default %(default)s)")
    t.add_argument("--domain", default="speed", choices=list(DOMAINS),
                   help="default %(default)s")
    t.add_argument("--level", default="source", choices=list(LEVELS), help="default %(default)s")
    t.add_argument("--steps", type=count(), default=None,
                   help="update steps, a multiple of --chunk (default: the method's, 1e5)")
    t.add_argument("--chunk", type=count(), default=1000,
                   help="steps per jitted chunk, logged and checkpointed at its end "
                   "(default %(default)s)")
    t.add_argument("--seeds", type=count(1, 4096), default=1,
                   help="seeds trained side by side (default %(default)s)")
    t.add_argument("--seed", type=seed, default=0, help="first seed (default %(default)s)")
    t.add_argument("--batch-size", type=count(), default=None,
                   help="windows per update (default: the method's, 128)")
    t.add_argument("--lr", type=positive(), default=None,
                   help="Adam learning rate (default: the method's, 1e-3; bc 1e-4)")
    t.add_argument("--out", default="out/pretrain", help="run folder (default %(default)s)")
    t.add_argument("--overwrite", action="store_true",
                   help="delete the run in OUT and start afresh (default: resume it)")
    t.set_defaults(func=cmd_pretrain)

    f = sub.add_parser("fewshot", help="fine-tune a pretraining run on a target's few-shot set",
                       description="Initializes each seed's high-level policy from the priors "
                       "of a `duskill-mjx pretrain` run and fine-tunes it (decoder frozen) on "
                       "DATA/{domain}/{level}/fewshot/{target}.npz, checkpointing as it goes; "
                       "writes OUT/policy and OUT/fewshot.json. Running it again on the same "
                       "--out resumes the run; --overwrite starts it afresh.")
    f.add_argument("--checkpoint", required=True,
                   help="the pretraining run's folder or its checkpoints folder")
    f.add_argument("--data", required=True, help="dataset folder")
    f.add_argument("--method", default=None, type=lower, choices=list(method_names()),
                   metavar="METHOD",
                   help="the checkpoint's method, checked (default: the checkpoint's)")
    f.add_argument("--domain", default="speed", choices=list(DOMAINS),
                   help="default %(default)s")
    f.add_argument("--level", default="source", choices=list(LEVELS), help="default %(default)s")
    f.add_argument("--target", required=True,
                   help="target configuration of the level, e.g. "
                   "puck-button-drawer-door_4-4-4-4")
    f.add_argument("--steps", type=count(), default=2000,
                   help="Adam steps (default %(default)s)")
    f.add_argument("--batch-size", type=count(), default=128,
                   help="windows per step (default %(default)s)")
    f.add_argument("--lr", type=positive(), default=None,
                   help="learning rate (default: the method's few-shot lr)")
    f.add_argument("--seed", type=seed, default=0, help="default %(default)s")
    f.add_argument("--out", default="out/fewshot", help="output folder (default %(default)s)")
    f.add_argument("--overwrite", action="store_true",
                   help="fine-tune afresh and replace the few-shot run in OUT once the new one "
                   "is done (default: resume it)")
    f.set_defaults(func=cmd_fewshot)

    e = sub.add_parser("evaluate", help="evaluate few-shot policies in the MJX env",
                       description="Runs --episodes randomized episodes per seed of a "
                       "`duskill-mjx fewshot` folder's policies on its target; prints the mean "
                       "stages completed (0-4) and its std over seeds, as Table 1, and with "
                       "--out writes OUT/evaluation.json.")
    e.add_argument("--fewshot", required=True, help="a `duskill-mjx fewshot` output folder")
    e.add_argument("--episodes", type=count(1, 100_000), default=10,
                   help="episodes per seed (default %(default)s)")
    e.add_argument("--max-steps", type=count(), default=None,
                   help="episode cap (default: the env's episode length, 3000)")
    e.add_argument("--seed", type=seed, default=0, help="default %(default)s")
    e.add_argument("--out", default=None,
                   help="folder to write evaluation.json into (default: print only)")
    e.add_argument("--overwrite", action="store_true",
                   help="replace OUT/evaluation.json (default: refuse)")
    e.set_defaults(func=cmd_evaluate)


def build_parser() -> Parser:
    parser = Parser(
        prog="duskill-mjx",
        description="DuSkill (offline skill diffusion) on multi-stage Meta-World in MJX.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_scene_parsers(sub)  # quickstart, render
    _add_datasets_parser(sub)
    _add_run_parsers(sub)  # pretrain, fewshot, evaluate
    add_table_parsers(sub)  # table1, tables, embeddings
    add_online_parsers(sub)  # online, table2
    add_reproduce_parser(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    xla.use_deterministic_gpu_ops()  # bit-reproducible GPU runs (duskill_base.xla)
    distributed.initialize_from_env()  # after XLA_FLAGS are final, before any device work
    with redrawing():  # progress bars keep their clocks through long device calls
        return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
