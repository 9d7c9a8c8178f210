"""Scaling over devices and processes: expert env steps/s, the dataset-suite time and
pretraining's update steps/s.

Two modes, each measurement in fresh processes that run the code users run
(duskill_base.lanes.map_lanes splitting lanes over every device of the run):

* **devices** (default, ``--devices 1 2 4 8``): one process per device count d that the
  machine has. GPU: the child gets ``CUDA_VISIBLE_DEVICES=0,..,d-1``; CPU: it gets
  ``XLA_FLAGS=--xla_force_host_platform_device_count=d`` (the host's cores are shared, so
  CPU numbers only check the code path, not the speed-up). Speed-ups are relative to 1
  device. Targets: >= 1.8x on 2 GPUs and >= 3.5x on 4.
* **processes** (``--processes 1 2 4``): p local processes of one run, started by
  duskill_base.distributed's launcher. CPU: ``--total-devices`` T (default 4) forced
  devices split T/p per process, so that every row runs the same T-device programs: its
  datasets and env states must equal 1 process's bit for bit (the correctness figure),
  and its time against 1 process is what the processes cost (the gathers, the
  collectives through gloo, process 0's host work; the cores are shared, so not speed).
  GPU: ``--gpus-per-process`` g (default 1) GPUs each, p x g in all; rows of different
  device counts are compared to none.

Per row:

* **env steps/s** (weak scaling): the matched scripted expert on ``--lanes-per-device x d``
  lanes (mixed domains, omegas and sequences) for ``--steps`` env steps through
  :func:`experts.generate.make_episode_runner`; the best of ``--repeats`` timed calls
  after a compiling one. Env steps are counted from the lanes' final step counters; the
  digest is the sha256 of the first timed call's final states.
* **dataset suite** (strong scaling, fixed work): :func:`experts.datasets.generate_suite`
  on the request given by the flags (default: the paper's whole suite), run twice (seeds
  0 and 1): the first includes compilation, the second is the time after it (devices
  mode: it loads the compiled programs from a persistent cache that is fresh in each
  run, tracing and loading stay in its time; processes mode: both runs share one env,
  so the second reuses the programs in memory, since processes other than 0 cannot load
  them from the cache: on a CPU its keys differ by process). The digest is the sha256 of
  the files' sha256s.
* **pretraining** (strong scaling, fixed work): :func:`train.pretrain.pretrain`, as
  ``duskill-mjx pretrain`` runs it, of ``--pretrain-seeds`` DuSkill seeds (spread over
  every device of the run where they divide by its device count) on a synthetic dataset
  of the real shapes, ``--pretrain-steps`` in chunks of ``--pretrain-chunk``; update
  steps/s (all seeds') over the chunks after the first, which compiles. The digest is the
  sha256 of the trained parameters.

  python benchmarks/scaling.py --out out/benchmarks
  # tiny, on a CPU:
  python benchmarks/scaling.py --out /tmp/scaling --devices 1 2 --lanes-per-device 2 \\
      --steps 20 --repeats 1 --suite-domains speed --suite-levels source \\
      --suite-splits fewshot --suite-fewshot-per-config 1 --suite-max-steps 20 \\
      --suite-max-rounds 1 --pretrain-steps 20 --pretrain-chunk 10 --pretrain-hidden 16 \\
      --pretrain-batch-size 8
  # 1, 2 and 4 processes of 4 CPU devices in all:
  python benchmarks/scaling.py --out /tmp/scaling_p --processes 1 2 4 --lanes-per-device 2 \\
      --steps 50 --repeats 1 --suite-domains speed --suite-levels source \\
      --suite-splits fewshot --suite-fewshot-per-config 1 --suite-max-steps 1500 \\
      --pretrain-steps 40 --pretrain-chunk 10 --pretrain-hidden 16 --pretrain-batch-size 8

Writes ``scaling.json`` and ``scaling.md`` into --out.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import subprocess
import sys
import tempfile
import time

from report import add_out_arguments, refuse_overwrite  # benchmarks/report.py

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _ROOT)


def _probe() -> dict:
    """Backend, device count and kind, asked of a subprocess (the parent never holds a GPU)."""
    code = ("import jax, json; d = jax.devices(); print(json.dumps(dict(backend="
            "jax.default_backend(), count=len(d), kind=d[0].device_kind)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=_ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _child_env(backend: str, d: int) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([_ROOT] + [p for p in [env.get("PYTHONPATH")] if p])
    if backend == "gpu":
        env["CUDA_VISIBLE_DEVICES"] = ",".join(str(i) for i in range(d))
    else:
        flags = [f for f in env.get("XLA_FLAGS", "").split()
                 if not f.startswith("--xla_force_host_platform_device_count")]
        env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={d}"])
    return env


def _lanes(n: int):
    """n lanes cycling through the 3 domains, omegas 0..8 and the 24 sequences."""
    import envs

    return envs.stack_params([
        envs.make_params(envs.ALL_SEQUENCES[i % len(envs.ALL_SEQUENCES)],
                         envs.DOMAINS[i % 3], float(2 * ((i // 3) % 5)))
        for i in range(n)])


def _digest(tree) -> str:
    """sha256 of every leaf's bytes (host numpy arrays), in tree order."""
    import jax
    import numpy as np

    h = hashlib.sha256()
    for x in jax.tree.leaves(tree):
        h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()


def _steps_rate(lanes: int, steps: int, chunk: int, repeats: int) -> dict:
    import jax
    import numpy as np

    import envs
    from duskill_base.lanes import to_host
    from experts.generate import CollectorConfig, make_episode_runner

    env = envs.MultiStageEnv()
    run = make_episode_runner(env, CollectorConfig(max_steps=steps, chunk=min(chunk, steps)))
    params = _lanes(lanes)
    keys = jax.random.split(jax.random.PRNGKey(0), lanes)
    t0 = time.perf_counter()
    out = jax.block_until_ready(run(keys, params, params.omega))
    compile_s = time.perf_counter() - t0
    best, env_steps, digest = float("inf"), 0, None
    for r in range(repeats):
        keys = jax.random.split(jax.random.PRNGKey(r + 1), lanes)
        t0 = time.perf_counter()
        out = jax.block_until_ready(run(keys, params, params.omega))
        wall = time.perf_counter() - t0
        host = to_host(out)
        digest = digest or _digest(host)
        if wall < best:
            best, env_steps = wall, int(np.sum(host.t))
    return dict(lanes=lanes, steps=steps, compile_and_first_s=compile_s, best_s=best,
                env_steps=env_steps, env_steps_per_s=env_steps / best, digest=digest)


def _suite_time(args) -> dict:
    import shutil

    import envs
    from duskill_base import distributed
    from experts.datasets import SuiteRequest, generate_suite

    shared_env = envs.MultiStageEnv() if args.processes else None

    kw = dict(max_rounds=args.suite_max_rounds, max_steps=args.suite_max_steps)
    for name in ("domains", "levels", "splits"):
        if getattr(args, f"suite_{name}"):
            kw[name] = tuple(getattr(args, f"suite_{name}"))
    if args.suite_train_per_config:
        kw["train_per_config"] = args.suite_train_per_config
    if args.suite_fewshot_per_config:
        kw["fewshot_per_config"] = args.suite_fewshot_per_config
    runs = []
    for seed in (0, 1):
        # One folder for the run's processes (process 0 writes into it).
        root = distributed.on_main("scaling root", lambda: tempfile.mkdtemp(prefix="scaling_suite"))
        t0 = time.perf_counter()
        try:
            manifest, complete = generate_suite(root, SuiteRequest(seed=seed, **kw),
                                                overwrite=True, env=shared_env,
                                                log=lambda _: None), True
        except RuntimeError:  # some configuration missed its count (e.g. tiny --suite-max-steps)
            def read():
                with open(os.path.join(root, "manifest.json")) as f:
                    return json.load(f)

            manifest, complete = distributed.on_main("scaling manifest", read), False
        wall = time.perf_counter() - t0
        rounds = manifest["generator"]["timings"]["rounds"]
        files = "".join(d["sha256"] for d in manifest["datasets"])
        runs.append(dict(seed=seed, wall_s=wall, rounds=len(rounds),
                         device_s=sum(r["wall_s"] for r in rounds),
                         episodes=sum(r["lanes"] for r in rounds),
                         valid_env_steps=sum(r["valid_env_steps"] for r in rounds),
                         datasets=len(manifest["datasets"]), complete=complete,
                         digest=hashlib.sha256(files.encode()).hexdigest()))
        distributed.on_main("scaling cleanup", lambda: shutil.rmtree(root))
    return dict(request=kw, first=runs[0], second=runs[1])


def _pretrain_time(args) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from duskill_mjx.config import DuSkillConfig
    from duskill_mjx.data import DeviceDataset
    from train.checkpoints import tree_digest
    from train.pretrain import PretrainConfig, pretrain

    # the same synthetic episodes on every process: real shapes, random values
    rng = np.random.default_rng(0)
    n, t = 8, 200
    data = DeviceDataset(
        observations=jnp.asarray(rng.normal(size=(n, t + 1, 80)), jnp.float32),
        actions=jnp.asarray(np.tanh(rng.normal(size=(n, t, 4))), jnp.float32),
        valid=jnp.ones((n, t), bool),
        omega=jnp.asarray(rng.choice([0.0, 2, 4, 6, 8], (n, t)), jnp.float32),
        subtask=jnp.zeros((n, t), jnp.int32), stage=jnp.zeros((n, t), jnp.int32),
        lengths=jnp.full((n,), t, jnp.int32))
    sizes = {"hidden": args.pretrain_hidden, "batch_size": args.pretrain_batch_size}
    model = DuSkillConfig(**{k: v for k, v in sizes.items() if v})
    seeds, steps, chunk = args.pretrain_seeds, args.pretrain_steps, args.pretrain_chunk
    t0 = time.perf_counter()
    state, rows = pretrain(model, data, PretrainConfig(steps=steps, chunk=chunk, seeds=seeds),
                           log=lambda _: None)
    wall = time.perf_counter() - t0
    after = rows[-1]["wall_s"] - rows[0]["wall_s"]  # the chunks after the compiling one
    return dict(seeds=seeds, steps=steps, chunk=chunk, hidden=model.hidden,
                batch_size=model.batch_size, spread=seeds % jax.device_count() == 0,
                first_chunk_s=rows[0]["wall_s"], after_compile_s=after,
                steps_per_s=(steps - chunk) * seeds / after, wall_s=wall,
                digest=tree_digest(state.params))


def child(args) -> None:
    """Measures on every device of the run (this process's, or every process's in the
    processes mode); process 0 prints one JSON line."""
    from duskill_base import distributed

    joined = distributed.initialize_from_env()
    import jax

    from duskill_base.lanes import lane_mesh

    # A fresh persistent compile cache: each run's first compile is real, and the suite's
    # second run (a new jit of the same program inside generate_suite) reuses it.
    cache = distributed.on_main("scaling cache", lambda: tempfile.mkdtemp(prefix="scaling_cache"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    d = jax.device_count()
    if d != args.child:
        raise SystemExit(f"child expected {args.child} devices, sees {d}")
    rec = dict(devices=d, processes=jax.process_count(), joined=joined,
               local_devices=jax.local_device_count(),
               mesh_devices=int(lane_mesh().devices.size),
               device_kind=jax.devices()[0].device_kind, backend=jax.default_backend())
    rec["steps"] = _steps_rate(args.lanes_per_device * d, args.steps, args.chunk, args.repeats)
    if not args.skip_suite:
        rec["suite"] = _suite_time(args)
    if not args.skip_pretrain:
        rec["pretrain"] = _pretrain_time(args)
    if distributed.is_main():
        print("RESULT " + json.dumps(rec), flush=True)


def _markdown(record: dict) -> str:
    if record["mode"] == "processes":
        return _markdown_processes(record)
    rows = record["results"]
    base = rows[0] if rows and rows[0]["devices"] == 1 else None
    lines = [f"card: {record['device_kind']} ({record['backend']}); "
             f"{record['args']['lanes_per_device']} lanes per device, "
             f"{record['args']['steps']} env steps; speed-ups relative to 1 device", "",
             "| devices | env steps/s | speed-up | suite after compile (s) | speed-up "
             "| suite incl. compile (s) | pretraining steps/s | speed-up |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        rate = r["steps"]["env_steps_per_s"]
        su = f"{rate / base['steps']['env_steps_per_s']:.2f}x" if base else "-"
        if "suite" in r:
            s2, s1 = r["suite"]["second"]["wall_s"], r["suite"]["first"]["wall_s"]
            ss = f"{base['suite']['second']['wall_s'] / s2:.2f}x" if base and "suite" in base else "-"
            flag = "" if r["suite"]["second"]["complete"] else " (incomplete)"
            suite = f"{s2:.1f}{flag} | {ss} | {s1:.1f}"
        else:
            suite = "- | - | -"
        lines.append(f"| {r['devices']} | {rate:,.0f} | {su} | {suite} | "
                     f"{_pretrain_cells(r, base, 'speed-up')} |")
    return "\n".join(lines) + "\n"


def _pretrain_cells(row: dict, base, compare: str) -> str:
    """Pretraining's steps/s and its speed-up over ``base`` (``compare`` "speed-up") or its
    time against ``base`` ("time")."""
    if "pretrain" not in row:
        return "- | -"
    rate = row["pretrain"]["steps_per_s"]
    ref = base["pretrain"]["steps_per_s"] if base and "pretrain" in base else None
    if ref is None:
        rel = "-"
    else:
        rel = f"{rate / ref:.2f}x" if compare == "speed-up" else f"{ref / rate:.2f}x"
    return f"{rate:,.1f} | {rel}"


def _same(row: dict, base: dict, *path) -> str:
    """yes / NO where ``row`` and ``base`` (of the same device count) have digests, else -."""
    def get(r):
        for p in path:
            r = r.get(p) if isinstance(r, dict) else None
        return r

    if base is None or row["devices"] != base["devices"] or get(row) is None:
        return "-"
    return "yes" if get(row) == get(base) else "NO"


def _markdown_processes(record: dict) -> str:
    rows = record["results"]
    base = rows[0] if rows and rows[0]["processes"] == 1 else None
    out = io.StringIO()
    out.write(f"card: {record['device_kind']} ({record['backend']}); "
              f"{record['args']['lanes_per_device']} lanes per device, "
              f"{record['args']['steps']} env steps; times relative to 1 process of as many "
              "devices\n\n")
    out.write("| processes | devices (per process) | env steps/s | time vs 1 process "
              "| suite after compile (s) | time vs 1 process | suite incl. compile (s) "
              "| pretraining steps/s | time vs 1 process "
              "| whole run (s) | same env states | same datasets | same parameters |\n")
    out.write("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|:---:|:---:|:---:|\n")
    for r in rows:
        like = base if base and base["devices"] == r["devices"] else None
        st = r["steps"]
        rel = f"{st['best_s'] / like['steps']['best_s']:.2f}x" if like else "-"
        if "suite" in r:
            s2, s1 = r["suite"]["second"]["wall_s"], r["suite"]["first"]["wall_s"]
            srel = (f"{s2 / like['suite']['second']['wall_s']:.2f}x"
                    if like and "suite" in like else "-")
            flag = "" if r["suite"]["second"]["complete"] else " (incomplete)"
            suite = f"{s2:.1f}{flag} | {srel} | {s1:.1f}"
            same = {_same(r, like, "suite", run, "digest") for run in ("first", "second")}
            same_suite = "NO" if "NO" in same else same.pop() if len(same) == 1 else "-"
        else:
            suite, same_suite = "- | - | -", "-"
        out.write(f"| {r['processes']} | {r['devices']} ({r['local_devices']}) "
                  f"| {st['env_steps_per_s']:,.0f} | {rel} | {suite} "
                  f"| {_pretrain_cells(r, like, 'time')} | {r['process_s']:.1f} "
                  f"| {_same(r, like, 'steps', 'digest')} | {same_suite} "
                  f"| {_same(r, like, 'pretrain', 'digest')} |\n")
    return out.getvalue()


def _run_devices(args, probe: dict) -> tuple[list, list]:
    counts = sorted({d for d in args.devices if d <= probe["count"]} if probe["backend"] == "gpu"
                    else set(args.devices))  # a CPU can fake any count
    skipped = sorted(set(args.devices) - set(counts))
    if skipped:
        print(f"skipping device counts {skipped}: this machine has {probe['count']}", flush=True)
    results = []
    for d in counts:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, os.path.abspath(__file__), *sys.argv[1:],
                               "--child", str(d)], env=_child_env(probe["backend"], d),
                              cwd=_ROOT, capture_output=True, text=True)
        results.append(_result(proc.returncode, proc.stdout + proc.stderr, f"{d}-device",
                               time.perf_counter() - t0))
    return results, skipped


def _run_processes(args, probe: dict) -> tuple[list, list]:
    from duskill_base import distributed

    gpu = probe["backend"] == "gpu"
    per = args.gpus_per_process if gpu else None
    counts = [p for p in args.processes
              if (p * per <= probe["count"] if gpu else args.total_devices % p == 0)]
    skipped = sorted(set(args.processes) - set(counts))
    if skipped:
        why = (f"this machine has {probe['count']} GPUs" if gpu else
               f"they do not divide --total-devices {args.total_devices}")
        print(f"skipping process counts {skipped}: {why}", flush=True)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([_ROOT] + [p for p in [env.get("PYTHONPATH")] if p])
    results = []
    for p in counts:
        devices = p * per if gpu else args.total_devices
        argv = [sys.executable, os.path.abspath(__file__), *sys.argv[1:], "--child", str(devices)]
        out = io.StringIO()
        t0 = time.perf_counter()
        status = distributed.launch(argv, p, out=out, env=env,
                                    cpu_devices=None if gpu else devices // p,
                                    gpus_per_process=per)
        text = "\n".join(ln.split("] ", 1)[-1] for ln in out.getvalue().splitlines())
        results.append(_result(status, text, f"{p}-process", time.perf_counter() - t0))
    return results, skipped


def _result(status: int, text: str, what: str, wall: float) -> dict:
    lines = [ln for ln in text.splitlines() if ln.startswith("RESULT ")]
    if status or not lines:
        raise SystemExit(f"{what} run failed (status {status}):\n{text[-6000:]}")
    rec = json.loads(lines[-1][len("RESULT "):])
    rec["process_s"] = wall
    print(json.dumps(rec), flush=True)
    return rec


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_out_arguments(p, default="out/benchmarks")
    p.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8],
                   help="device counts to measure (those above the machine's are skipped)")
    p.add_argument("--processes", type=int, nargs="+", default=None,
                   help="process counts to measure instead (the processes mode)")
    p.add_argument("--total-devices", type=int, default=4,
                   help="processes mode on a CPU: forced devices of the whole run, split "
                        "evenly (default %(default)s)")
    p.add_argument("--gpus-per-process", type=int, default=1,
                   help="processes mode on GPUs (default %(default)s)")
    p.add_argument("--lanes-per-device", type=int, default=4096)
    p.add_argument("--steps", type=int, default=500, help="env steps per timed call")
    p.add_argument("--chunk", type=int, default=100)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--skip-suite", action="store_true", help="env steps/s only")
    p.add_argument("--suite-domains", nargs="+", default=None)
    p.add_argument("--suite-levels", nargs="+", default=None)
    p.add_argument("--suite-splits", nargs="+", default=None)
    p.add_argument("--suite-train-per-config", type=int, default=None)
    p.add_argument("--suite-fewshot-per-config", type=int, default=None)
    p.add_argument("--suite-max-steps", type=int, default=None)
    p.add_argument("--suite-max-rounds", type=int, default=20)
    p.add_argument("--skip-pretrain", action="store_true", help="no pretraining measurement")
    p.add_argument("--pretrain-seeds", type=int, default=8,
                   help="DuSkill seeds pretrained side by side (default %(default)s)")
    p.add_argument("--pretrain-steps", type=int, default=3000,
                   help="update steps, a multiple of --pretrain-chunk and at least two chunks "
                        "(default %(default)s)")
    p.add_argument("--pretrain-chunk", type=int, default=1000, help="default %(default)s")
    p.add_argument("--pretrain-hidden", type=int, default=None,
                   help="DuSkillConfig.hidden (default: the paper's 128)")
    p.add_argument("--pretrain-batch-size", type=int, default=None,
                   help="DuSkillConfig.batch_size (default: the paper's 128)")
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child is not None:
        return child(args)
    refuse_overwrite(p, args, "scaling.json", "scaling.md")
    counts = args.processes or args.devices
    if (min(counts) < 1 or args.lanes_per_device < 1 or args.steps < 1 or args.repeats < 1
            or args.total_devices < 1 or args.gpus_per_process < 1):
        p.error("--devices / --processes, --total-devices, --gpus-per-process, "
                "--lanes-per-device, --steps and --repeats must be >= 1")
    for name in ("pretrain_seeds", "pretrain_chunk", "pretrain_hidden", "pretrain_batch_size"):
        value = getattr(args, name)
        if value is not None and value < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.pretrain_steps % args.pretrain_chunk or args.pretrain_steps < 2 * args.pretrain_chunk:
        p.error(f"--pretrain-steps {args.pretrain_steps} must be a multiple of --pretrain-chunk "
                f"{args.pretrain_chunk} and at least two chunks (the first compiles)")

    probe = _probe()
    mode = "processes" if args.processes else "devices"
    results, skipped = (_run_processes if args.processes else _run_devices)(args, probe)
    if not results:
        raise SystemExit("nothing to measure on this machine")
    selection = ("CUDA_VISIBLE_DEVICES" if probe["backend"] == "gpu"
                 else "XLA_FLAGS=--xla_force_host_platform_device_count")
    record = dict(mode=mode, device_kind=results[0]["device_kind"], backend=probe["backend"],
                  machine_devices=probe["count"], skipped=skipped,
                  args=vars(args) | {"child": None}, device_selection=selection,
                  launcher=("python -m duskill_base.distributed" if args.processes else None),
                  results=results)
    os.makedirs(args.out, exist_ok=True)
    from duskill_base.files import write_json, write_text

    write_json(os.path.join(args.out, "scaling.json"), record)
    md = _markdown(record)
    write_text(os.path.join(args.out, "scaling.md"), md)
    print(md)


if __name__ == "__main__":
    main()
