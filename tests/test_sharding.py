"""Lanes over several devices (duskill_base/lanes.py, as experts.generate uses them) on a CPU.

The 4-device side runs in a subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=4
(tests/sharding_worker.py), started by tests/conftest.py as soon as the tests are collected, so
that it compiles while this process runs the other test files (in a serial run; under
pytest-xdist, when this file's first test needs it, while the other worker runs other files);
this file computes the 1-device side of the same lanes with the collector program
tests/test_experts.py compiled.
"""

import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh

from duskill_base.lanes import (
    LANE_AXIS,
    as_fresh,
    lane_mesh,
    map_lanes,
    map_local,
    pad_lanes,
    process_lanes,
    replicate,
    shard_leading,
)

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, _HERE)
import sharding_worker as worker  # noqa: E402

# Discrete outputs must match exactly. Floats: XLA compiles the 4-partition program with
# other fusions than the 1-device one, which moves float32 results by ~1e-7 at reset;
# contacts amplify that to ~2e-3 in an observation over 150 steps (measured). On one
# device the lanes are bit-identical to a lax.map over them (test_one_device_...).
ATOL = {"observations": 1e-2, "actions": 1e-3, "rewards": 1e-3}


@pytest.fixture(scope="module")
def one_device_rollout(expert_collect):
    """The same lanes on this process's single device, in one call of the shared collector
    (conftest.py's expert_collect: tests/test_experts.py's program, 6 lanes)."""
    assert jax.device_count() == 1
    keys, params = worker.lanes()
    return jax.device_get(expert_collect(keys, params, params.omega))


@pytest.fixture(scope="module")
def four_device_results(four_device_worker):
    proc, out = four_device_worker
    proc.wait(timeout=900)
    with open(os.path.join(out, "worker.log")) as f:
        log = f.read()
    assert proc.returncode == 0, f"worker failed:\n{log[-6000:]}"
    with open(os.path.join(out, "checks.json")) as f:
        checks = json.load(f)
    return dict(np.load(os.path.join(out, "rollout.npz"))), checks


def test_four_devices_give_the_one_device_rollouts(one_device_rollout, four_device_results):
    roll4, checks = four_device_results
    assert checks["device_count"] == 4 and checks["mesh_size"] == 4
    one = one_device_rollout
    for name in ("valid", "stage", "subtask", "omega", "lengths", "stages_completed", "nonfinite"):
        np.testing.assert_array_equal(roll4[name], np.asarray(getattr(one, name)), err_msg=name)
    for name, atol in ATOL.items():
        np.testing.assert_allclose(roll4[name], np.asarray(getattr(one, name)), rtol=0,
                                   atol=atol, err_msg=name)
    # Lane i of 4 devices is lane i of 1 device and no other (lanes differ by >> ATOL).
    gap = np.abs(roll4["observations"][:, None] - one.observations[None]).max(axis=(2, 3))
    np.testing.assert_array_equal(np.argmin(gap, axis=1), np.arange(worker.N_LANES))
    assert np.all(gap[~np.eye(worker.N_LANES, dtype=bool)] > ATOL["observations"]), gap
    # The horizon covers stage changes: most lanes finished their first stage (the drawer).
    assert np.sum(one.stage[:, -1] >= 1) >= 3, one.stage[:, -1]


def test_lanes_not_dividing_are_padded_and_trimmed(four_device_results):
    roll4, checks = four_device_results
    # 6 lanes on 4 devices: padded to 8 with copies of the last lane, two per device in
    # order, and the result trimmed back to 6.
    assert roll4["lengths"].shape == (worker.N_LANES,)
    assert roll4["observations"].shape[0] == worker.N_LANES
    assert checks["lane_device"] == [0, 0, 1, 1, 2, 2]
    assert checks["squares"] == [float(i * i) for i in range(10)]


def test_shard_leading_spreads_seeds_or_refuses(four_device_results):
    _, checks = four_device_results
    assert "leading axis 3 does not divide by 4 devices" in checks["leading_error"]
    assert checks["leading_devices"] == 4 and checks["vmapped_devices"] == 4
    np.testing.assert_array_equal(checks["vmapped"], np.arange(8.0).reshape(4, 2) * 2 + 1)
    assert checks["fresh_keeps_sharded"]  # as_fresh leaves arrays over several devices alone


def test_one_device_map_lanes_is_a_lax_map():
    """With one device, map_lanes is bit-identical to a lax.map over all lanes."""
    def one(x, y):
        return {"a": jnp.sin(x) * jnp.exp(y[0]) + y[1:].sum(), "b": jnp.cumsum(y) * x}

    xs = (jnp.linspace(0.0, 3.0, 5), jnp.arange(15.0).reshape(5, 3) / 7.0)
    for batch in (None, 2):
        got = jax.jit(lambda a: map_lanes(one, a, batch))(xs)
        ref = jax.jit(lambda a: jax.lax.map(lambda x: one(*x), a, batch_size=batch or 1))(xs)
        for g, r in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
            np.testing.assert_array_equal(g, r)


def test_one_lane_runs_unbatched():
    """A batch of one lane calls the function on the lane itself, not under a vmap (which
    would batch every primitive while tracing), and gives the vmapped result, zero-size
    leaves included, with the lane axis in front."""
    def one(x, y):
        return {"a": jnp.sin(x) * y.sum(), "empty": jnp.zeros((0, 3)) + x}

    xs = (jnp.array([0.7]), jnp.arange(3.0).reshape(1, 3))
    jaxpr = str(jax.make_jaxpr(lambda a: map_local(one, a))(xs))
    assert "f32[] = sin" in jaxpr and "f32[1] = sin" not in jaxpr  # the sine of one scalar
    got, ref = map_local(one, xs), jax.vmap(one)(*xs)
    for g, r in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        assert g.shape == r.shape
        np.testing.assert_array_equal(g, r)


def test_pad_lanes_copies_the_last_lane():
    tree = {"k": np.arange(10).reshape(5, 2), "v": np.arange(5.0)}
    padded, n = pad_lanes(tree, 4)
    assert n == 5
    np.testing.assert_array_equal(padded["v"], [0, 1, 2, 3, 4, 4, 4, 4])
    np.testing.assert_array_equal(padded["k"][5:], [[8, 9]] * 3)
    same, n = pad_lanes(tree, 5)
    assert n == 5 and same is tree


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="empty list"):
        lane_mesh([])
    dev = jax.devices()[0]
    with pytest.raises(ValueError, match="device twice"):
        lane_mesh([dev, dev])
    with pytest.raises(ValueError, match="same leading"):
        pad_lanes((np.zeros(3), np.zeros(4)), 2)
    with pytest.raises(ValueError, match="0 lanes"):
        pad_lanes((np.zeros((0, 2)),), 2)
    with pytest.raises(ValueError, match="multiple must be >= 1, got 0"):
        pad_lanes((np.zeros(3),), 0)
    with pytest.raises(ValueError, match="lanes_per_call must be >= 1 or None, got 0"):
        map_lanes(lambda x: x, (jnp.zeros(3),), 0)
    with pytest.raises(ValueError, match="single axis 'lanes'"):
        map_lanes(lambda x: x, (jnp.zeros(3),), mesh=Mesh(np.array([dev]), ("seeds",)))


def test_single_device_helpers():
    mesh = lane_mesh()
    assert mesh.axis_names == (LANE_AXIS,) and mesh.devices.size == jax.local_device_count()
    assert list(mesh.devices.flat) == jax.devices()  # every process's, in a run of several
    placed = shard_leading({"w": jnp.ones((3, 2))}, mesh)
    assert placed["w"].sharding.spec[0] == LANE_AXIS
    assert replicate(jnp.ones(2), mesh).sharding.is_fully_replicated
    # as_fresh: committed arrays on one device (as orbax restores them) become uncommitted,
    # as a run's own arrays are; the values and everything else are kept
    committed = jax.device_put(jnp.arange(3.0), jax.devices()[0])
    fresh = as_fresh({"a": committed, "b": jnp.ones(2), "n": np.zeros(1)})
    assert committed.committed and not fresh["a"].committed
    np.testing.assert_array_equal(fresh["a"], [0.0, 1.0, 2.0])
    assert fresh["a"].dtype == committed.dtype and isinstance(fresh["n"], np.ndarray)


def test_process_lanes_splits_contiguously():
    assert process_lanes(7) == slice(0, 7)  # one process
    blocks = [process_lanes(10, i, 3) for i in range(3)]
    assert blocks == [slice(0, 4), slice(4, 7), slice(7, 10)]
    assert process_lanes(2, 3, 4) == slice(2, 2)  # more processes than lanes: empty block
    with pytest.raises(ValueError, match="process_index 3 not in"):
        process_lanes(10, 3, 3)
    with pytest.raises(ValueError, match="n must be >= 0"):
        process_lanes(-1, 0, 1)
