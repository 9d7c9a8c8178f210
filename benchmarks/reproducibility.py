"""Are datasets bit-identical for one seed, card and software, and what does it cost?

For each XLA mode (``default``: XLA's defaults; ``deterministic``: with
``--xla_gpu_deterministic_ops=true``, which makes the GPU's scatters and reductions run in
a fixed order), two fresh processes generate the same dataset suite: the first twice in
a row (the second run after compilation, so it is also the suite's time), the second once.
Every array of every dataset is compared bit for bit between the two runs of the first
process ("same process") and between the processes ("fresh process"); where they differ,
the largest absolute difference per field is reported. The cost of the mode is the
after-compilation wall time beside the default's.

  python benchmarks/reproducibility.py --out docs/results         # the full suite (GPU)
  python benchmarks/reproducibility.py --out /tmp/r --domains speed --levels source \\
      --train-per-config 1 --fewshot-per-config 1 --spare-per-config 0   # a CPU try

On a CPU both modes are bit-identical (XLA's CPU programs are deterministic); the flag is
a GPU option, accepted and ignored there.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

MODES = {"default": "", "deterministic": "--xla_gpu_deterministic_ops=true"}


def _suite_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--domains", nargs="+", default=None, help="default: all")
    p.add_argument("--levels", nargs="+", default=None, help="default: all")
    p.add_argument("--train-per-config", type=int, default=None, help="default: the paper's 20")
    p.add_argument("--fewshot-per-config", type=int, default=None, help="default: the paper's 3")
    p.add_argument("--spare-per-config", type=int, default=None, help="default: the suite's")
    p.add_argument("--seed", type=int, default=3, help="default 3")


def _request(args):
    from experts.datasets import SuiteRequest

    fields = dict(seed=args.seed, domains=tuple(args.domains) if args.domains else None,
                  levels=tuple(args.levels) if args.levels else None,
                  train_per_config=args.train_per_config,
                  fewshot_per_config=args.fewshot_per_config,
                  spare_per_config=args.spare_per_config)
    return SuiteRequest(**{k: v for k, v in fields.items() if v is not None})


def child(args) -> None:
    """Generates the suite ``args.runs`` times into ``args.work``/run<i>, printing one JSON
    line of wall times."""
    import time

    import envs
    from duskill_base.xla import enable_compilation_cache
    from experts.datasets import generate_suite

    enable_compilation_cache()  # the second process of a mode compiles nothing again
    env = envs.MultiStageEnv()
    walls = []
    for i in range(args.runs):
        t0 = time.perf_counter()
        generate_suite(os.path.join(args.work, f"run{i}"), _request(args), env=env)
        walls.append(time.perf_counter() - t0)
    import jax

    print(json.dumps(dict(walls=walls, device=jax.devices()[0].device_kind)), flush=True)


def compare(a: str, b: str) -> dict:
    """Per dataset file, the fields whose arrays differ between suites ``a`` and ``b``
    (folders with a manifest.json each) with their largest absolute difference."""
    import numpy as np

    with open(os.path.join(a, "manifest.json")) as f:
        files = [d["file"] for d in json.load(f)["datasets"]]
    diffs = {}
    for rel in files:
        with np.load(os.path.join(a, rel)) as x, np.load(os.path.join(b, rel)) as y:
            for name in x.files:
                u, v = x[name], y[name]
                if u.shape != v.shape or u.tobytes() != v.tobytes():
                    d = (float(np.max(np.abs(u.astype(np.float64) - v.astype(np.float64))))
                         if u.shape == v.shape else "shape")
                    diffs.setdefault(rel, {})[name] = d
    return dict(datasets=len(files), identical=not diffs, differences=diffs)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from report import add_out_arguments, refuse_overwrite  # benchmarks/report.py

    add_out_arguments(p, default=None)
    _suite_args(p)
    p.add_argument("--modes", nargs="+", choices=list(MODES), default=list(MODES))
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--runs", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--work", default="", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        return child(args)
    refuse_overwrite(p, args, "reproducibility.json")
    record = dict(seed=args.seed, modes={})
    with tempfile.TemporaryDirectory(prefix="repro") as work:
        for mode in args.modes:
            env = dict(os.environ)
            env["XLA_FLAGS"] = " ".join(x for x in (env.get("XLA_FLAGS", ""), MODES[mode]) if x)
            out = {}
            for proc, runs in (("p0", 2), ("p1", 1)):
                cmd = [sys.executable, os.path.abspath(__file__), "--child", "--runs", str(runs),
                       "--work", os.path.join(work, mode, proc), "--out", work]
                for name in ("domains", "levels"):
                    if getattr(args, name):
                        cmd += [f"--{name}", *getattr(args, name)]
                for name in ("train_per_config", "fewshot_per_config", "spare_per_config",
                             "seed"):
                    if getattr(args, name) is not None:
                        cmd += [f"--{name.replace('_', '-')}", str(getattr(args, name))]
                res = subprocess.run(cmd, env=env, capture_output=True, text=True)
                if res.returncode:
                    raise SystemExit(f"error: the {mode} child failed:\n{res.stderr[-3000:]}")
                out[proc] = json.loads(res.stdout.strip().splitlines()[-1])
            root = os.path.join(work, mode)
            record["device"] = out["p0"]["device"]
            record["modes"][mode] = dict(
                xla_flags=MODES[mode], first_wall_s=out["p0"]["walls"][0],
                suite_wall_s=out["p0"]["walls"][1], fresh_process_wall_s=out["p1"]["walls"][0],
                same_process=compare(os.path.join(root, "p0", "run0"),
                                     os.path.join(root, "p0", "run1")),
                fresh_process=compare(os.path.join(root, "p0", "run0"),
                                      os.path.join(root, "p1", "run0")))
            m = record["modes"][mode]
            print(f"{mode}: suite {m['suite_wall_s']:.1f} s after compilation "
                  f"({m['first_wall_s']:.1f} s with it); same process identical: "
                  f"{m['same_process']['identical']}, fresh process identical: "
                  f"{m['fresh_process']['identical']}", flush=True)
    from duskill_base.files import write_json

    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "reproducibility.json"), record)


if __name__ == "__main__":
    main()
