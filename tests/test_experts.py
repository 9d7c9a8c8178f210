"""CPU tests of the scripted expert and on-device generation (short horizons).

Every lockstep collection runs one compiled program, conftest.py's ``expert_collect``
(150 steps, 6 lanes, shared with tests/test_sharding.py and with generate_suite's rounds):
a call on fewer lanes is padded to 6 (:func:`_lockstep`; a lane's episode does not depend
on the other lanes), and the queue schedule's 8-step episodes are checked against the
first 8 steps of the same lanes' 150-step episodes (the cap only ends an episode).
"""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest
from shared_programs import COLLECTOR, LANES

import envs
from duskill_base.lanes import pad_lanes
from experts import dataset_format as fmt
from experts import datasets
from experts import manifest as mf
from experts import suite
from experts.datasets import (
    EPISODE_KEYS,
    SuiteRequest,
    _collect_round,
    _queue_plan,
    _trajectories,
    cached_collector,
    check_output_root,
    dataset_code,
    episode_keys,
    generate_suite,
    plan,
    resolve_schedule,
)
from experts.generate import CollectorConfig, Rollout, fetch_rollout, make_collector

HORIZON = COLLECTOR.max_steps  # 150


@pytest.fixture(scope="module")
def env(mjx_env):
    return mjx_env  # the env of conftest.py's shared collector


@pytest.fixture(scope="module")
def collect(expert_collect):
    return expert_collect  # 150 steps, compiled for LANES = 6 lanes (conftest.py)


def _params(domains, omega=8.0, sequence="drawer-puck-button-door"):
    return envs.stack_params([envs.make_params(sequence, d, omega) for d in domains])


def _lockstep(collect):
    """``collect`` (the shared program) on n <= LANES lanes: padded to LANES with copies of
    the last lane, so that no program of another lane count is compiled, then trimmed."""
    def run(keys, params, expert_omega, slots=None):
        assert slots is None, f"a queue round (slots={slots}) was planned"
        (k, p, o), n = pad_lanes((keys, params, expert_omega), LANES)
        return jax.tree.map(lambda x: x[:n], collect(k, p, o))

    return run


@pytest.fixture(scope="module")
def expert_rollout(collect):
    """(keys, params, rollout) of each domain twice (omega 8, drawer first, LANES lanes),
    shared by the stage test, the determinism test and the episode runner's comparison."""
    params = _params(envs.DOMAINS * (LANES // len(envs.DOMAINS)))
    keys = jax.random.split(jax.random.PRNGKey(0), LANES)
    return keys, params, jax.device_get(collect(keys, params, params.omega))


def test_expert_completes_a_stage_in_each_domain(expert_rollout):
    """The drawer is closest to the start: the matched expert closes it in every domain."""
    _, _, out = expert_rollout
    # Stage 0 ended within the horizon and the expert moved on to the puck.
    assert np.all(out.stage[:, -1] >= 1), out.stage[:, -1]
    assert np.all(out.valid.all(axis=1))  # no lane ended early (three stages to go)
    # The reward of a completed stage includes its +1.
    assert np.all(out.rewards.max(axis=1) > 0.9)
    assert out.observations.shape == (LANES, HORIZON + 1, envs.OBS_SIZE)
    np.testing.assert_array_equal(out.subtask[:, 0], [1] * LANES)  # drawer first


def test_generation_is_deterministic_per_seed(collect, expert_rollout):
    """The same (key, task) gives the same episode, wherever the lane is in the batch; another
    key gives another episode (lanes 3..5 have lanes 0..2's tasks and other keys)."""
    keys, params, a = expert_rollout
    rev = lambda x: x[::-1]  # noqa: E731
    b = jax.device_get(collect(rev(keys), jax.tree.map(rev, params), rev(params.omega)))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, rev(y))
    assert not np.array_equal(a.observations[:3], a.observations[3:])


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
    with pytest.raises(ValueError, match="unknown schedule 'fifo'"):
        SuiteRequest(schedule="fifo")
    assert SuiteRequest().schedule == "auto"
    assert [resolve_schedule(s) for s in ("auto", "lockstep", "queue")] == (
        ["lockstep" if jax.default_backend() == "cpu" else "queue", "lockstep", "queue"])
    (tmp_path / "x").write_text("keep")
    with pytest.raises(FileExistsError, match="not empty"):
        check_output_root(str(tmp_path), overwrite=False)


def test_failed_configs_are_retried_then_reported(tmp_path, env, collect):
    """Episodes capped below what four stages need all fail: the generator replaces them
    round after round (round 1 with a spare per configuration, then one fixed width of
    the missing episodes cycled), then reports the configuration; nothing half-made is
    written. (Its rounds of 6 lanes run the shared collector: the same env and config.)"""
    req = SuiteRequest(domains=("speed",), levels=("source",), splits=("fewshot",),
                       fewshot_per_config=1, max_rounds=2, max_steps=HORIZON,
                       spare_per_config=1, replacement_lanes=64)
    assert cached_collector(env, COLLECTOR) is collect
    with pytest.raises(RuntimeError, match="did not reach their counts"):
        generate_suite(str(tmp_path), req, env=env, collector_config=COLLECTOR,
                       log=lambda m: None)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["datasets"] == []
    assert len(manifest["generator"]["incomplete"]) == 3
    rounds = manifest["generator"]["timings"]["rounds"]
    assert [r["lanes"] for r in rounds] == [6, 6]  # 3 configs x (1 + 1 spare); width 6
    assert manifest["generator"]["schedule"] == "lockstep"  # "auto", the default, on a CPU
    assert [r["failed"] for r in rounds] == [6, 6]
    assert all("0/1 after 4 episodes" in m for m in manifest["generator"]["incomplete"])
    assert not os.path.exists(tmp_path / mf.dataset_path("speed", "source", "fewshot",
                                                         suite.configs("source", "fewshot")[0]))
    assert os.listdir(tmp_path) == ["manifest.json"]  # the staging folder is gone


# ---- episode keys and overwrites, on the shared collector ------------------------------
#
# Episodes capped at 150 steps never complete four stages, so these tests count every
# episode as a success (``_all_succeed``): the suites below are of real episodes, 6 lanes
# a round, run by the shared program.

FEWSHOT_SUITE = SuiteRequest(domains=("speed",), levels=("source",), splits=("fewshot",),
                             fewshot_per_config=1, spare_per_config=1, max_rounds=1,
                             max_steps=HORIZON)
"""3 few-shot sets of 1 trajectory: one round of 3 x (1 + 1 spare) = 6 lanes."""
TRAIN_SUITE = SuiteRequest(domains=("speed",), levels=("source",), splits=("train",),
                           train_per_config=1, spare_per_config=0, max_rounds=1,
                           max_steps=HORIZON)
"""1 train set of 6 configurations x 1 trajectory: one round of 6 lanes."""


@pytest.fixture
def all_succeed(monkeypatch, collect):
    """generate_suite's collector made the shared one with every episode completed;
    returns the list of the keys of each round."""
    rounds = []

    def run(keys, params, expert_omega, slots=None):
        rounds.append(np.asarray(keys))
        out = collect(keys, params, expert_omega, slots=slots)
        return out.replace(stages_completed=jax.numpy.full_like(out.stages_completed, 4))

    monkeypatch.setattr(datasets, "cached_collector", lambda env, cfg: run)
    return rounds


def _suite(root, env, request, overwrite=False):
    return generate_suite(str(root), request, env=env, collector_config=COLLECTOR,
                          overwrite=overwrite, log=lambda m: None)


def test_dataset_codes_are_unique_and_keys_reproducible():
    files = [job.file for job in plan(SuiteRequest())]
    assert len({dataset_code(f) for f in files}) == len(files) == 84
    k = np.asarray(episode_keys(3, files[:2] * 2, [0, 0, 1, 1]))
    assert len({tuple(r) for r in k}) == 4
    np.testing.assert_array_equal(k[2], episode_keys(3, [files[0]], [1])[0])
    # The seeds 2**25 apart that shared every episode under per-episode seeds
    # seed * 10**7 + i (mod 2**32) now share none.
    assert (3 * 10**7) % 2**32 == ((3 + 2**25) * 10**7) % 2**32
    other = np.asarray(episode_keys(3 + 2**25, files[:2] * 2, [0, 0, 1, 1]))
    assert not {tuple(r) for r in k} & {tuple(r) for r in other}
    with pytest.raises(ValueError, match="one episode number"):
        episode_keys(3, files[:1], [2**32])


def test_seeds_never_alias_and_a_seed_repeats(tmp_path, env, all_succeed):
    """Seeds 3 and 3 + 2**25 give other first episodes; seed 3 twice gives the same
    files, seeds and keys; each trajectory's key is episode_keys of its file and number."""
    runs = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 3 + 2**25)):
        manifest = _suite(tmp_path / name, env, dataclasses.replace(FEWSHOT_SUITE, seed=seed))
        runs[name] = manifest
    a, b, c = (runs[n]["datasets"] for n in "abc")
    assert [d["file"] for d in a] == [job.file for job in plan(FEWSHOT_SUITE)]
    assert runs["a"]["generator"]["episode_keys"] == EPISODE_KEYS
    assert [d["sha256"] for d in a] == [d["sha256"] for d in b]
    assert [d["seeds"] for d in a] == [d["seeds"] for d in b] == [[0]] * 3
    for da, dc in zip(a, c):
        ta = mf.load_dataset(tmp_path / "a", "speed", "source", "fewshot",
                             mf.config_from_json(da["configs"][0]))
        tc = mf.load_dataset(tmp_path / "c", "speed", "source", "fewshot",
                             mf.config_from_json(dc["configs"][0]))
        assert not np.array_equal(ta.actions, tc.actions)
        assert not np.array_equal(ta.observations[:, 1:], tc.observations[:, 1:])
    # Round 1 runs each config's episode 0 and its spare (episode 1), config by config.
    keys_a, keys_b, keys_c = all_succeed
    np.testing.assert_array_equal(keys_a, keys_b)
    files = [d["file"] for d in a for _ in range(2)]
    np.testing.assert_array_equal(keys_a, episode_keys(3, files, [0, 1] * 3))
    np.testing.assert_array_equal(keys_c, episode_keys(3 + 2**25, files, [0, 1] * 3))


def test_overwrite_keeps_every_dataset_loadable(tmp_path, env, all_succeed):
    """A folder of 2 datasets (and a file of the user's), overwritten with 1 other: the
    manifest lists all 3, each loads, the 2 unchanged; the new one is what was asked."""
    from dataset_helpers import make_traj, write_set

    cfg_w, cfg_f = suite.configs("source", "train")[0], suite.configs("level1", "fewshot")[0]
    old = [write_set(tmp_path, "wind", "source", "train", [cfg_w],
                     make_traj([7, 5], cfg_w, domain=2)),
           write_set(tmp_path, "energy", "level1", "fewshot", [cfg_f],
                     make_traj([4], cfg_f, domain=1))]
    mf.write_manifest(tmp_path, mf.new_manifest({"tool": "test"}, old))
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        _suite(tmp_path, env, TRAIN_SUITE)
    manifest = _suite(tmp_path, env, TRAIN_SUITE, overwrite=True)
    assert manifest["datasets"] == mf.read_manifest(tmp_path)["datasets"]
    files = [d["file"] for d in manifest["datasets"]]
    assert files == [old[0]["file"], old[1]["file"], "speed/source/train.npz"]
    assert manifest["datasets"][:2] == old
    assert manifest["generator"]["previous"]["files"] == files[:2]
    assert manifest["generator"]["previous"]["generator"] == {"tool": "test"}
    new = mf.load_dataset(tmp_path, "speed", "source", "train")
    assert new.num_trajectories == 6 and list(new.seeds) == list(range(6))
    assert mf.load_dataset(tmp_path, "wind", "source", "train").num_trajectories == 2
    assert mf.load_dataset(tmp_path, "energy", "level1", "fewshot",
                           cfg_f.name).num_trajectories == 1
    assert (tmp_path / "notes.txt").read_text() == "mine"
    assert sorted(os.listdir(tmp_path)) == ["energy", "manifest.json", "notes.txt", "speed",
                                            "wind"]


def test_overwrite_refuses_datasets_it_cannot_keep(tmp_path):
    """Datasets of another env version stay out of a new manifest: refused before any
    work unless the request replaces them all."""
    from dataset_helpers import make_traj, write_set

    cfg = suite.configs("source", "train")[0]
    entry = write_set(tmp_path, "wind", "source", "train", [cfg], make_traj([3], cfg, domain=2))
    manifest = mf.new_manifest({"tool": "test"}, [entry])
    manifest["env_version"] = "multistage-v0"
    mf.write_manifest(tmp_path, manifest)
    with pytest.raises(FileExistsError, match="env_version 'multistage-v0'"):
        check_output_root(str(tmp_path), True, TRAIN_SUITE)
    wind = dataclasses.replace(TRAIN_SUITE, domains=("wind",))
    assert check_output_root(str(tmp_path), True, wind) is None


def test_episode_runner_agrees_with_collector(env, expert_rollout):
    from experts.generate import make_episode_runner

    run = make_episode_runner(env, COLLECTOR)
    keys, params, out = expert_rollout  # the collector's episodes of these lanes
    task = jax.device_get(run(keys, params, params.omega))
    np.testing.assert_array_equal(task.completed.sum(-1), out.stages_completed)
    np.testing.assert_array_equal(task.t, out.lengths)


def _synthetic_rollout(lengths, t=12, seed=0):
    """A device Rollout with the given episode lengths and random per-step values."""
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
        obs_rows = np.arange(10)[None] <= traj.lengths[:, None]
        mask = traj.valid if name != "observations" else obs_rows
        np.testing.assert_array_equal(got[mask], want[:, :got.shape[1]][mask], err_msg=name)
        assert np.all(got[~mask] == pad), name


QUEUE_CAP = 8


@pytest.fixture(scope="module")
def short_collect(env):
    """8-step episodes, run only through the queue schedule: on a CPU a vmapped MJX step
    of 2 lanes takes ~0.2 s, and the queue compiles a program of its own. The lockstep
    reference is the shared 150-step collector's record of the same lanes, cut at the cap
    (so no 8-step lockstep program is compiled)."""
    return make_collector(env, CollectorConfig(max_steps=QUEUE_CAP, chunk=QUEUE_CAP,
                                               refill_chunk=3))


def test_slot_queue_matches_lockstep(collect, short_collect):
    """The queue schedule (2 slots for 3 lanes: one slot runs two episodes back to back,
    the other goes idle) records what the lockstep collector records up to its cap, with a
    cap (8 steps) that is not a multiple of the refill chunk (3)."""
    params = _params(["speed", "wind", "energy"], omega=6.0)
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    lock = jax.device_get(_lockstep(collect)(keys, params, params.omega))  # 150 steps
    queue = jax.device_get(short_collect(keys, params, params.omega, slots=2))
    cap = QUEUE_CAP
    lengths = np.minimum(lock.lengths, cap)
    np.testing.assert_array_equal(queue.lengths, lengths)
    np.testing.assert_array_equal(queue.valid, lock.valid[:, :cap])
    # The count at the cap: every lane is still in its first stage there (stage[:, cap] is
    # the stage after cap steps), so none completed.
    np.testing.assert_array_equal(lock.stage[:, cap], 0)
    np.testing.assert_array_equal(queue.stages_completed, 0)
    for name in ("observations", "actions", "rewards", "stage", "subtask", "omega"):
        q, l = getattr(queue, name), getattr(lock, name)
        l = l[:, :q.shape[1]]
        assert q.shape[1] == cap + (name == "observations"), (name, q.shape)
        obs_rows = np.arange(cap + 1)[None] <= lengths[:, None]
        mask = lock.valid[:, :cap] if name != "observations" else obs_rows
        # Batched (vmap) against per-lane float arithmetic: equal up to rounding.
        np.testing.assert_allclose(q[mask], l[mask], rtol=1e-5, atol=1e-5, err_msg=name)
    with pytest.raises(ValueError, match="slots must be >= 1"):
        short_collect(keys, params, params.omega, slots=0)


def test_queue_plan_starts_the_longest_first(env):
    """Omega-0 speed lanes (the longest budgets: cap 0.10 m/s) come first, then omega 4
    (0.24 m/s), wind (0.30 m/s at every omega), omega-8 speed (0.60 m/s); with two
    devices each contiguous block gets every other lane of that order, and the slot count
    covers the block's estimated work at the pace of its longest episode."""
    domain = np.array([2, 0, 0, 2, 0, 0])  # wind, speed, ...
    omega = np.array([[4.0] * 4, [8.0] * 4, [0.0] * 4, [0.0] * 4, [4.0] * 4, [0.0] * 4],
                     np.float32)
    order, slots = _queue_plan(env, domain, omega, slack=1.0, n_dev=1)
    assert list(order) == [2, 5, 4, 0, 3, 1]  # stable among equal estimates
    assert 1 <= slots <= 6
    order2, slots2 = _queue_plan(env, domain, omega, slack=1.0, n_dev=2)
    np.testing.assert_array_equal(order2, np.concatenate([order[0::2], order[1::2]]))
    assert 1 <= slots2 <= 3
    assert _queue_plan(env, domain, omega, slack=100.0, n_dev=1)[1] == 6  # capped at the lanes


def test_queue_round_keeps_each_lane_with_its_seed(env, collect, short_collect):
    """A queue round reorders the lanes on the device (omega-0 speed first, so lane 2 runs
    first) and maps them back: lane k's episode equals its lockstep episode (up to the
    queue's cap)."""
    params = envs.stack_params([envs.make_params("drawer-puck-button-door", d, w)
                                for d, w in (("wind", 8.0), ("wind", 0.0), ("speed", 0.0))])
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    lock, at_l, slots_l, _, _ = _collect_round(_lockstep(collect), env, keys, params)
    queue, at_q, slots_q, _, _ = _collect_round(short_collect, env, keys, params, 1.0)
    assert slots_l is None and slots_q == 2  # the compiled program of the test above
    assert list(at_l) == [0, 1, 2] and at_q[2] == 0
    for k in range(3):
        a, b = lock.lane(at_l[k]), queue.lane(at_q[k])
        n = min(int(lock.lengths[at_l[k]]), QUEUE_CAP)  # steps the queue recorded
        for name in a:
            want = a[name][:n + 1] if name == "observations" else a[name][:n]
            np.testing.assert_allclose(b[name], want, rtol=1e-5, atol=1e-5, err_msg=name)
    # Equal estimates give every lane a slot: then the round runs in lockstep.
    wind = envs.stack_params([envs.make_params("drawer-puck-button-door", "wind", w)
                              for w in (0.0, 4.0, 8.0)])
    _, at_w, slots_w, _, _ = _collect_round(_lockstep(collect), env, keys, wind, 1.0)
    assert slots_w is None and list(at_w) == [0, 1, 2]
