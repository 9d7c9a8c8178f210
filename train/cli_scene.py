"""The ``quickstart`` and ``render`` commands: the scripted expert's episodes and pictures
of the scene (:mod:`envs.render`). :mod:`train.cli` adds them to its parser, after
choosing MuJoCo's GL backend."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from duskill_base import xla
from duskill_base.progress import bar, log, working
from duskill_base.xla import enable_compilation_cache
from envs.render import (
    CAMERAS,
    label,
    render_frames,
    render_trajectory,
    save_gif,
    save_png,
    schematic_frame,
    tile,
)
from envs.tasks import DOMAINS
from experts.scripted import make_expert
from train.cli_args import (
    check_outputs,
    count,
    flag_errors,
    pixels,
    positive,
    seed,
)

QUICKSTART_OUT = "out/quickstart"  # quickstart's own folder: a rerun replaces its picture
PATH_EVERY = 5  # env steps between the points of the hand's path in quickstart's picture


def _task_params(args, domains) -> list:
    """Checked EnvParams of --sequence and --omega in each of ``domains``."""
    with flag_errors(f"--sequence {args.sequence!r}"):
        envs.parse_sequence(args.sequence)
    with flag_errors(f"--omega {args.omega!r}"):
        envs.parse_omega(args.omega)
    return [envs.make_params(args.sequence, d, args.omega) for d in domains]


def _omega_text(params) -> str:
    return "-".join(f"{o:g}" for o in np.asarray(params.omega).tolist())


def _pictures(env, states, camera, args, paths=None):
    """Rendered frames, or top-down schematics where no GL backend can render."""
    try:
        return render_frames(env, states, camera=camera, height=args.height,
                             width=args.width, paths=paths), "rendered"
    except RuntimeError as e:
        log(f"note: {e}\nnote: drawing a top-down schematic instead")
        return [schematic_frame(env, s, args.height, args.width) for s in states], "schematic"


def cmd_quickstart(args) -> int:
    out = args.out or QUICKSTART_OUT
    params_list = _task_params(args, args.domains)
    # quickstart's own folder is its to replace; a folder given with --out is not
    [png] = check_outputs("--out", out, ["scene.png"], args.overwrite or args.out is None)
    enable_compilation_cache()
    env = envs.make(args.sequence, args.domains[0], args.omega)
    expert = make_expert(env.config)
    max_steps = env.episode_length if args.max_steps is None else args.max_steps
    hand = envs.OBS_SLICES["hand"]

    def episode(key, params):
        """Runs the expert until the lane is done (one lane: batch 1 is fastest on a CPU),
        keeping the hand's position every PATH_EVERY steps for the picture."""
        s0 = env.reset_with_params(key, params)
        path0 = jnp.full((max_steps // PATH_EVERY + 2, 3), jnp.nan).at[0].set(s0.obs[hand])

        def cond(c):
            s, _ = c
            return (s.done == 0) & (s.pipeline_state.task.t < max_steps)

        def body(c):
            s, path = c
            s = env.step(s, expert(s))
            t = s.pipeline_state.task.t
            keep = (t % PATH_EVERY == 0) | (s.done > 0)
            i = jnp.where(s.done > 0, t // PATH_EVERY + 1, t // PATH_EVERY)
            return s, jnp.where(keep, path.at[i].set(s.obs[hand]), path)

        last, path = jax.lax.while_loop(cond, body, (s0, path0))
        return s0, last, path

    run = xla.jit(episode)
    log(f"scene: {envs.ENV_VERSION}, control period {env.dt * 1000:.1f} ms "
        f"({env.config.n_substeps} x {env.config.timestep * 1000:.2f} ms physics steps), "
        f"sequence {args.sequence}, omega {envs.parse_omega(args.omega)}")
    log("the first episode compiles the program (about a minute on a CPU)")
    firsts, lasts, ends, paths = [], [], [], []
    header = f"{'domain':8s} {'stage':5s} {'sub-task':8s} {'success':7s} {'counted':7s} " \
             f"{'steps':>6s} {'budget':>6s} {'energy':>7s}"
    rows = []
    with bar(total=len(args.domains), desc="expert episodes", unit="episode") as progress:
        for name, params in zip(args.domains, params_list):
            # each domain's own layout, the same whatever the other domains asked for
            key = jax.random.fold_in(jax.random.PRNGKey(args.seed), envs.parse_domain(name))
            t0 = time.time()
            first, last, path = jax.block_until_ready(run(key, params))
            wall = time.time() - t0
            task = last.pipeline_state.task
            seq = np.asarray(params.sequence)
            for k in range(4):
                rows.append(f"{name:8s} {k:5d} {envs.SUBTASKS[seq[k]]:8s} "
                            f"{str(bool(task.success[k])):7s} {str(bool(task.completed[k])):7s} "
                            f"{int(task.steps[k]):6d} {int(task.budgets[k]):6d} "
                            f"{float(task.energy[k]):7.3f}")
            done = int(last.metrics["stages_completed"])
            rows.append(f"{name:8s} stages completed {done}/4 in {int(task.t)} steps "
                        f"({wall:.1f} s wall)")
            log(rows[-1])
            firsts.append(first)
            lasts.append(last)
            paths.append(np.asarray(path))
            ends.append((done, int(task.t)))
            progress.update(1)
    log("")
    log(header)
    log("\n".join(rows))
    frames, kind = _pictures(env, firsts + lasts, "objects", args,
                             paths=[None] * len(firsts) + paths)
    labels = [[f"{name}, omega {_omega_text(p)}", "at reset"]
              for name, p in zip(args.domains, params_list)]
    labels += [[f"{name}, omega {_omega_text(p)}",
                f"{done}/4 stages in {t} steps ({t * env.dt:.1f} s)", "the hand's path in yellow"]
               for name, p, (done, t) in zip(args.domains, params_list, ends)]
    frames = [label(f, lines) for f, lines in zip(frames, labels)]
    save_png(tile(frames, columns=len(args.domains), gap=4), png, overwrite=True)
    log(f"\nwrote {png} ({kind}): top row each domain's layout at reset, bottom row the end "
        f"of its episode and the hand's path ({', '.join(args.domains)})")
    return 0


def cmd_render(args) -> int:
    [params] = _task_params(args, [args.domain])
    names = ["scene.png"] + (["expert.gif"] if args.video else [])
    paths = check_outputs("--out", args.out, names, args.overwrite)
    enable_compilation_cache()
    env = envs.MultiStageEnv(params)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.layouts)
    reset = xla.jit(env.reset)
    states = [reset(k) for k in keys]
    frames, kind = _pictures(env, states, args.camera, args)
    save_png(tile(frames, columns=min(len(frames), 3), gap=4 if len(frames) > 1 else 0),
             paths[0], overwrite=args.overwrite)
    log(f"wrote {paths[0]} ({kind}; {args.layouts} layout(s), camera {args.camera})")
    if args.video:
        _expert_video(env, params, keys[0], args, paths[1])
    return 0


def _expert_video(env, params, key, args, path) -> None:
    """An expert episode of the first layout as a GIF (one frame every --frame-every steps)."""
    expert = make_expert(env.config)
    every = args.frame_every
    n_frames = max(1, env.episode_length // every)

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

    with working("expert episode for the video (compiling, then running)"):
        d0, bases, (qpos, mocap, done, completed) = jax.device_get(record(key, params))
    end = int(np.argmax(done > 0)) + 1 if np.any(done > 0) else len(done)
    qpos = np.concatenate([d0.qpos[None], qpos[:end]])
    mocap = np.concatenate([d0.mocap_pos[None], mocap[:end]])
    frames = render_trajectory(env, qpos, mocap, bases, camera=args.camera,
                               height=args.height, width=args.width)
    save_gif(frames, path, fps=args.fps, overwrite=args.overwrite)
    log(f"wrote {path}: {len(frames)} frames, every {every} env steps; the expert "
        f"completed {int(completed[end - 1])}/4 stages")


def _add_task_args(p, plural: bool, domains_default) -> None:
    p.add_argument("--sequence", default="puck-drawer-button-door",
                   help="order of the sub-tasks puck, drawer, button, door (default %(default)s)")
    if plural:
        p.add_argument("--domains", nargs="+", default=domains_default, choices=list(DOMAINS),
                       metavar="DOMAIN", help="domain types among speed, energy, wind "
                       "(default: %(default)s)")
    else:
        p.add_argument("--domain", default=domains_default, choices=list(DOMAINS),
                       help="domain type: speed, energy or wind (default %(default)s)")
    p.add_argument("--omega", default="4",
                   help="omega in [0, 8] for all stages, or one per stage as 'a-b-c-d' "
                        "(default %(default)s)")
    p.add_argument("--seed", type=seed, default=0,
                   help="PRNG seed of the layout, in [0, 2**31) (default %(default)s)")
    p.add_argument("--height", type=pixels, default=360,
                   help="picture height in pixels, 1 to 4096 (default %(default)s)")
    p.add_argument("--width", type=pixels, default=480,
                   help="picture width in pixels, 1 to 4096 (default %(default)s)")


def add_scene_parsers(sub) -> None:
    """Registers ``quickstart`` and ``render`` on the CLI's subparsers."""
    q = sub.add_parser("quickstart", help="expert episodes in each domain, results and a picture",
                       description="The README's main job: the scripted expert runs one "
                       "episode per domain, each in its own layout; prints per-stage results "
                       "and writes OUT/scene.png (each domain's layout at reset above the end "
                       "of its episode, labelled). Run again without flags, it replaces its "
                       "own out/quickstart/scene.png.")
    _add_task_args(q, True, ["speed", "energy", "wind"])
    q.add_argument("--out", default=None,
                   help=f"output folder (default {QUICKSTART_OUT}, whose scene.png a rerun "
                   "replaces; a folder given here keeps its scene.png unless --overwrite)")
    q.add_argument("--overwrite", action="store_true",
                   help="replace OUT/scene.png in a folder given with --out (default: refuse)")
    q.add_argument("--max-steps", type=count(), default=None,
                   help="cap on env steps per episode (default: the episode length, 3000)")
    q.set_defaults(func=cmd_quickstart)

    r = sub.add_parser("render", help="PNG of the scene after reset (and an expert GIF)",
                       description="Writes OUT/scene.png, the scene of a task after reset "
                       "(one tile per random layout), and with --video OUT/expert.gif, an "
                       "expert episode of the first layout. Offscreen: MUJOCO_GL=osmesa on a "
                       "CPU machine (Debian package libosmesa6), egl on a GPU machine.")
    _add_task_args(r, False, "speed")
    r.add_argument("--out", default="out/render",
                   help="output folder of scene.png (and expert.gif) (default %(default)s)")
    r.add_argument("--overwrite", action="store_true",
                   help="replace scene.png / expert.gif in OUT (default: refuse)")
    r.add_argument("--layouts", type=count(1, 64), default=1,
                   help="random layouts to tile, 1 to 64 (default %(default)s)")
    r.add_argument("--camera", default="objects", choices=list(CAMERAS),
                   help="objects: from across the table, the arm behind the objects; front "
                   "and top: the scene file's cameras (default %(default)s)")
    r.add_argument("--video", action="store_true",
                   help="also write OUT/expert.gif, an expert episode (default: no video)")
    r.add_argument("--frame-every", type=count(1, 3000), default=10,
                   help="env steps per video frame (default %(default)s)")
    r.add_argument("--fps", type=positive(100.0), default=20.0,
                   help="video frames per second, in (0, 100] (default %(default)s)")
    r.set_defaults(func=cmd_render)


__all__ = ["QUICKSTART_OUT", "add_scene_parsers", "cmd_quickstart", "cmd_render"]
