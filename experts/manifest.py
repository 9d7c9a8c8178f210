"""The folder of a dataset suite: its layout, its manifest, and loading a dataset
through it. The dataset files themselves are :mod:`experts.dataset_format`.

Layout under a dataset root (paths relative to it, see :func:`dataset_path`)::

    manifest.json
    {domain}/{level}/train.npz                    # all source configs of a level
    {domain}/{level}/fewshot/{config.name}.npz    # one target config each

Manifest (``root/manifest.json``)
---------------------------------
::

    {
      "format_version": 2,                 # experts.dataset_format.FORMAT_VERSION
      "env_version": "multistage-v5",      # envs.ENV_VERSION the data was made with
      "created": "2025-01-01T00:00:00+00:00",
      "generator": {...},                  # free dict: settings, timings, ... (below)
      "datasets": [
        {
          "file": "speed/level2/train.npz",            # relative to root, '/'-separated
          "domain": "speed",                           # envs.DOMAINS
          "level": "level2",                           # experts.suite.LEVELS
          "split": "train",                            # "train" | "fewshot"
          "configs": [{"sequence": "puck-door-button-drawer",
                       "omega": [2.0, 0.0, 6.0, 6.0]}, ...],   # fewshot: exactly one
          "trajectories": 240,                         # N in the file
          "requested": 240,                            # trajectories asked for
          "attempts": 272,                             # episodes run (spares included)
          "failed": 20,                                # of them, failed (replaced)
          "success_rate": 0.926,                       # (attempts - failed) / attempts
          "seeds": [...],                              # N ints, = the file's ``seeds``
          "sha256": "<64 hex digits of the file>",
          "shape": {"T": 2113}
        }, ...
      ]
    }

Episode keys
------------
A suite of :func:`experts.datasets.generate_suite` records in its generator
``"episode_keys": "fold_in(fold_in(PRNGKey(seed), crc32(file)), seeds[i])"``: the reset
key of trajectory i of the dataset in ``file`` is that, with ``seed`` the generator's
``request.seed``, ``crc32`` (``zlib.crc32``) of the file's '/'-separated path in UTF-8,
and ``seeds[i]`` the episode's number within its dataset: ``a * len(configs) + c`` for
the ``a``-th episode (from 0) run for the dataset's ``c``-th configuration, failed ones
included. A dataset's numbers are unique (a configuration's increase in the order its
episodes ran), so (``file``, number) names one episode of a suite. Different seeds start
from different keys (``PRNGKey(seed)`` is ``[0, seed]``), so no two seeds share an
episode's key but by a threefry collision (2**-64 a pair of episodes); the keys of a
dataset do not depend on the other datasets of the request.
:func:`experts.datasets.episode_keys` computes them. A manifest whose generator has no
``episode_keys`` is of the earlier scheme, in which ``seeds[i]`` was the reset seed
itself (key ``PRNGKey(seeds[i])``; seeds ``seed * 10**7 + k`` modulo 2**32, the same
for seeds 2**25 apart).

Overwriting
-----------
A suite written into a folder that holds datasets already (``datasets --overwrite``)
replaces those of the files it writes and keeps the others: the manifest lists them
unchanged, and its generator's ``"previous"`` holds their ``files`` and the earlier
manifest's ``generator`` and ``created``, which describe them (:func:`commit_staged`).
"""

from __future__ import annotations

import datetime
import json
import os
import re
from typing import Any, Collection, Mapping, Optional, Sequence, Union

import numpy as np

from duskill_base.files import atomic_write, fsync_folder, sha256_file
from envs.multistage import ENV_VERSION
from envs.tasks import DOMAINS, parse_domain, parse_omega, parse_sequence
from experts.dataset_format import FORMAT_VERSION, Trajectories, load_npz
from experts.suite import LEVELS, SPLITS, TaskConfig, parse_level, parse_split

MANIFEST_NAME = "manifest.json"
_SHA256_RE = re.compile(r"^[0-9a-f]{64}$")


def config_to_json(config: TaskConfig) -> dict[str, Any]:
    """``TaskConfig`` -> ``{"sequence": str, "omega": [4 floats]}`` (a manifest config)."""
    return {"sequence": config.sequence, "omega": [float(o) for o in config.omega]}


def config_from_json(entry: Mapping[str, Any]) -> TaskConfig:
    """Inverse of :func:`config_to_json` (validates the sequence and the omegas)."""
    parse_sequence(entry["sequence"])
    return TaskConfig(str(entry["sequence"]), tuple(parse_omega(entry["omega"])))


def dataset_entry(file: str, domain: Union[str, int], level: str, split: str,
                  configs: Sequence[TaskConfig], traj: Trajectories, sha256: str, *,
                  requested: int, attempts: int, failed: int,
                  success_rate: float) -> dict[str, Any]:
    """A manifest ``datasets`` entry for a saved file (trajectories, seeds, T from ``traj``)."""
    return {
        "file": file,
        "domain": DOMAINS[parse_domain(domain)],
        "level": parse_level(level),
        "split": parse_split(split),
        "configs": [config_to_json(c) for c in configs],
        "trajectories": traj.num_trajectories,
        "requested": int(requested),
        "attempts": int(attempts),
        "failed": int(failed),
        "success_rate": float(success_rate),
        "seeds": [int(s) for s in np.asarray(traj.seeds)],
        "sha256": sha256,
        "shape": {"T": traj.max_steps},
    }


def new_manifest(generator: Mapping[str, Any], datasets: Sequence[Mapping[str, Any]]
                 ) -> dict[str, Any]:
    """A manifest with this format version, the current ``ENV_VERSION`` and time."""
    return {
        "format_version": FORMAT_VERSION,
        "env_version": ENV_VERSION,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "generator": dict(generator),
        "datasets": [dict(d) for d in datasets],
    }


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _check_relative(file: Any, where: str) -> None:
    if not isinstance(file, str) or not file:
        raise ValueError(f"{where}.file must be a non-empty relative path, got {file!r}")
    parts = file.split("/")
    if file.startswith("/") or "\\" in file or ".." in parts or "" in parts or ":" in parts[0]:
        raise ValueError(f"{where}.file {file!r} must be a '/'-separated path inside the root")


def validate_manifest(manifest: Mapping[str, Any]) -> None:
    """Checks the manifest schema (see module docstring); raises ValueError naming the key."""
    if not isinstance(manifest, Mapping):
        raise ValueError(f"manifest must be a JSON object, got {type(manifest).__name__}")
    for key, kind in (("format_version", int), ("env_version", str), ("created", str),
                      ("generator", dict), ("datasets", list)):
        if key not in manifest:
            raise ValueError(f"manifest lacks {key!r}")
        if not isinstance(manifest[key], kind) or isinstance(manifest[key], bool):
            raise ValueError(f"manifest {key!r} must be a {kind.__name__}, got "
                             f"{type(manifest[key]).__name__}")
    if manifest["format_version"] != FORMAT_VERSION:
        raise ValueError(f"manifest format_version {manifest['format_version']} is not "
                         f"supported (this code reads version {FORMAT_VERSION}); regenerate "
                         "the datasets with `duskill-mjx datasets`")
    seen_files: set[str] = set()
    seen_keys: set[tuple] = set()
    for i, d in enumerate(manifest["datasets"]):
        where = f"manifest datasets[{i}]"
        if not isinstance(d, dict):
            raise ValueError(f"{where} must be an object")
        for key in ("file", "domain", "level", "split", "configs", "trajectories", "requested",
                    "attempts", "failed", "success_rate", "seeds", "sha256", "shape"):
            if key not in d:
                raise ValueError(f"{where} lacks {key!r}")
        _check_relative(d["file"], where)
        if d["domain"] not in DOMAINS:
            raise ValueError(f"{where}.domain {d['domain']!r} unknown; known domains: "
                             f"{', '.join(DOMAINS)}")
        if d["level"] not in LEVELS:
            raise ValueError(f"{where}.level {d['level']!r} unknown; known levels: "
                             f"{', '.join(LEVELS)}")
        if d["split"] not in SPLITS:
            raise ValueError(f"{where}.split {d['split']!r} unknown; known splits: "
                             f"{', '.join(SPLITS)}")
        if not isinstance(d["configs"], list) or not d["configs"]:
            raise ValueError(f"{where}.configs must be a non-empty list")
        try:
            configs = [config_from_json(c) for c in d["configs"]]
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{where}.configs: bad config ({type(e).__name__}: {e})") from e
        if d["split"] == "fewshot" and len(configs) != 1:
            raise ValueError(f"{where}.configs: a fewshot dataset holds exactly one config, "
                             f"got {len(configs)}")
        for key in ("trajectories", "requested", "attempts", "failed"):
            if not _is_int(d[key]) or d[key] < 0:
                raise ValueError(f"{where}.{key} must be an int >= 0, got {d[key]!r}")
        if not isinstance(d["success_rate"], (int, float)) or isinstance(d["success_rate"], bool):
            raise ValueError(f"{where}.success_rate must be a number, got {d['success_rate']!r}")
        if (not isinstance(d["seeds"], list) or len(d["seeds"]) != d["trajectories"]
                or not all(_is_int(s) and 0 <= s < 2**32 for s in d["seeds"])):
            raise ValueError(f"{where}.seeds must be {d['trajectories']} (trajectories) uint32 ints")
        if not isinstance(d["sha256"], str) or not _SHA256_RE.match(d["sha256"]):
            raise ValueError(f"{where}.sha256 must be 64 lowercase hex digits, got {d['sha256']!r}")
        if (not isinstance(d["shape"], dict) or not _is_int(d["shape"].get("T"))
                or d["shape"]["T"] < 0):
            raise ValueError(f"{where}.shape must be {{'T': int >= 0}}, got {d['shape']!r}")
        if d["file"] in seen_files:
            raise ValueError(f"{where}.file {d['file']!r} is listed twice")
        seen_files.add(d["file"])
        key = (d["domain"], d["level"], d["split"],
               configs[0].name if d["split"] == "fewshot" else None)
        if key in seen_keys:
            raise ValueError(f"{where}: a second dataset for {'/'.join(k for k in key if k)}")
        seen_keys.add(key)


def manifest_path(root: Union[str, os.PathLike]) -> str:
    return os.path.join(os.fspath(root), MANIFEST_NAME)


def write_manifest(root: Union[str, os.PathLike], manifest: Mapping[str, Any],
                   overwrite: bool = False) -> str:
    """Validates and atomically writes ``root/manifest.json``; returns its path.

    Raises:
      FileExistsError: the manifest exists and ``overwrite`` is False.
      ValueError: the manifest breaks the schema.
    """
    validate_manifest(manifest)
    path = manifest_path(root)
    data = (json.dumps(manifest, indent=2) + "\n").encode("utf-8")
    atomic_write(path, lambda f: f.write(data), overwrite)
    return path


def read_manifest(root: Union[str, os.PathLike]) -> dict[str, Any]:
    """Reads and validates ``root/manifest.json`` (any env_version).

    Raises:
      FileNotFoundError: no manifest.
      ValueError: not JSON, or breaks the schema (message names the file).
    """
    path = manifest_path(root)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"dataset manifest {path} does not exist")
    try:
        with open(path, "rb") as f:
            manifest = json.loads(f.read().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"dataset manifest {path} is not valid JSON: {e}") from e
    try:
        validate_manifest(manifest)
    except ValueError as e:
        raise ValueError(f"dataset manifest {path}: {e}") from e
    return manifest


# --------------------------------------------------------------------------- loading


def dataset_path(domain: Union[str, int], level: str, split: str,
                 config: Union[TaskConfig, str, None] = None) -> str:
    """Relative file of a dataset: ``{domain}/{level}/train.npz`` or
    ``{domain}/{level}/fewshot/{config.name}.npz`` ('/'-separated).

    ``config`` (a :class:`TaskConfig` or its name) is required for 'fewshot' and
    refused for 'train'.
    """
    name = DOMAINS[parse_domain(domain)]
    level, split = parse_level(level), parse_split(split)
    if split == "train":
        if config is not None:
            raise ValueError("dataset_path: a train set holds all source configs of a level; "
                             "give no config")
        return f"{name}/{level}/train.npz"
    if config is None:
        raise ValueError("dataset_path: a fewshot set needs its target config")
    cname = config.name if isinstance(config, TaskConfig) else str(config)
    if not cname or "/" in cname or "\\" in cname or cname.startswith("."):
        raise ValueError(f"dataset_path: config name {cname!r} is not a file-safe name")
    return f"{name}/{level}/fewshot/{cname}.npz"


def find_entry(manifest: Mapping[str, Any], domain: Union[str, int], level: str, split: str,
               config_name: Union[str, TaskConfig, None] = None) -> dict[str, Any]:
    """The manifest entry of one dataset (see :func:`load_dataset` for the arguments)."""
    dname = DOMAINS[parse_domain(domain)]
    level, split = parse_level(level), parse_split(split)
    if isinstance(config_name, TaskConfig):
        config_name = config_name.name
    entries = [d for d in manifest["datasets"]
               if (d["domain"], d["level"], d["split"]) == (dname, level, split)]
    if not entries:
        have = sorted({f"{d['domain']}/{d['level']}/{d['split']}" for d in manifest["datasets"]})
        raise ValueError(f"the manifest has no {dname}/{level}/{split} dataset; it has: "
                         f"{', '.join(have) or 'none'}")
    if split == "train":
        if config_name is not None:
            raise ValueError(f"config_name {config_name!r} given for a train set; a train set "
                             "holds all source configs of a level in one file")
        return entries[0]
    names = {config_from_json(d["configs"][0]).name: d for d in entries}
    if config_name is None or config_name not in names:
        what = "needs config_name" if config_name is None else f"has no config {config_name!r}"
        raise ValueError(f"{dname}/{level}/fewshot {what}; available: {', '.join(sorted(names))}")
    return names[config_name]


def load_dataset(root: Union[str, os.PathLike], domain: Union[str, int], level: str,
                 split: str, config_name: Union[str, TaskConfig, None] = None,
                 verify: bool = True) -> Trajectories:
    """Loads one dataset through the manifest under ``root``.

    Args:
      root: dataset root holding ``manifest.json``.
      domain: 'speed' | 'energy' | 'wind' (or its id).
      level: one of ``experts.suite.LEVELS``.
      split: 'train' or 'fewshot'.
      config_name: for 'fewshot', the target's ``TaskConfig.name`` (or the TaskConfig).
      verify: check the file's sha256 against the manifest.

    Returns:
      The validated :class:`Trajectories` (numpy arrays).

    Raises:
      FileNotFoundError: no manifest or no dataset file (names the path).
      ValueError: unknown domain/level/split or config, env_version mismatch, checksum
        mismatch, corrupt file, or a file that disagrees with its manifest entry.
    """
    dname = DOMAINS[parse_domain(domain)]
    level, split = parse_level(level), parse_split(split)
    manifest = read_manifest(root)
    if manifest["env_version"] != ENV_VERSION:
        raise ValueError(f"datasets under {os.fspath(root)} were made with env_version "
                         f"{manifest['env_version']!r} but this code is env_version "
                         f"{ENV_VERSION!r}; regenerate them")
    entry = find_entry(manifest, dname, level, split, config_name)
    path = os.path.join(os.fspath(root), *entry["file"].split("/"))
    if not os.path.isfile(path):
        raise FileNotFoundError(f"dataset file {path} (listed in {manifest_path(root)}) "
                                "does not exist")
    if verify:
        digest = sha256_file(path)
        if digest != entry["sha256"]:
            raise ValueError(f"file {path} was modified or truncated: sha256 {digest} != "
                             f"manifest {entry['sha256']}")
    traj = load_npz(path)
    _check_against_entry(traj, entry, path)
    return traj


def _check_against_entry(traj: Trajectories, entry: Mapping[str, Any], path: str) -> None:
    def fail(msg: str) -> None:
        raise ValueError(f"dataset file {path} disagrees with its manifest entry: {msg}")

    if traj.num_trajectories != entry["trajectories"]:
        fail(f"{traj.num_trajectories} trajectories, manifest says {entry['trajectories']}")
    if traj.max_steps != entry["shape"]["T"]:
        fail(f"T = {traj.max_steps}, manifest says {entry['shape']['T']}")
    if [int(s) for s in traj.seeds] != entry["seeds"]:
        fail("seeds differ")
    if np.any(traj.domain != DOMAINS.index(entry["domain"])):
        fail(f"domain ids {sorted(set(traj.domain.tolist()))}, manifest says {entry['domain']}")
    allowed = {(parse_sequence(c["sequence"]), tuple(np.float32(parse_omega(c["omega"]))))
               for c in entry["configs"]}
    for i in range(traj.num_trajectories):
        key = (tuple(int(s) for s in traj.sequence[i]), tuple(traj.config_omega[i]))
        if key not in allowed:
            fail(f"trajectory {i} has config sequence {list(key[0])} omega "
                 f"{[float(o) for o in key[1]]}, not one of the manifest's configs")



# ------------------------------------------------------------------- writing a folder


def _listed_files(path: str) -> Optional[list[str]]:
    """The ``file`` of every ``datasets`` entry of a manifest that may break the schema,
    or None where the file is not a JSON object with a list of them."""
    try:
        with open(path, "rb") as f:
            manifest = json.loads(f.read().decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    datasets = manifest.get("datasets") if isinstance(manifest, dict) else None
    if not isinstance(datasets, list):
        return None
    files = [d.get("file") if isinstance(d, dict) else None for d in datasets]
    return files if all(isinstance(f, str) for f in files) else None


def keepable_manifest(root: Union[str, os.PathLike], replaced: Collection[str]
                      ) -> Optional[dict[str, Any]]:
    """The manifest under ``root`` whose datasets a write of the files ``replaced``
    keeps beside its own, or None where there is none to keep (no manifest, or one that
    lists only files in ``replaced``).

    Raises:
      FileExistsError: the manifest lists other datasets and cannot be kept beside new
        ones: it does not read (schema, format version) or is of another env_version.
    """
    path = manifest_path(root)
    if not os.path.exists(path):
        return None
    try:
        manifest = read_manifest(root)
    except (OSError, ValueError) as e:
        problem = str(e)
    else:
        if manifest["env_version"] == ENV_VERSION:
            return manifest
        problem = (f"dataset manifest {path} is of env_version {manifest['env_version']!r}, "
                   f"not {ENV_VERSION!r}")
    listed = _listed_files(path)
    if listed is not None and set(listed) <= set(replaced):
        return None
    raise FileExistsError(f"{problem}; its datasets cannot be kept beside new ones and this "
                          "run would not replace them all: move them away or choose another "
                          "output folder")


def commit_staged(root: Union[str, os.PathLike], staging: str,
                  entries: Sequence[Mapping[str, Any]], previous: Optional[Mapping[str, Any]],
                  generator: Mapping[str, Any]) -> dict[str, Any]:
    """Moves the dataset files of ``entries``, written under ``staging`` at their relative
    paths (a folder on ``root``'s file system), into ``root``, and writes the manifest
    that lists them and every dataset of ``previous`` (the manifest that was there, from
    :func:`keepable_manifest`, or None) that they do not replace; returns that manifest.

    Each entry takes the place of the previous one of its file, and the others follow in
    ``entries``' order. Where previous datasets are kept, the generator's ``previous``
    records their ``files`` and the earlier manifest's ``generator`` and ``created``.

    Every dataset the manifest lists loads at every moment: before any file moves, the
    manifest lists only the previous datasets that stay; each move is an atomic rename;
    the last write lists them all.
    """
    root = os.fspath(root)
    written = {e["file"] for e in entries}
    old = list(previous["datasets"]) if previous else []
    kept = [d for d in old if d["file"] not in written]
    if previous is not None and len(kept) < len(old):
        write_manifest(root, dict(previous, datasets=kept), overwrite=True)
    folders = set()
    for e in entries:
        dst = os.path.join(root, *e["file"].split("/"))
        os.makedirs(os.path.dirname(dst), exist_ok=True)
        os.replace(os.path.join(staging, *e["file"].split("/")), dst)
        folders.add(os.path.dirname(dst))
    for folder in sorted(folders):
        fsync_folder(folder)
    new = {e["file"]: dict(e) for e in entries}
    datasets = [new.pop(d["file"]) if d["file"] in new else dict(d) for d in old]
    datasets += list(new.values())
    generator = dict(generator)
    if kept:
        generator["previous"] = {"files": [d["file"] for d in kept],
                                 "created": previous["created"],
                                 "generator": previous["generator"]}
    manifest = new_manifest(generator, datasets)
    write_manifest(root, manifest, overwrite=True)
    return manifest

__all__ = [
    "MANIFEST_NAME", "commit_staged", "config_from_json", "config_to_json", "dataset_entry",
    "dataset_path", "find_entry", "keepable_manifest", "load_dataset", "manifest_path",
    "new_manifest", "read_manifest", "validate_manifest", "write_manifest",
]
