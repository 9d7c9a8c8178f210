"""CPU tests of the scripted expert and on-device generation (short horizons)."""

import json
import os

import jax
import numpy as np
import pytest

import envs
from experts import dataset_format as fmt
from experts.datasets import SuiteRequest, check_output_root, generate_suite, plan
from experts.generate import CollectorConfig, make_collector
from experts import suite

HORIZON = 150
COLLECTOR = CollectorConfig(max_steps=HORIZON, chunk=50)


@pytest.fixture(scope="module")
def env():
    return envs.MultiStageEnv()


@pytest.fixture(scope="module")
def collect(env):
    return make_collector(env, COLLECTOR)


def _params(domains, omega=8.0, sequence="drawer-puck-button-door"):
    return envs.stack_params([envs.make_params(sequence, d, omega) for d in domains])


def test_expert_completes_a_stage_in_each_domain(collect):
    """The drawer is closest to the start: the matched expert closes it in every domain."""
    params = _params(envs.DOMAINS)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    out = jax.device_get(collect(keys, params, params.omega))
    # Stage 0 ended within the horizon and the expert moved on to the puck.
    assert np.all(out.stage[:, -1] >= 1), out.stage[:, -1]
    assert np.all(out.valid.all(axis=1))  # no lane ended early (three stages to go)
    # The reward of a completed stage includes its +1.
    assert np.all(out.rewards.max(axis=1) > 0.9)
    assert out.observations.shape == (3, HORIZON + 1, envs.OBS_SIZE)
    np.testing.assert_array_equal(out.subtask[:, 0], [1, 1, 1])  # drawer first


def test_generation_is_deterministic_per_seed(collect):
    params = _params(["wind", "energy", "speed"], omega=6.0)
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    a = jax.device_get(collect(keys, params, params.omega))
    b = jax.device_get(collect(keys, params, params.omega))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    c = jax.device_get(collect(jax.random.split(jax.random.PRNGKey(8), 3), params, params.omega))
    assert not np.array_equal(a.observations, c.observations)


def test_plan_covers_the_appendix():
    jobs = plan(SuiteRequest())
    assert len(jobs) == 3 * (4 + 3 + 3 + 9 + 9)  # per domain: 4 train sets, 24 few-shot sets
    train = [j for j in jobs if j.split == "train" and j.domain == "speed"]
    assert [len(j.configs) for j in train] == [6, 6, 12, 12]
    assert all(j.per_config == 20 for j in train)
    few = [j for j in jobs if j.split == "fewshot"]
    assert all(j.per_config == 3 and len(j.configs) == 1 for j in few)
    assert jobs[0].file == "speed/source/train.npz"
    assert suite.configs("level2", "train")[9].omega == (0.0, 4.0, 4.0, 2.0)


def test_bad_requests_raise(tmp_path):
    with pytest.raises(ValueError, match="unknown domain 'gravity'"):
        SuiteRequest(domains=("gravity",))
    with pytest.raises(ValueError, match="unknown level 'level9'"):
        SuiteRequest(levels=("level9",))
    with pytest.raises(ValueError, match="per-config"):
        SuiteRequest(train_per_config=0)
    (tmp_path / "x").write_text("keep")
    with pytest.raises(FileExistsError, match="not empty"):
        check_output_root(str(tmp_path), overwrite=False)


def test_failed_configs_are_retried_then_reported(tmp_path, env):
    """Episodes capped below what four stages need all fail: the generator replaces them
    round after round (round 1 with a spare per configuration, then one fixed width of
    the missing episodes cycled), then reports the configuration; nothing half-made is
    written."""
    req = SuiteRequest(domains=("speed",), levels=("source",), splits=("fewshot",),
                       fewshot_per_config=1, max_rounds=2, max_steps=HORIZON,
                       spare_per_config=1, replacement_lanes=64)
    with pytest.raises(RuntimeError, match="did not reach their counts"):
        generate_suite(str(tmp_path), req, env=env, collector_config=COLLECTOR,
                       log=lambda m: None)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["datasets"] == []
    assert len(manifest["generator"]["incomplete"]) == 3
    rounds = manifest["generator"]["timings"]["rounds"]
    assert [r["lanes"] for r in rounds] == [6, 6]  # 3 configs x (1 + 1 spare); width 6
    assert [r["failed"] for r in rounds] == [6, 6]
    assert all("0/1 after 4 episodes" in m for m in manifest["generator"]["incomplete"])
    assert not os.path.exists(tmp_path / fmt.dataset_path("speed", "source", "fewshot",
                                                          suite.configs("source", "fewshot")[0]))


def test_episode_runner_agrees_with_collector(env, collect):
    from experts.generate import make_episode_runner

    run = make_episode_runner(env, COLLECTOR)
    params = _params(envs.DOMAINS)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    task = jax.device_get(run(keys, params, params.omega))
    out = jax.device_get(collect(keys, params, params.omega))
    np.testing.assert_array_equal(task.completed.sum(-1), out.stages_completed)
    np.testing.assert_array_equal(task.t, out.lengths)


def _synthetic_rollout(lengths, t=12, seed=0):
    """A device Rollout with the given episode lengths and random per-step values."""
    from experts.generate import Rollout

    rng = np.random.default_rng(seed)
    b = len(lengths)
    lengths = np.asarray(lengths, np.int32)
    valid = np.arange(t)[None] < lengths[:, None]
    return Rollout(
        observations=rng.normal(size=(b, t + 1, envs.OBS_SIZE)).astype(np.float32),
        actions=rng.normal(size=(b, t, 4)).astype(np.float32),
        rewards=rng.normal(size=(b, t)).astype(np.float32), valid=valid,
        stage=rng.integers(0, 4, (b, t)).astype(np.int8),
        subtask=rng.integers(0, 4, (b, t)).astype(np.int8),
        omega=rng.normal(size=(b, t)).astype(np.float32), lengths=lengths,
        stages_completed=rng.integers(0, 5, b).astype(np.int8), nonfinite=np.zeros(b, bool))


def test_fetch_rollout_keeps_exactly_each_lanes_steps():
    """The packed copy to the host holds lane k's steps 0..len-1 (observations 0..len),
    including an empty episode, the full horizon and a lane count the pieces do not divide."""
    from experts.generate import fetch_rollout

    lengths = [5, 0, 12, 3, 12, 1, 7]
    dev = _synthetic_rollout(lengths)
    host = fetch_rollout(jax.device_put(dev))
    assert host.observations.shape == (sum(lengths) + len(lengths), envs.OBS_SIZE)
    for k, n in enumerate(lengths):
        lane = host.lane(k)
        np.testing.assert_array_equal(lane["observations"], dev.observations[k, :n + 1])
        for name in ("actions", "rewards", "stage", "subtask", "omega"):
            np.testing.assert_array_equal(lane[name], getattr(dev, name)[k, :n], err_msg=name)
    np.testing.assert_array_equal(host.stages_completed, dev.stages_completed)


def test_kept_lanes_stack_into_padded_trajectories():
    """_trajectories pads each lane's own steps to the set's longest episode with the
    format's pad values; the result validates and matches the device record on valid steps."""
    from experts.datasets import _trajectories
    from experts.generate import fetch_rollout

    lengths = [4, 9, 6]
    dev = _synthetic_rollout(lengths, seed=1)
    # What validate() asks of a real record: sequence 0-1-2-3, stages that never go back,
    # omega = config_omega[stage] (all 0 here).
    stage = np.where(dev.valid, np.sort(dev.stage, axis=1), fmt.ALL_DONE).astype(np.int8)
    dev = dev.replace(stage=stage, subtask=np.where(dev.valid, stage, -1).astype(np.int8),
                      omega=np.zeros_like(dev.omega), stages_completed=np.full(3, 4, np.int8))
    host = fetch_rollout(dev)
    rows = [dict(**host.lane(k), lengths=host.lengths[k], sequence=[0, 1, 2, 3],
                 config_omega=[0.0] * 4, seed=k, stages_completed=4) for k in range(3)]
    traj = _trajectories(rows, domain_id=0).validate()
    assert traj.max_steps == 9
    np.testing.assert_array_equal(traj.valid, dev.valid[:, :9])
    for name, pad in fmt.PAD_VALUES.items():
        got, want = getattr(traj, name), np.asarray(getattr(dev, name))
        mask = traj.valid if name != "observations" else np.arange(10)[None] <= traj.lengths[:, None]
        np.testing.assert_array_equal(got[mask], want[:, :got.shape[1]][mask], err_msg=name)
        assert np.all(got[~mask] == pad), name
