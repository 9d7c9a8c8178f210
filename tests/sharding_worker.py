"""Subprocess half of tests/test_sharding.py: runs with several forced host devices.

XLA_FLAGS (``--xla_force_host_platform_device_count=N``) must be set before jax is
imported, so the N-device side of the comparison runs here, in its own interpreter:

  XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/sharding_worker.py OUT

writes ``OUT/rollout.npz`` (the expert collector on :func:`lanes`) and ``OUT/checks.json``
(device count, which device ran each lane, and the shard_leading behaviour).
:func:`start` launches it; tests/conftest.py does so as soon as the tests are collected (in
a serial run; under pytest-xdist, when tests/test_sharding.py first needs it).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
from shared_programs import COLLECTOR, LANES

import envs
from duskill_base.lanes import LANE_AXIS, as_fresh, lane_mesh, map_lanes, shard_leading
from experts.generate import make_collector

# tests/test_experts.py's collector and lane count, so that the 1-device side reuses its
# compile (conftest.py's expert_collect).
N_LANES = LANES  # 6, not a multiple of 4: padded to 8, two lanes per device
N_DEVICES = 4
_HERE = os.path.dirname(os.path.abspath(__file__))


def start(out: str) -> subprocess.Popen:
    """Runs this script on ``N_DEVICES`` forced host devices in a subprocess writing into
    ``out`` (created; its stdout and stderr go to ``out/worker.log``). It runs at a lower
    priority (nice 10): it has minutes before its result is read, and so takes the CPU time
    the tests leave idle rather than slowing them."""
    os.makedirs(out, exist_ok=True)
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "")
                        + f" --xla_force_host_platform_device_count={N_DEVICES}").strip()
    root = os.path.dirname(_HERE)
    env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in [env.get("PYTHONPATH")] if p])
    cmd = [sys.executable, os.path.join(_HERE, "sharding_worker.py"), out]
    if shutil.which("nice"):
        cmd = ["nice", "-n", "10"] + cmd
    with open(os.path.join(out, "worker.log"), "w") as log:
        return subprocess.Popen(cmd, cwd=root, env=env, stdout=log, stderr=subprocess.STDOUT)


def lanes(n: int = N_LANES):
    """n lanes over the three domains and several omegas: (keys (n, 2), EnvParams)."""
    doms = ["speed", "energy", "wind"]
    params = envs.stack_params([
        envs.make_params("drawer-puck-button-door", doms[i % 3], float((2 * i + 2) % 9))
        for i in range(n)])
    return jax.random.split(jax.random.PRNGKey(11), n), params


def main(out: str) -> None:
    os.makedirs(out, exist_ok=True)
    keys, params = lanes()
    collect = make_collector(envs.MultiStageEnv(), COLLECTOR)
    roll = jax.device_get(collect(keys, params, params.omega))
    np.savez(os.path.join(out, "rollout.npz"),
             **{f.name: np.asarray(getattr(roll, f.name)) for f in roll.__dataclass_fields__.values()})

    # Which device ran each lane (inside jit, as the collector calls it).
    where = jax.jit(lambda x: map_lanes(lambda _: jax.lax.axis_index(LANE_AXIS), (x,)))
    lane_device = np.asarray(where(jnp.arange(N_LANES))).tolist()
    # lanes_per_call batches per device, with padding: 10 lanes -> 12, 3 per device.
    sq = jax.jit(lambda x: map_lanes(lambda v: v * v, (x,), lanes_per_call=2))
    squares = np.asarray(sq(jnp.arange(10.0))).tolist()

    try:
        shard_leading(jnp.zeros((3, 5)))
        leading_error = ""
    except ValueError as e:
        leading_error = str(e)
    seeds = shard_leading({"w": jnp.arange(8.0).reshape(4, 2)})
    step = jax.jit(jax.vmap(lambda p: {"w": p["w"] * 2.0 + 1.0}))(seeds)
    checks = dict(
        device_count=jax.device_count(),
        mesh_size=int(lane_mesh().devices.size),
        lane_device=lane_device,
        squares=squares,
        leading_error=leading_error,
        leading_devices=len(seeds["w"].sharding.device_set),
        vmapped_devices=len(step["w"].sharding.device_set),
        vmapped=np.asarray(step["w"]).tolist(),
        fresh_keeps_sharded=as_fresh(seeds)["w"] is seeds["w"],
    )
    with open(os.path.join(out, "checks.json"), "w") as f:
        json.dump(checks, f)


if __name__ == "__main__":
    main(sys.argv[1])
