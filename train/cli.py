"""The ``duskill-mjx`` command line.

Subcommands:
  quickstart  the README's main job: the scripted expert runs one episode in each
              domain, prints per-stage results and writes a picture of the scene.
  render      a PNG of the scene of a task after reset.
  datasets    the paper's expert datasets (all domains and levels by default).
  pretrain    DuSkill pretraining on a level's training set (resumes a checkpoint).
  fewshot     fine-tune a pretraining run's policies on one target's few-shot set.
  evaluate    evaluate a few-shot folder's policies in the MJX env.
  table1      the few-shot imitation table (Table 1; Table 3 with the ablations).
  tables      one table from the cells of table runs made elsewhere (no computing).
  embeddings  figure and linear probes of a pretrained DuSkill's z_rho / z_sigma.
  online      one online-RL run (SAC with skill priors, or BC+SAC) on a target.
  table2      the online-RL table (Table 2, speed domain) and its learning curves.
  reproduce   Tables 1-3 and the few-shot sample-efficiency figure in one command.
"""

from __future__ import annotations

import ctypes.util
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

import argparse
import json
import sys
import time

import jax
import numpy as np

import envs
from duskill_base import xla
from duskill_base.files import write_json
from duskill_base.xla import enable_compilation_cache
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import to_device
from duskill_mjx.fewshot import FewShotConfig
from envs.render import (
    render_frames,
    render_trajectory,
    save_gif,
    save_png,
    schematic_frame,
    tile,
)
from envs.tasks import DOMAINS
from experts.datasets import SuiteRequest, check_output_root, generate_suite, plan
from experts.manifest import load_dataset
from experts.scripted import make_expert
from experts.suite import LEVELS, SPLITS
from train.adapt import evaluate_run, fewshot_run
from train.cli_tables import add_reproduce_parser, add_table_parsers
from train.pretrain import PretrainConfig, pretrain
from train.cli_online import add_online_parsers


def _check_output(path: str, overwrite: bool) -> None:
    if os.path.exists(path) and not overwrite:
        raise SystemExit(f"error: {path} exists; pass --overwrite to replace it")


def _parse_task(args) -> list:
    try:
        return [envs.make_params(args.sequence, d, args.omega) for d in args.domains]
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None


def _pictures(env, states, camera, args):
    """Rendered frames, or top-down schematics where no GL backend can render."""
    try:
        return render_frames(env, states, camera=camera, height=args.height,
                             width=args.width), "rendered"
    except RuntimeError as e:
        print(f"note: {e}\nnote: drawing a top-down schematic instead")
        return [schematic_frame(env, s, args.height, args.width) for s in states], "schematic"


def cmd_quickstart(args) -> int:
    params_list = _parse_task(args)
    png = os.path.join(args.out, "scene.png")
    _check_output(png, args.overwrite)
    enable_compilation_cache()
    env = envs.make(args.sequence, args.domains[0], args.omega)
    expert = make_expert(env.config)
    max_steps = args.max_steps or env.episode_length

    def episode(key, params):
        """Runs the expert until the lane is done; one lane (batch 1 is fastest on a CPU)."""
        s0 = env.reset_with_params(key, params)

        def cond(s):
            return (s.done == 0) & (s.pipeline_state.task.t < max_steps)

        def body(s):
            return env.step(s, expert(s))

        return s0, jax.lax.while_loop(cond, body, s0)

    run = xla.jit(episode)
    print(f"scene: {envs.ENV_VERSION}, control period {env.dt * 1000:.1f} ms "
          f"({env.config.n_substeps} x {env.config.timestep * 1000:.2f} ms physics steps), "
          f"sequence {args.sequence}, omega {envs.parse_omega(args.omega)}")
    print("compiling the episode (the first run on a CPU takes about a minute) ...", flush=True)
    firsts, lasts = [], []
    header = f"{'domain':8s} {'stage':5s} {'sub-task':8s} {'success':7s} {'counted':7s} " \
             f"{'steps':>6s} {'budget':>6s} {'energy':>7s}"
    rows = []
    key = jax.random.PRNGKey(args.seed)
    for name, params in zip(args.domains, params_list):
        t0 = time.time()
        first, last = jax.block_until_ready(run(key, params))
        wall = time.time() - t0
        task = last.pipeline_state.task
        seq = np.asarray(params.sequence)
        for k in range(4):
            rows.append(f"{name:8s} {k:5d} {envs.SUBTASKS[seq[k]]:8s} "
                        f"{str(bool(task.success[k])):7s} {str(bool(task.completed[k])):7s} "
                        f"{int(task.steps[k]):6d} {int(task.budgets[k]):6d} "
                        f"{float(task.energy[k]):7.3f}")
        rows.append(f"{name:8s} stages completed {int(last.metrics['stages_completed'])}/4 in "
                    f"{int(task.t)} steps ({wall:.1f} s wall)")
        print(rows[-1], flush=True)
        firsts.append(first)
        lasts.append(last)
    print()
    print(header)
    print("\n".join(rows))
    frames, kind = _pictures(env, firsts[:1] + lasts, "front", args)
    save_png(tile(frames, columns=len(frames)), png, overwrite=args.overwrite)
    print(f"\nwrote {png} ({kind}): the scene at reset, then at the end of each domain's "
          f"episode ({', '.join(args.domains)})")
    return 0


def cmd_render(args) -> int:
    params_list = _parse_task(args)
    _check_output(args.out, args.overwrite)
    if args.video:
        if not args.video.endswith(".gif"):
            raise SystemExit("error: --video writes a GIF; give a path ending in .gif, got "
                             f"{args.video}")
        _check_output(args.video, args.overwrite)
    enable_compilation_cache()
    env = envs.MultiStageEnv(params_list[0])
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.layouts)
    reset = xla.jit(env.reset)
    states = [reset(k) for k in keys]
    frames, kind = _pictures(env, states, args.camera, args)
    save_png(tile(frames, columns=min(len(frames), 3)), args.out, overwrite=args.overwrite)
    print(f"wrote {args.out} ({kind}; {args.layouts} layout(s), camera {args.camera})")
    if args.video:
        _expert_video(env, params_list[0], keys[0], args)
    return 0


def _expert_video(env, params, key, args) -> None:
    """An expert episode of the first layout as a GIF (one frame every --frame-every steps)."""
    expert = make_expert(env.config)
    every = args.frame_every
    n_frames = env.episode_length // every

    @xla.jit
    def record(key, params):
        def frame(s, _):
            def step(s, _):
                return jax.lax.cond(s.done > 0, lambda s: s, lambda s: env.step(s, expert(s)),
                                    s), None
            s, _ = jax.lax.scan(step, s, None, length=every)
            d = s.pipeline_state.data
            return s, (d.qpos, d.mocap_pos, s.done, s.metrics["stages_completed"])

        s0 = env.reset_with_params(key, params)
        _, rec = jax.lax.scan(frame, s0, None, length=n_frames)
        return s0.pipeline_state.data, envs.base_positions(s0.pipeline_state.task.layout), rec

    print("running the expert episode for the video ...", flush=True)
    d0, bases, (qpos, mocap, done, completed) = jax.device_get(record(key, params))
    end = int(np.argmax(done > 0)) + 1 if np.any(done > 0) else len(done)
    qpos = np.concatenate([d0.qpos[None], qpos[:end]])
    mocap = np.concatenate([d0.mocap_pos[None], mocap[:end]])
    frames = render_trajectory(env, qpos, mocap, bases, camera=args.camera,
                               height=args.height, width=args.width)
    save_gif(frames, args.video, fps=args.fps, overwrite=args.overwrite)
    print(f"wrote {args.video}: {len(frames)} frames, every {every} env steps; the expert "
          f"completed {int(completed[end - 1])}/4 stages")


def cmd_datasets(args) -> int:
    try:
        request = SuiteRequest(domains=tuple(args.domains), levels=tuple(args.levels),
                               splits=tuple(args.splits),
                               train_per_config=args.train_per_config,
                               fewshot_per_config=args.fewshot_per_config, seed=args.seed,
                               spare_per_config=args.spare_per_config,
                               max_steps=args.max_steps or None, schedule=args.schedule)
        check_output_root(args.out, args.overwrite, request)
    except (ValueError, FileExistsError) as e:
        raise SystemExit(f"error: {e}") from None
    enable_compilation_cache()
    jobs = plan(request)
    n_eps = sum(j.per_config * len(j.configs) for j in jobs)
    print(f"{len(jobs)} datasets, {n_eps} expert episodes on {jax.devices()[0].device_kind}; "
          "compiling first (a minute or more) ...", flush=True)
    t0 = time.time()
    try:
        manifest = generate_suite(args.out, request, overwrite=args.overwrite,
                                  log=lambda m: print(m, flush=True))
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    wall = time.time() - t0
    print(f"\n{'dataset':58s} {'traj':>5s} {'tries':>6s} {'failed':>6s} {'success':>7s} "
          f"{'T':>5s} {'MB':>7s}")
    kept = manifest["generator"].get("previous", {}).get("files", [])
    for e in (e for e in manifest["datasets"] if e["file"] not in kept):
        size = os.path.getsize(os.path.join(args.out, e["file"])) / 2**20
        print(f"{e['file']:58s} {e['trajectories']:5d} {e['attempts']:6d} {e['failed']:6d} "
              f"{e['success_rate']:7.1%} {e['shape']['T']:5d} {size:7.1f}")
    print(f"\nwrote {len(manifest['datasets']) - len(kept)} datasets and manifest.json to "
          f"{args.out} in {wall:.1f} s" + (f"; the manifest also lists the {len(kept)} other "
                                           "datasets already there" if kept else ""))
    return 0


def cmd_pretrain(args) -> int:
    try:
        overrides = {k: v for k, v in (("batch_size", args.batch_size), ("lr", args.lr)) if v}
        model_cfg = DuSkillConfig(**overrides)
        cfg = PretrainConfig(steps=args.steps or None, chunk=args.chunk, seeds=args.seeds,
                             seed=args.seed, checkpoint_dir=os.path.join(args.out, "checkpoints"))
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    if os.path.isdir(args.out) and os.listdir(args.out) and not os.path.isdir(cfg.checkpoint_dir):
        raise SystemExit(f"error: {args.out} is not empty and holds no checkpoints; choose a new "
                         "folder (an existing run's folder is resumed)")
    enable_compilation_cache()
    try:
        traj = load_dataset(args.data, args.domain, args.level, "train")
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    print(f"{traj.num_trajectories} trajectories ({int(traj.lengths.sum())} steps) of "
          f"{args.domain}/{args.level}; {cfg.seeds} seed(s), "
          f"{cfg.steps or model_cfg.num_steps} steps in chunks of {cfg.chunk}", flush=True)
    try:
        state, logs = pretrain(model_cfg, to_device(traj), cfg, log=lambda m: print(m, flush=True))
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    log_path = os.path.join(args.out, "log.json")
    if os.path.exists(log_path):  # a resumed run extends the earlier log
        with open(log_path) as f:
            earlier = json.load(f)
        logs = [r for r in earlier if r["step"] < (logs[0]["step"] if logs else 1 << 62)] + logs
    write_json(log_path, logs)
    print(f"checkpoints in {cfg.checkpoint_dir}; log in {log_path}")
    return 0


def cmd_fewshot(args) -> int:
    """Few-shot fine-tuning of a pretraining run's seeds on one target."""
    try:
        cfg = FewShotConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr or None)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    enable_compilation_cache()
    try:
        fewshot_run(args.checkpoint, args.data, args.domain, args.level, args.target, args.out,
                    cfg, seed=args.seed, log=lambda m: print(m, flush=True))
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        raise SystemExit(f"error: {e}") from None
    print(f"policies in {args.out}/policy; record in {args.out}/fewshot.json")
    return 0


def cmd_evaluate(args) -> int:
    """Evaluates a `duskill-mjx fewshot` folder on its target in the MJX env."""
    enable_compilation_cache()
    try:
        out = evaluate_run(args.fewshot, args.episodes, args.max_steps or None, args.seed,
                           log=lambda m: print(m, flush=True))
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    if args.out:
        _check_output(args.out, args.overwrite)
        write_json(args.out, out)
        print(f"wrote {args.out}")
    return 0


def _add_task_args(p: argparse.ArgumentParser, domains_default: list[str]) -> None:
    p.add_argument("--sequence", default="puck-drawer-button-door",
                   help="order of the sub-tasks puck, drawer, button, door (default %(default)s)")
    p.add_argument("--domains", nargs="+", default=domains_default,
                   help="domain types among speed, energy, wind (default %(default)s)")
    p.add_argument("--omega", default="4",
                   help="omega in [0, 8] for all stages, or one per stage as 'a-b-c-d' "
                        "(default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the layout")
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--overwrite", action="store_true", help="replace existing output files")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="duskill-mjx",
        description="DuSkill (offline skill diffusion) on multi-stage Meta-World in MJX.")
    sub = parser.add_subparsers(dest="command", required=True)

    q = sub.add_parser("quickstart", help="expert episodes in each domain, results and a picture",
                       description="The README's main job: the scripted expert runs one "
                       "episode per domain; prints per-stage results and writes OUT/scene.png.")
    _add_task_args(q, ["speed", "energy", "wind"])
    q.add_argument("--out", default="out/quickstart", help="output folder (default %(default)s)")
    q.add_argument("--max-steps", type=int, default=0,
                   help="cap on env steps per episode (default: the episode length)")
    q.set_defaults(func=cmd_quickstart)

    r = sub.add_parser("render", help="PNG of the scene after reset",
                       description="Writes a PNG of the scene of a task after reset (one tile "
                       "per random layout). Offscreen: MUJOCO_GL=osmesa on a CPU machine "
                       "(Debian package libosmesa6), egl on a GPU machine.")
    _add_task_args(r, ["speed"])
    r.add_argument("--out", default="out/scene.png", help="PNG path (default %(default)s)")
    r.add_argument("--layouts", type=int, default=1, help="number of random layouts to tile")
    r.add_argument("--camera", default="front", choices=["front", "top"])
    r.add_argument("--video", default="", help="also write an expert episode as a GIF here")
    r.add_argument("--frame-every", type=int, default=10, help="env steps per video frame")
    r.add_argument("--fps", type=float, default=20.0, help="video frames per second")
    r.set_defaults(func=cmd_render)

    d = sub.add_parser("datasets", help="generate the paper's expert datasets",
                       description="Generates the expert datasets of the paper's appendix "
                       "(training sets: 20 trajectories per source configuration; few-shot "
                       "sets: 3 per target configuration) in one jitted call per round, "
                       "replacing failed episodes with fresh seeds, and writes one .npz per "
                       "dataset plus manifest.json. Use a GPU for the full suite; on a CPU "
                       "shrink it, e.g. --domains speed --levels source --train-per-config 1 "
                       "--fewshot-per-config 1 --spare-per-config 0.")
    d.add_argument("--domains", nargs="+", default=list(DOMAINS), help="default: all")
    d.add_argument("--levels", nargs="+", default=list(LEVELS), help="default: all")
    d.add_argument("--splits", nargs="+", default=list(SPLITS), help="default: both")
    d.add_argument("--train-per-config", type=int, default=20,
                   help="trajectories per source configuration (default %(default)s)")
    d.add_argument("--fewshot-per-config", type=int, default=3,
                   help="trajectories per target configuration (default %(default)s)")
    d.add_argument("--spare-per-config", type=int, default=1,
                   help="extra episodes per configuration in the first round, so that a rare "
                   "failure needs no replacement round (default %(default)s; 0 on a CPU "
                   "halves a run of one trajectory per configuration)")
    d.add_argument("--max-steps", type=int, default=0, help="episode cap (default: env's)")
    d.add_argument("--schedule", default="auto",
                   help="first round's schedule on the device: lockstep (every episode at "
                   "once) or queue (longest first through fewer slots; same episodes; faster "
                   "on a GPU, but on a CPU, where lockstep runs one lane at a time, the "
                   "queue's vmapped slots are several times slower); default %(default)s: "
                   "lockstep on a CPU, queue on a GPU")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out", default="out/datasets", help="output folder (default %(default)s)")
    d.add_argument("--overwrite", action="store_true",
                   help="write into a non-empty folder: datasets of the same file are "
                   "replaced, the manifest keeps listing the others")
    d.set_defaults(func=cmd_datasets)

    t = sub.add_parser("pretrain", help="pretrain DuSkill on a level's training set",
                       description="Pretrains DuSkill (the paper's defaults: 1e5 steps, batch "
                       "128, lr 1e-3) on DATA/{domain}/{level}/train.npz, N seeds vmapped in "
                       "one program, logging and checkpointing every --chunk steps. Running it "
                       "again on the same --out resumes the latest checkpoint.")
    t.add_argument("--data", required=True, help="dataset folder (from `duskill-mjx datasets`)")
    t.add_argument("--domain", default="speed", choices=list(DOMAINS))
    t.add_argument("--level", default="source", choices=list(LEVELS))
    t.add_argument("--steps", type=int, default=0, help="update steps (default: 1e5)")
    t.add_argument("--chunk", type=int, default=1000, help="steps per jitted chunk")
    t.add_argument("--seeds", type=int, default=1, help="seeds trained side by side")
    t.add_argument("--seed", type=int, default=0, help="first seed")
    t.add_argument("--batch-size", type=int, default=0, help="default: 128")
    t.add_argument("--lr", type=float, default=0.0, help="default: 1e-3")
    t.add_argument("--out", default="out/pretrain", help="run folder (default %(default)s)")
    t.set_defaults(func=cmd_pretrain)

    f = sub.add_parser("fewshot", help="fine-tune a pretraining run on a target's few-shot set",
                       description="Initializes each seed's high-level policy from the priors "
                       "of a `duskill-mjx pretrain` run and fine-tunes it (decoder frozen) on "
                       "DATA/{domain}/{level}/fewshot/{target}.npz.")
    f.add_argument("--checkpoint", required=True,
                   help="the pretraining run's checkpoint folder (PRETRAIN_OUT/checkpoints)")
    f.add_argument("--data", required=True, help="dataset folder")
    f.add_argument("--domain", default="speed", choices=list(DOMAINS))
    f.add_argument("--level", default="source", choices=list(LEVELS))
    f.add_argument("--target", required=True,
                   help="target configuration, e.g. puck-button-drawer-door_4-4-4-4")
    f.add_argument("--steps", type=int, default=2000, help="Adam steps (default 2000)")
    f.add_argument("--batch-size", type=int, default=128)
    f.add_argument("--lr", type=float, default=0.0, help="default: the method's lr")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--out", default="out/fewshot", help="output folder (default %(default)s)")
    f.set_defaults(func=cmd_fewshot)

    e = sub.add_parser("evaluate", help="evaluate few-shot policies in the MJX env",
                       description="Runs --episodes randomized episodes per seed of a "
                       "`duskill-mjx fewshot` folder's policies on its target; prints the mean "
                       "stages completed (0-4) and its std over seeds, as Table 1.")
    e.add_argument("--fewshot", required=True, help="a `duskill-mjx fewshot` output folder")
    e.add_argument("--episodes", type=int, default=10, help="episodes per seed")
    e.add_argument("--max-steps", type=int, default=0, help="episode cap (default: env's)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--out", default="", help="also write the result as JSON here")
    e.add_argument("--overwrite", action="store_true")
    e.set_defaults(func=cmd_evaluate)

    add_table_parsers(sub)  # table1, tables, embeddings
    add_online_parsers(sub)  # online, table2
    add_reproduce_parser(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "layouts", 1) < 1:
        parser.error(f"--layouts must be >= 1, got {args.layouts}")
    if getattr(args, "frame_every", 1) < 1 or getattr(args, "fps", 1.0) <= 0:
        parser.error("--frame-every must be >= 1 and --fps > 0")
    if (getattr(args, "max_steps", None) or 0) < 0:  # online/table2 default to None
        parser.error(f"--max-steps must be >= 0, got {args.max_steps}")
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
