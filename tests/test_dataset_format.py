"""Dataset files and manifest: exact round trips and refusal of bad or stale data (CPU, no MJX)."""

import json
import os

import numpy as np
import pytest

import envs
from duskill_base.files import sha256_file
from experts import dataset_format as df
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


def build_root(root, env_version=envs.ENV_VERSION):
    """Writes a speed/level2 train set and two few-shot sets; returns {key: Trajectories}."""
    train = df.concat_trajectories([make_traj([5, 9, 7], TRAIN[0], seed0=0),
                                    make_traj([12, 3], TRAIN[1], seed0=100)])
    sets = {("train", None): (train, list(TRAIN))}
    for k, cfg in enumerate(FEWSHOT):
        sets[("fewshot", cfg.name)] = (make_traj([4, 6, 5], cfg, seed0=200 + 10 * k), [cfg])
    entries = []
    for (split, _), (traj, cfgs) in sets.items():
        rel = df.dataset_path("speed", "level2", split, cfgs[0] if split == "fewshot" else None)
        digest = df.save_npz(os.path.join(root, rel), traj)
        entries.append(df.dataset_entry(rel, "speed", "level2", split, cfgs, traj, digest,
                                        requested=traj.num_trajectories,
                                        attempts=traj.num_trajectories + 1, failed=1,
                                        success_rate=0.9))
    manifest = df.new_manifest({"tool": "test"}, entries)
    manifest["env_version"] = env_version
    df.write_manifest(root, manifest)
    return {key: traj for key, (traj, _) in sets.items()}


def assert_same(a: df.Trajectories, b: df.Trajectories):
    for name in df.FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype == df.FIELDS[name][0], name
        np.testing.assert_array_equal(x, y, err_msg=name)


def test_round_trip_is_exact(tmp_path):
    sets = build_root(tmp_path)
    got = df.load_dataset(tmp_path, "speed", "level2", "train")
    assert_same(got, sets[("train", None)])
    assert got.max_steps == 12 and got.num_trajectories == 5
    for cfg in FEWSHOT:
        assert_same(df.load_dataset(tmp_path, "speed", "level2", "fewshot", cfg.name),
                    sets[("fewshot", cfg.name)])
    assert_same(df.load_dataset(tmp_path, 0, "level2", "fewshot", FEWSHOT[0]),
                sets[("fewshot", FEWSHOT[0].name)])
    # Readable with numpy alone: exactly the documented arrays, each trajectory's own
    # steps one after another (the module docstring's recipe), no padding stored.
    train = sets[("train", None)]
    with np.load(tmp_path / "speed/level2/train.npz", allow_pickle=False) as z:
        assert sorted(z.files) == sorted(df.FILE_FIELDS)
        assert z["actions"].shape == (train.lengths.sum(), envs.ACTION_SIZE)
        assert int(z["max_steps"]) == 12
        actions = np.split(z["actions"], np.cumsum(z["lengths"])[:-1])
        observations = np.split(z["observations"], np.cumsum(z["lengths"] + 1)[:-1])
    for i, length in enumerate(train.lengths):
        np.testing.assert_array_equal(actions[i], train.actions[i, :length])
        np.testing.assert_array_equal(observations[i], train.observations[i, :length + 1])
    assert not [p for p in tmp_path.rglob("*") if ".tmp-" in p.name]


def test_padding_is_restored_not_stored(tmp_path):
    """A trajectory padded beyond its longest episode keeps its T; the file holds the
    steps alone (a longer pad writes the same bytes apart from max_steps)."""
    traj = make_traj([4, 6], TRAIN[0])
    wide = df.pad_trajectories(traj, 40)
    df.save_npz(tmp_path / "a.npz", traj)
    df.save_npz(tmp_path / "b.npz", wide)
    assert_same(df.load_npz(tmp_path / "b.npz"), wide)
    assert df.load_npz(tmp_path / "b.npz").max_steps == 40
    assert (tmp_path / "a.npz").stat().st_size == (tmp_path / "b.npz").stat().st_size


@pytest.mark.parametrize("change, match", [
    (lambda z: dict(z, lengths=z["lengths"] - np.int32(1)),
     "observations has 12 rows, expected S\\+N = 10"),
    (lambda z: dict(z, actions=z["actions"][:-1]), "actions has 9 rows, expected S = 10"),
    (lambda z: dict(z, observations=z["observations"][:-1]),
     "observations has 11 rows, expected S\\+N = 12"),
    (lambda z: dict(z, max_steps=np.asarray(5, np.int32)), r"lengths must lie in \[0, max_steps\]"),
    (lambda z: dict(z, stage=z["stage"].astype(np.int32)), "stage has shape .* and dtype int32"),
    (lambda z: {k: v for k, v in z.items() if k != "max_steps"}, r"missing \['max_steps'\]"),
    (lambda z: dict(z, valid=np.ones(3, bool)), r"unexpected \['valid'\] \(a format-1 file"),
])
def test_badly_packed_file_is_refused(tmp_path, change, match):
    path = tmp_path / "a.npz"
    df.save_npz(path, make_traj([4, 6], TRAIN[0]))
    with np.load(path) as z:
        arrays = change(dict(z))
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match=f"a.npz does not match the format: .*{match}"):
        df.load_npz(path)


def test_concat_pads_with_documented_values():
    a = make_traj([3], TRAIN[0])
    b = make_traj([6], TRAIN[1])
    c = df.concat_trajectories([a, b]).validate()
    assert c.actions.shape == (2, 6, 4) and c.observations.shape == (2, 7, 80)
    assert not c.valid[0, 3:].any() and (c.stage[0, 3:] == 4).all() and (c.subtask[0, 3:] == -1).all()
    assert (c.observations[0, 4:] == 0).all()
    with pytest.raises(ValueError, match="at least one"):
        df.concat_trajectories([])


def test_dataset_path_convention():
    assert df.dataset_path("wind", "level1", "train") == "wind/level1/train.npz"
    cfg = TaskConfig("puck-button-drawer-door", (0.0, 8.0, 0.0, 2.0))
    assert (df.dataset_path(1, "level3", "fewshot", cfg)
            == "energy/level3/fewshot/puck-button-drawer-door_0-8-0-2.npz")
    with pytest.raises(ValueError, match="needs its target config"):
        df.dataset_path("speed", "level1", "fewshot")
    with pytest.raises(ValueError, match="give no config"):
        df.dataset_path("speed", "level1", "train", cfg)


def _flip_byte(path, offset):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def test_tampered_file_is_refused(tmp_path):
    build_root(tmp_path)
    path = tmp_path / "speed/level2/train.npz"
    _flip_byte(path, 2000)  # inside the observations array
    with pytest.raises(ValueError, match=r"was modified or truncated: sha256 [0-9a-f]{64} != manifest"):
        df.load_dataset(tmp_path, "speed", "level2", "train")
    with pytest.raises(ValueError, match="train.npz is corrupt"):  # zip CRC catches it too
        df.load_dataset(tmp_path, "speed", "level2", "train", verify=False)


def test_truncated_file_is_refused(tmp_path):
    build_root(tmp_path)
    path = tmp_path / "speed/level2/train.npz"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match="modified or truncated"):
        df.load_dataset(tmp_path, "speed", "level2", "train")
    with pytest.raises(ValueError, match="train.npz is corrupt or truncated"):
        df.load_dataset(tmp_path, "speed", "level2", "train", verify=False)
    path.write_bytes(b"")
    with pytest.raises(ValueError, match="train.npz is corrupt or truncated"):
        df.load_npz(path)


def test_other_env_version_is_refused(tmp_path):
    build_root(tmp_path, env_version="multistage-v0")
    with pytest.raises(ValueError, match=f"'multistage-v0'.*'{envs.ENV_VERSION}'"):
        df.load_dataset(tmp_path, "speed", "level2", "train")


def test_existing_output_is_not_overwritten(tmp_path):
    traj = make_traj([4, 2], TRAIN[0])
    path = tmp_path / "a.npz"
    path.write_bytes(b"keep")
    with pytest.raises(FileExistsError, match="a.npz"):
        df.save_npz(path, traj)
    assert path.read_bytes() == b"keep"
    digest = df.save_npz(path, traj, overwrite=True)
    assert digest == sha256_file(path)
    assert_same(df.load_npz(path), traj)

    manifest = df.new_manifest({}, [])
    df.write_manifest(tmp_path, manifest)
    before = (tmp_path / "manifest.json").read_bytes()
    with pytest.raises(FileExistsError, match="manifest.json"):
        df.write_manifest(tmp_path, dict(manifest, generator={"x": 1}))
    assert (tmp_path / "manifest.json").read_bytes() == before
    df.write_manifest(tmp_path, dict(manifest, generator={"x": 1}), overwrite=True)
    assert df.read_manifest(tmp_path)["generator"] == {"x": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "manifest.json"]


@pytest.mark.parametrize("args, match", [
    (("gravity", "level2", "train"), "unknown domain 'gravity'; known domains: speed, energy, wind"),
    (("speed", "level9", "train"), "unknown level 'level9'; known levels: source, level1"),
    (("speed", "level2", "test"), "unknown split 'test'; known splits: train, fewshot"),
    (("energy", "level2", "train"), "no energy/level2/train dataset; it has: speed/level2/fewshot"),
])
def test_unknown_names_are_clear_errors(tmp_path, args, match):
    build_root(tmp_path)
    with pytest.raises(ValueError, match=match):
        df.load_dataset(tmp_path, *args)


def test_fewshot_needs_a_known_config_name(tmp_path):
    build_root(tmp_path)
    names = ", ".join(sorted(c.name for c in FEWSHOT))
    with pytest.raises(ValueError, match=f"needs config_name; available: {names}"):
        df.load_dataset(tmp_path, "speed", "level2", "fewshot")
    with pytest.raises(ValueError, match=f"has no config 'nope'; available: {names}"):
        df.load_dataset(tmp_path, "speed", "level2", "fewshot", "nope")
    with pytest.raises(ValueError, match="given for a train set"):
        df.load_dataset(tmp_path, "speed", "level2", "train", FEWSHOT[0].name)


def test_missing_manifest_or_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="manifest.json"):
        df.load_dataset(tmp_path, "speed", "level2", "train")
    build_root(tmp_path)
    os.remove(tmp_path / "speed/level2/train.npz")
    with pytest.raises(FileNotFoundError, match="speed/level2/train.npz"):
        df.load_dataset(tmp_path, "speed", "level2", "train")


def test_manifest_schema_and_file_agreement(tmp_path):
    build_root(tmp_path)
    mpath = tmp_path / "manifest.json"
    manifest = json.loads(mpath.read_text())
    manifest["datasets"][0]["trajectories"] = 4
    mpath.write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"seeds must be 4"):
        df.read_manifest(tmp_path)
    manifest["datasets"][0]["seeds"] = manifest["datasets"][0]["seeds"][:4]
    mpath.write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="disagrees with its manifest entry: 5 trajectories"):
        df.load_dataset(tmp_path, "speed", "level2", "train")
    manifest["datasets"][0]["file"] = "../outside.npz"
    mpath.write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="inside the root"):
        df.read_manifest(tmp_path)
    mpath.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        df.read_manifest(tmp_path)
    with pytest.raises(ValueError, match="format_version 1 is not supported .* regenerate"):
        df.validate_manifest(dict(df.new_manifest({}, []), format_version=1))


@pytest.mark.parametrize("field, change, match", [
    ("lengths", lambda t: np.asarray([5, 6], np.int32), r"lengths\[0\] = 5 but valid has 4"),
    ("valid", lambda t: np.concatenate([t.valid[:, :1], ~t.valid[:, :1], t.valid[:, 2:]], 1),
     "valid is not a prefix mask"),
    ("actions", lambda t: t.actions.astype(np.float64), "actions has dtype float64"),
    ("observations", lambda t: t.observations[:, :-1], r"observations has shape \(2, 6, 80\)"),
    ("seeds", lambda t: t.seeds[:1], r"seeds has shape \(1,\)"),
    ("subtask", lambda t: np.full_like(t.subtask, 3), "subtask disagrees"),
    ("stage", lambda t: np.full_like(t.stage, 7), r"stage must lie in \[0, 4\]"),
])
def test_validate_names_the_field(field, change, match):
    traj = make_traj([4, 6], TRAIN[0])
    with pytest.raises(ValueError, match=f"Trajectories.{match}"):
        traj.replace(**{field: change(traj)}).validate()
