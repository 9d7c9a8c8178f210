"""Scaling over devices: expert env steps/s and the full dataset-suite time on 1, 2, 4, 8.

One run measures every device count d in --devices that the machine has (default 1 2 4 8),
each in its own subprocess that sees exactly d devices, so that every measurement uses the
code users run (duskill_base.lanes.map_lanes splitting lanes over *all* local devices):

* GPU: the child gets ``CUDA_VISIBLE_DEVICES=0,..,d-1``;
* CPU: the child gets ``XLA_FLAGS=--xla_force_host_platform_device_count=d`` (the host's
  cores are shared, so CPU numbers only check the code path, not the speed-up).

Per device count:

* **env steps/s** (weak scaling): the matched scripted expert on ``--lanes-per-device x d``
  lanes (mixed domains, omegas and sequences) for ``--steps`` env steps through
  :func:`experts.generate.make_episode_runner`; the best of ``--repeats`` timed calls
  after a compiling one. Env steps are counted from the lanes' final step counters.
* **dataset suite** (strong scaling, fixed work): :func:`experts.datasets.generate_suite`
  on the request given by the flags (default: the paper's whole suite), run twice (seeds
  0 and 1): the first includes compilation, the second is the time after it (it loads
  the compiled programs from a persistent cache that is fresh in each child; tracing and
  loading stay in its time).

Speed-ups are relative to 1 device of the same run. Targets: >= 1.8x on 2 GPUs
and >= 3.5x on 4.

  python benchmarks/scaling.py --out benchmarks/results
  # tiny, on a CPU:
  python benchmarks/scaling.py --out /tmp/scaling --devices 1 2 --lanes-per-device 2 \\
      --steps 20 --repeats 1 --suite-domains speed --suite-levels source \\
      --suite-splits fewshot --suite-fewshot-per-config 1 --suite-max-steps 20 --suite-max-rounds 1

Writes ``scaling.json`` and ``scaling.md`` into --out.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from report import add_out_arguments, refuse_overwrite  # benchmarks/report.py

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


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


def _steps_rate(lanes: int, steps: int, chunk: int, repeats: int) -> dict:
    import jax
    import numpy as np

    import envs
    from experts.generate import CollectorConfig, make_episode_runner

    env = envs.MultiStageEnv()
    run = make_episode_runner(env, CollectorConfig(max_steps=steps, chunk=min(chunk, steps)))
    params = _lanes(lanes)
    keys = jax.random.split(jax.random.PRNGKey(0), lanes)
    t0 = time.perf_counter()
    out = jax.block_until_ready(run(keys, params, params.omega))
    compile_s = time.perf_counter() - t0
    best, env_steps = float("inf"), 0
    for r in range(repeats):
        keys = jax.random.split(jax.random.PRNGKey(r + 1), lanes)
        t0 = time.perf_counter()
        out = jax.block_until_ready(run(keys, params, params.omega))
        wall = time.perf_counter() - t0
        if wall < best:
            best, env_steps = wall, int(np.sum(jax.device_get(out.t)))
    return dict(lanes=lanes, steps=steps, compile_and_first_s=compile_s, best_s=best,
                env_steps=env_steps, env_steps_per_s=env_steps / best)


def _suite_time(args) -> dict:
    import shutil

    from experts.datasets import SuiteRequest, generate_suite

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
        root = tempfile.mkdtemp(prefix="scaling_suite")
        t0 = time.perf_counter()
        try:
            manifest, complete = generate_suite(root, SuiteRequest(seed=seed, **kw),
                                                overwrite=True, log=lambda _: None), True
        except RuntimeError:  # some configuration missed its count (e.g. tiny --suite-max-steps)
            with open(os.path.join(root, "manifest.json")) as f:
                manifest, complete = json.load(f), False
        wall = time.perf_counter() - t0
        rounds = manifest["generator"]["timings"]["rounds"]
        runs.append(dict(seed=seed, wall_s=wall, rounds=len(rounds),
                         device_s=sum(r["wall_s"] for r in rounds),
                         episodes=sum(r["lanes"] for r in rounds),
                         valid_env_steps=sum(r["valid_env_steps"] for r in rounds),
                         datasets=len(manifest["datasets"]), complete=complete))
        shutil.rmtree(root)
    return dict(request=kw, first=runs[0], second=runs[1])


def child(args) -> None:
    """Measures on every device this process sees; prints one JSON line."""
    import jax

    from duskill_base.lanes import lane_mesh

    # A fresh persistent compile cache: each run's first compile is real, and the suite's
    # second run (a new jit of the same program inside generate_suite) reuses it.
    jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="scaling_cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    d = jax.device_count()
    if d != args.child:
        raise SystemExit(f"child expected {args.child} devices, sees {d}")
    rec = dict(devices=d, mesh_devices=int(lane_mesh().devices.size),
               device_kind=jax.devices()[0].device_kind, backend=jax.default_backend())
    rec["steps"] = _steps_rate(args.lanes_per_device * d, args.steps, args.chunk, args.repeats)
    if not args.skip_suite:
        rec["suite"] = _suite_time(args)
    print("RESULT " + json.dumps(rec), flush=True)


def _markdown(record: dict) -> str:
    rows = record["results"]
    base = rows[0] if rows and rows[0]["devices"] == 1 else None
    lines = [f"card: {record['device_kind']} ({record['backend']}); "
             f"{record['args']['lanes_per_device']} lanes per device, "
             f"{record['args']['steps']} env steps; speed-ups relative to 1 device", "",
             "| devices | env steps/s | speed-up | suite after compile (s) | speed-up "
             "| suite incl. compile (s) |", "|---:|---:|---:|---:|---:|---:|"]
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
        lines.append(f"| {r['devices']} | {rate:,.0f} | {su} | {suite} |")
    return "\n".join(lines) + "\n"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_out_arguments(p, default="benchmarks/results")
    p.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8],
                   help="device counts to measure (those above the machine's are skipped)")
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
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child is not None:
        return child(args)
    refuse_overwrite(p, args, "scaling.json", "scaling.md")
    if min(args.devices) < 1 or args.lanes_per_device < 1 or args.steps < 1 or args.repeats < 1:
        p.error("--devices, --lanes-per-device, --steps and --repeats must be >= 1")

    probe = _probe()
    counts = sorted({d for d in args.devices if d <= probe["count"]} if probe["backend"] == "gpu"
                    else set(args.devices))  # a CPU can fake any count
    skipped = sorted(set(args.devices) - set(counts))
    if skipped:
        print(f"skipping device counts {skipped}: this machine has {probe['count']}", flush=True)
    results = []
    child_argv = [a for a in sys.argv[1:]]
    for d in counts:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, os.path.abspath(__file__), *child_argv,
                               "--child", str(d)], env=_child_env(probe["backend"], d),
                              cwd=_ROOT, capture_output=True, text=True)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode or not lines:
            raise SystemExit(f"{d}-device run failed (rc {proc.returncode}):\n"
                             f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
        rec = json.loads(lines[-1][len("RESULT "):])
        rec["process_s"] = time.perf_counter() - t0
        results.append(rec)
        print(json.dumps(rec), flush=True)
    record = dict(device_kind=results[0]["device_kind"], backend=probe["backend"],
                  machine_devices=probe["count"], skipped=skipped, args=vars(args) | {"child": None},
                  device_selection=("CUDA_VISIBLE_DEVICES" if probe["backend"] == "gpu"
                                    else "XLA_FLAGS=--xla_force_host_platform_device_count"),
                  results=results)
    os.makedirs(args.out, exist_ok=True)
    from duskill_base.files import write_json, write_text

    write_json(os.path.join(args.out, "scaling.json"), record)
    md = _markdown(record)
    write_text(os.path.join(args.out, "scaling.md"), md)
    print(md)


if __name__ == "__main__":
    main()
