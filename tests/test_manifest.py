"""Dataset roots and their manifest: loading through it, refusal of bad or stale data,
and writing a suite into a folder that holds datasets already (CPU, no MJX)."""

import json
import os

import pytest
from dataset_helpers import FEWSHOT, TRAIN, assert_same, build_root, make_traj, write_set

import envs
from experts import manifest as mf
from experts.suite import TaskConfig


def test_round_trip_through_the_manifest(tmp_path):
    sets = build_root(tmp_path)
    got = mf.load_dataset(tmp_path, "speed", "level2", "train")
    assert_same(got, sets[("train", None)])
    assert got.max_steps == 12 and got.num_trajectories == 5
    for cfg in FEWSHOT:
        assert_same(mf.load_dataset(tmp_path, "speed", "level2", "fewshot", cfg.name),
                    sets[("fewshot", cfg.name)])
    assert_same(mf.load_dataset(tmp_path, 0, "level2", "fewshot", FEWSHOT[0]),
                sets[("fewshot", FEWSHOT[0].name)])
    assert not [p for p in tmp_path.rglob("*") if ".tmp-" in p.name]


def test_dataset_path_convention():
    assert mf.dataset_path("wind", "level1", "train") == "wind/level1/train.npz"
    cfg = TaskConfig("puck-button-drawer-door", (0.0, 8.0, 0.0, 2.0))
    assert (mf.dataset_path(1, "level3", "fewshot", cfg)
            == "energy/level3/fewshot/puck-button-drawer-door_0-8-0-2.npz")
    with pytest.raises(ValueError, match="needs its target config"):
        mf.dataset_path("speed", "level1", "fewshot")
    with pytest.raises(ValueError, match="give no config"):
        mf.dataset_path("speed", "level1", "train", cfg)


def _flip_byte(path, offset):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def test_tampered_file_is_refused(tmp_path):
    build_root(tmp_path)
    path = tmp_path / "speed/level2/train.npz"
    _flip_byte(path, 2000)  # inside the observations array
    with pytest.raises(ValueError, match=r"was modified or truncated: sha256 [0-9a-f]{64} != manifest"):
        mf.load_dataset(tmp_path, "speed", "level2", "train")
    with pytest.raises(ValueError, match="train.npz is corrupt"):  # zip CRC catches it too
        mf.load_dataset(tmp_path, "speed", "level2", "train", verify=False)


def test_truncated_file_is_refused(tmp_path):
    build_root(tmp_path)
    path = tmp_path / "speed/level2/train.npz"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match="modified or truncated"):
        mf.load_dataset(tmp_path, "speed", "level2", "train")
    with pytest.raises(ValueError, match="train.npz is corrupt or truncated"):
        mf.load_dataset(tmp_path, "speed", "level2", "train", verify=False)
    path.write_bytes(b"")
    with pytest.raises(ValueError, match="train.npz is corrupt or truncated"):
        mf.load_dataset(tmp_path, "speed", "level2", "train", verify=False)


def test_other_env_version_is_refused(tmp_path):
    build_root(tmp_path, env_version="multistage-v0")
    with pytest.raises(ValueError, match=f"'multistage-v0'.*'{envs.ENV_VERSION}'"):
        mf.load_dataset(tmp_path, "speed", "level2", "train")


def test_existing_manifest_is_not_overwritten(tmp_path):
    manifest = mf.new_manifest({}, [])
    mf.write_manifest(tmp_path, manifest)
    before = (tmp_path / "manifest.json").read_bytes()
    with pytest.raises(FileExistsError, match="manifest.json"):
        mf.write_manifest(tmp_path, dict(manifest, generator={"x": 1}))
    assert (tmp_path / "manifest.json").read_bytes() == before
    mf.write_manifest(tmp_path, dict(manifest, generator={"x": 1}), overwrite=True)
    assert mf.read_manifest(tmp_path)["generator"] == {"x": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]


@pytest.mark.parametrize("args, match", [
    (("gravity", "level2", "train"), "unknown domain 'gravity'; known domains: speed, energy, wind"),
    (("speed", "level9", "train"), "unknown level 'level9'; known levels: source, level1"),
    (("speed", "level2", "test"), "unknown split 'test'; known splits: train, fewshot"),
    (("energy", "level2", "train"), "no energy/level2/train dataset; it has: speed/level2/fewshot"),
])
def test_unknown_names_are_clear_errors(tmp_path, args, match):
    build_root(tmp_path)
    with pytest.raises(ValueError, match=match):
        mf.load_dataset(tmp_path, *args)


def test_fewshot_needs_a_known_config_name(tmp_path):
    build_root(tmp_path)
    names = ", ".join(sorted(c.name for c in FEWSHOT))
    with pytest.raises(ValueError, match=f"needs config_name; available: {names}"):
        mf.load_dataset(tmp_path, "speed", "level2", "fewshot")
    with pytest.raises(ValueError, match=f"has no config 'nope'; available: {names}"):
        mf.load_dataset(tmp_path, "speed", "level2", "fewshot", "nope")
    with pytest.raises(ValueError, match="given for a train set"):
        mf.load_dataset(tmp_path, "speed", "level2", "train", FEWSHOT[0].name)


def test_missing_manifest_or_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="manifest.json"):
        mf.load_dataset(tmp_path, "speed", "level2", "train")
    build_root(tmp_path)
    os.remove(tmp_path / "speed/level2/train.npz")
    with pytest.raises(FileNotFoundError, match="speed/level2/train.npz"):
        mf.load_dataset(tmp_path, "speed", "level2", "train")


def test_manifest_schema_and_file_agreement(tmp_path):
    build_root(tmp_path)
    mpath = tmp_path / "manifest.json"
    manifest = json.loads(mpath.read_text())
    manifest["datasets"][0]["trajectories"] = 4
    mpath.write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"seeds must be 4"):
        mf.read_manifest(tmp_path)
    manifest["datasets"][0]["seeds"] = manifest["datasets"][0]["seeds"][:4]
    mpath.write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="disagrees with its manifest entry: 5 trajectories"):
        mf.load_dataset(tmp_path, "speed", "level2", "train")
    manifest["datasets"][0]["file"] = "../outside.npz"
    mpath.write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="inside the root"):
        mf.read_manifest(tmp_path)
    mpath.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        mf.read_manifest(tmp_path)
    with pytest.raises(ValueError, match="format_version 1 is not supported .* regenerate"):
        mf.validate_manifest(dict(mf.new_manifest({}, []), format_version=1))


# ---- writing into a folder that holds datasets already --------------------------------


def load_all(root) -> dict:
    """{file: Trajectories} of every dataset the manifest lists, each loaded and verified."""
    out = {}
    for d in mf.read_manifest(root)["datasets"]:
        name = mf.config_from_json(d["configs"][0]).name if d["split"] == "fewshot" else None
        out[d["file"]] = mf.load_dataset(root, d["domain"], d["level"], d["split"], name)
    return out


def _stage_two(root):
    """Stages a new speed/level2 train set (replacing the one of build_root) and a
    wind/level2 train set (new) in a folder inside ``root``; returns (staging, entries)."""
    staging = os.path.join(root, ".staging-test")
    entries = [write_set(staging, "speed", "level2", "train", [TRAIN[0]],
                         make_traj([3, 8], TRAIN[0], seed0=500)),
               write_set(staging, "wind", "level2", "train", [TRAIN[1]],
                         make_traj([6], TRAIN[1], domain=2, seed0=600))]
    return staging, entries


def test_commit_keeps_the_datasets_it_does_not_replace(tmp_path):
    old = build_root(tmp_path)
    (tmp_path / "notes.txt").write_text("mine")
    before = load_all(tmp_path)
    staging, entries = _stage_two(tmp_path)
    previous = mf.keepable_manifest(tmp_path, [e["file"] for e in entries])
    assert previous == mf.read_manifest(tmp_path)
    manifest = mf.commit_staged(tmp_path, staging, entries, previous, {"tool": "new"})
    assert manifest == mf.read_manifest(tmp_path)
    few = [mf.dataset_path("speed", "level2", "fewshot", c) for c in FEWSHOT]
    # The replaced dataset keeps its place, the new one follows.
    assert [d["file"] for d in manifest["datasets"]] == (
        ["speed/level2/train.npz"] + few + ["wind/level2/train.npz"])
    got = load_all(tmp_path)
    assert got["speed/level2/train.npz"].num_trajectories == 2
    assert int(got["speed/level2/train.npz"].seeds[0]) == 500
    assert got["wind/level2/train.npz"].num_trajectories == 1
    for cfg, file in zip(FEWSHOT, few):
        assert_same(got[file], old[("fewshot", cfg.name)])
        assert_same(got[file], before[file])
    assert manifest["generator"]["tool"] == "new"
    assert manifest["generator"]["previous"] == {
        "files": few, "created": previous["created"], "generator": {"tool": "test"}}
    assert (tmp_path / "notes.txt").read_text() == "mine"
    assert not [p for p in (tmp_path / ".staging-test").rglob("*") if p.is_file()]


def test_a_commit_cut_short_leaves_the_folder_whole(tmp_path, monkeypatch):
    """Killed after the first dataset moved into place: every dataset the manifest lists
    still loads (the one being replaced is left out until the last write)."""
    build_root(tmp_path)
    staging, entries = _stage_two(tmp_path)
    previous = mf.keepable_manifest(tmp_path, [e["file"] for e in entries])
    replace, moved = os.replace, []

    def cut(src, dst):
        if ".staging-test" in os.fspath(src):
            if moved:
                raise KeyboardInterrupt
            moved.append(dst)
        replace(src, dst)

    monkeypatch.setattr(os, "replace", cut)
    with pytest.raises(KeyboardInterrupt):
        mf.commit_staged(tmp_path, staging, entries, previous, {"tool": "new"})
    monkeypatch.setattr(os, "replace", replace)
    assert len(moved) == 1
    got = load_all(tmp_path)
    assert sorted(got) == sorted(mf.dataset_path("speed", "level2", "fewshot", c)
                                 for c in FEWSHOT)


def test_datasets_that_cannot_be_kept_are_refused(tmp_path):
    assert mf.keepable_manifest(tmp_path, []) is None  # no manifest
    build_root(tmp_path, env_version="multistage-v0")
    files = [d["file"] for d in json.loads((tmp_path / "manifest.json").read_text())["datasets"]]
    with pytest.raises(FileExistsError, match="env_version 'multistage-v0'.*cannot be kept"):
        mf.keepable_manifest(tmp_path, files[:2])
    assert mf.keepable_manifest(tmp_path, files) is None  # all replaced: nothing to keep
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(FileExistsError, match="not valid JSON.*move them away"):
        mf.keepable_manifest(tmp_path, files)
