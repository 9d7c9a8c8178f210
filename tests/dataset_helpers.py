"""Synthetic datasets and dataset roots shared by the dataset file and manifest tests."""

import os

import numpy as np

import envs
from experts import dataset_format as df
from experts import manifest as mf
from experts.suite import TaskConfig, configs


def make_traj(lengths, config: TaskConfig, domain: int = 0, seed0: int = 0) -> df.Trajectories:
    """Synthetic, self-consistent trajectories; obs[i, t, :2] = (seed, t), actions likewise."""
    lengths = np.asarray(lengths, np.int32)
    n, t_max = len(lengths), int(lengths.max())
    rng = np.random.default_rng(seed0)
    seq = np.asarray(envs.parse_sequence(config.sequence), np.int8)
    om = np.asarray(config.omega, np.float32)
    t = np.arange(t_max)
    valid = t[None, :] < lengths[:, None]
    stage = np.where(valid, np.minimum(4 * t[None, :] // np.maximum(lengths[:, None], 1), 3), 4)
    subtask = np.where(stage < 4, seq[np.minimum(stage, 3)], -1)
    omega = np.where(valid, om[np.minimum(stage, 3)], 0.0)
    seeds = np.arange(seed0, seed0 + n, dtype=np.uint32)
    obs = rng.normal(size=(n, t_max + 1, envs.OBS_SIZE)).astype(np.float32)
    obs[:, :, 0] = seeds[:, None]
    obs[:, :, 1] = np.arange(t_max + 1)[None, :]
    obs[np.arange(t_max + 1)[None, :] > lengths[:, None]] = 0.0
    actions = rng.uniform(-1, 1, size=(n, t_max, envs.ACTION_SIZE)).astype(np.float32)
    actions[:, :, 0] = seeds[:, None]
    actions[:, :, 1] = t[None, :]
    actions[~valid] = 0.0
    return df.Trajectories(
        observations=obs, actions=actions,
        rewards=np.where(valid, rng.normal(size=(n, t_max)), 0.0).astype(np.float32),
        valid=valid, stage=stage.astype(np.int8), subtask=subtask.astype(np.int8),
        omega=omega.astype(np.float32), lengths=lengths,
        sequence=np.tile(seq, (n, 1)), config_omega=np.tile(om, (n, 1)),
        domain=np.full(n, domain, np.int8), seeds=seeds,
        stages_completed=np.where(lengths > 0, 4, 0).astype(np.int8),
    ).validate()


TRAIN = configs("level2", "train")[:2]
FEWSHOT = configs("level2", "fewshot")[:2]


def write_set(root, domain, level, split, cfgs, traj: df.Trajectories) -> dict:
    """Saves ``traj`` as the dataset of (domain, level, split); returns its manifest entry."""
    rel = mf.dataset_path(domain, level, split, cfgs[0] if split == "fewshot" else None)
    digest = df.save_npz(os.path.join(root, rel), traj)
    return mf.dataset_entry(rel, domain, level, split, cfgs, traj, digest,
                            requested=traj.num_trajectories,
                            attempts=traj.num_trajectories + 1, failed=1, success_rate=0.9)


def build_root(root, env_version=envs.ENV_VERSION):
    """Writes a speed/level2 train set and two few-shot sets; returns {key: Trajectories}."""
    train = df.concat_trajectories([make_traj([5, 9, 7], TRAIN[0], seed0=0),
                                    make_traj([12, 3], TRAIN[1], seed0=100)])
    sets = {("train", None): (train, list(TRAIN))}
    for k, cfg in enumerate(FEWSHOT):
        sets[("fewshot", cfg.name)] = (make_traj([4, 6, 5], cfg, seed0=200 + 10 * k), [cfg])
    entries = [write_set(root, "speed", "level2", split, cfgs, traj)
               for (split, _), (traj, cfgs) in sets.items()]
    manifest = mf.new_manifest({"tool": "test"}, entries)
    manifest["env_version"] = env_version
    mf.write_manifest(root, manifest)
    return {key: traj for key, (traj, _) in sets.items()}


def assert_same(a: df.Trajectories, b: df.Trajectories):
    for name in df.FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype == df.FIELDS[name][0], name
        np.testing.assert_array_equal(x, y, err_msg=name)
