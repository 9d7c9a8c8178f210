"""On-disk format of the expert datasets: one ``.npz`` per dataset plus a manifest.

Layout under a dataset root (paths relative to it, see :func:`dataset_path`)::

    manifest.json
    {domain}/{level}/train.npz                    # all source configs of a level
    {domain}/{level}/fewshot/{config.name}.npz    # one target config each

Dataset file
------------
An uncompressed ``np.savez`` archive (readable with numpy alone, no pickles) holding
the N trajectories of one (domain, level, split, configuration set). Only each
trajectory's own steps are stored: the per-step arrays hold the trajectories one after
another (trajectory i's L_i steps, then trajectory i+1's), about half the bytes of
padding every trajectory to the longest. :func:`load_npz` returns them padded again, as
:class:`Trajectories` (N, T, ...) arrays, T = ``max_steps``, with the values of
:data:`PAD_VALUES` after each end (zeros for floats, ``False`` for ``valid``, stage 4 and
sub-task -1). S = sum(L_i) below:

=====================  ===============  ================================================
array                  shape, dtype     meaning
=====================  ===============  ================================================
``observations``       (S+N, 80) f4     per trajectory obs_0..obs_L (L + 1 rows: the obs
                                        after the last action included)
``actions``            (S, 4) f4        action of each step
``rewards``            (S,) f4          reward of each step
``stage``              (S,) i1          active stage 0..3 at the step (4 = all done)
``subtask``            (S,) i1          sub-task id of the active stage (0 puck,
                                        1 drawer, 2 button, 3 door), -1 when none
``omega``              (S,) f4          omega of the active stage at the step
``lengths``            (N,) i4          L_i, number of steps
``sequence``           (N, 4) i1        sub-task id of each stage
``config_omega``       (N, 4) f4        omega of each stage
``domain``             (N,) i1          0 speed, 1 energy, 2 wind
``seeds``              (N,) u4          reset seed of each trajectory
``stages_completed``   (N,) i1          stages finished by the episode's end (0..4)
``max_steps``          () i4            T of the padded arrays (>= every L_i)
=====================  ===============  ================================================

With numpy alone, trajectory by trajectory::

    z = np.load("speed/level2/train.npz")
    actions = np.split(z["actions"], np.cumsum(z["lengths"])[:-1])            # (L_i, 4)
    observations = np.split(z["observations"], np.cumsum(z["lengths"] + 1)[:-1])  # (L_i+1, 80)

Manifest (``root/manifest.json``, format version 2)
---------------------------------------------------
::

    {
      "format_version": 2,      # 1: padded files (before 2026-12)
      "env_version": "multistage-v5",      # envs.ENV_VERSION the data was made with
      "created": "2025-01-01T00:00:00+00:00",
      "generator": {...},                  # free dict: code revision, settings, ...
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

Writes are atomic: a file is written to ``path + '.tmp-<pid>'`` in the same folder,
fsynced and moved into place with ``os.replace``, so a reader never sees half a file.
"""

from __future__ import annotations

import datetime
import json
import os
import re
import struct as _struct
import zipfile
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np
from flax import struct

from duskill_base.files import atomic_write, sha256_file
from envs.multistage import ACTION_SIZE, ENV_VERSION, OBS_SIZE
from envs.tasks import DOMAINS, NUM_STAGES, SUBTASKS, parse_domain, parse_omega, parse_sequence
from experts.suite import LEVELS, SPLITS, TaskConfig, parse_level, parse_split

FORMAT_VERSION = 2  # 2: each trajectory's own steps only; 1 padded them all to T
MANIFEST_NAME = "manifest.json"
ALL_DONE = NUM_STAGES
"""``stage`` value once every stage is over."""
NO_SUBTASK = -1
"""``subtask`` value when no stage is active."""

# field -> (dtype, shape template); "N" trajectories, "T" steps, "T+1" observations.
FIELDS: dict[str, tuple[np.dtype, tuple[Union[str, int], ...]]] = {
    "observations": (np.dtype(np.float32), ("N", "T+1", OBS_SIZE)),
    "actions": (np.dtype(np.float32), ("N", "T", ACTION_SIZE)),
    "rewards": (np.dtype(np.float32), ("N", "T")),
    "valid": (np.dtype(np.bool_), ("N", "T")),
    "stage": (np.dtype(np.int8), ("N", "T")),
    "subtask": (np.dtype(np.int8), ("N", "T")),
    "omega": (np.dtype(np.float32), ("N", "T")),
    "lengths": (np.dtype(np.int32), ("N",)),
    "sequence": (np.dtype(np.int8), ("N", NUM_STAGES)),
    "config_omega": (np.dtype(np.float32), ("N", NUM_STAGES)),
    "domain": (np.dtype(np.int8), ("N",)),
    "seeds": (np.dtype(np.uint32), ("N",)),
    "stages_completed": (np.dtype(np.int8), ("N",)),
}
"""Every array of a dataset file: its dtype and shape."""

PAD_VALUES: dict[str, Any] = {
    "observations": 0.0, "actions": 0.0, "rewards": 0.0, "valid": False,
    "stage": ALL_DONE, "subtask": NO_SUBTASK, "omega": 0.0,
}
"""Values of the time-padded fields after an episode's end (see :func:`pad_trajectories`)."""

_TIME_FIELDS = tuple(PAD_VALUES)
_STEP_FIELDS = ("actions", "rewards", "stage", "subtask", "omega")  # one file row per step
_PER_TRAJECTORY = tuple(n for n in FIELDS if n not in _TIME_FIELDS)

# The arrays of a dataset file (module docstring): "S" steps in all, "S+N" observations.
FILE_FIELDS: dict[str, tuple[np.dtype, tuple[Union[str, int], ...]]] = {
    "observations": (FIELDS["observations"][0], ("S+N", OBS_SIZE)),
    **{n: (FIELDS[n][0], ("S",) + FIELDS[n][1][2:]) for n in _STEP_FIELDS},
    **{n: FIELDS[n] for n in _PER_TRAJECTORY},
    "max_steps": (np.dtype(np.int32), ()),
}
"""Every array of a dataset file on disk: its dtype and shape."""
_SHA256_RE = re.compile(r"^[0-9a-f]{64}$")


@struct.dataclass
class Trajectories:
    """N padded expert trajectories (numpy arrays; shapes and dtypes as in :data:`FIELDS`).

    Attributes:
      observations: (N, T+1, 80) float32, obs_0..obs_T.
      actions: (N, T, 4) float32.
      rewards: (N, T) float32.
      valid: (N, T) bool, prefix mask of the episode's steps.
      stage: (N, T) int8, active stage 0..3, 4 once all are done.
      subtask: (N, T) int8, sub-task id of the active stage, -1 when none.
      omega: (N, T) float32, omega of the active stage.
      lengths: (N,) int32, valid steps per trajectory.
      sequence: (N, 4) int8, sub-task id per stage.
      config_omega: (N, 4) float32, omega per stage.
      domain: (N,) int8, domain id.
      seeds: (N,) uint32, reset seed.
      stages_completed: (N,) int8, stages finished (0..4).
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    valid: np.ndarray
    stage: np.ndarray
    subtask: np.ndarray
    omega: np.ndarray
    lengths: np.ndarray
    sequence: np.ndarray
    config_omega: np.ndarray
    domain: np.ndarray
    seeds: np.ndarray
    stages_completed: np.ndarray

    @property
    def num_trajectories(self) -> int:
        """N."""
        return int(np.shape(self.lengths)[0])

    @property
    def max_steps(self) -> int:
        """T, the padded episode length."""
        return int(np.shape(self.actions)[1])

    def arrays(self) -> dict[str, np.ndarray]:
        """The fields as a ``{name: array}`` dict, in :data:`FIELDS` order."""
        return {name: getattr(self, name) for name in FIELDS}

    def validate(self) -> "Trajectories":
        """Checks dtypes, shapes and consistency; returns ``self``.

        Raises:
          ValueError: naming the first offending field.
        """
        a = {name: np.asarray(getattr(self, name)) for name in FIELDS}
        for name, (dtype, template) in FIELDS.items():
            if a[name].dtype != dtype:
                raise ValueError(f"Trajectories.{name} has dtype {a[name].dtype}, expected {dtype}")
            if a[name].ndim != len(template):
                raise ValueError(f"Trajectories.{name} has shape {a[name].shape}, expected "
                                 f"{len(template)} axes {_template_str(template)}")
        n, t = a["actions"].shape[:2]
        dims = {"N": n, "T": t, "T+1": t + 1}
        for name, (_, template) in FIELDS.items():
            expected = tuple(dims[d] if isinstance(d, str) else d for d in template)
            if a[name].shape != expected:
                raise ValueError(f"Trajectories.{name} has shape {a[name].shape}, expected "
                                 f"{expected} = {_template_str(template)} with N={n}, T={t}")
        lengths, valid = a["lengths"], a["valid"]
        if np.any(lengths < 0) or np.any(lengths > t):
            raise ValueError(f"Trajectories.lengths must lie in [0, T={t}]; got min "
                             f"{lengths.min()} max {lengths.max()}")
        if t > 1 and np.any(valid[:, 1:] & ~valid[:, :-1]):
            bad = int(np.flatnonzero(np.any(valid[:, 1:] & ~valid[:, :-1], axis=1))[0])
            raise ValueError(f"Trajectories.valid is not a prefix mask (trajectory {bad} has a "
                             "valid step after an invalid one)")
        if not np.array_equal(valid.sum(axis=1), lengths):
            bad = int(np.flatnonzero(valid.sum(axis=1) != lengths)[0])
            raise ValueError(f"Trajectories.lengths[{bad}] = {lengths[bad]} but valid has "
                             f"{int(valid[bad].sum())} valid steps")
        _check_range(a, "stage", 0, ALL_DONE)
        _check_range(a, "subtask", NO_SUBTASK, len(SUBTASKS) - 1)
        _check_range(a, "domain", 0, len(DOMAINS) - 1, mask=None)
        _check_range(a, "stages_completed", 0, NUM_STAGES, mask=None)
        if n and not np.array_equal(np.sort(a["sequence"], axis=1),
                                    np.broadcast_to(np.arange(NUM_STAGES), (n, NUM_STAGES))):
            raise ValueError("Trajectories.sequence rows must be orders of the sub-task ids "
                             f"0..{NUM_STAGES - 1}, each exactly once")
        for name in ("observations", "actions", "rewards", "omega", "config_omega"):
            if not np.all(np.isfinite(a[name])):
                raise ValueError(f"Trajectories.{name} holds non-finite values")
        stage = a["stage"].astype(np.int64)
        active = valid & (stage < ALL_DONE)
        expected_subtask = np.where(
            stage < ALL_DONE,
            np.take_along_axis(a["sequence"].astype(np.int64), np.minimum(stage, NUM_STAGES - 1),
                               axis=1),
            NO_SUBTASK)
        if np.any(valid & (a["subtask"] != expected_subtask)):
            raise ValueError("Trajectories.subtask disagrees with sequence[stage] on valid steps "
                             f"(-1 once stage is {ALL_DONE})")
        expected_omega = np.take_along_axis(a["config_omega"], np.minimum(stage, NUM_STAGES - 1),
                                            axis=1)
        if np.any(active & (a["omega"] != expected_omega)):
            raise ValueError("Trajectories.omega disagrees with config_omega[stage] on valid steps")
        if t > 1 and np.any(valid[:, 1:] & (stage[:, 1:] < stage[:, :-1])):
            raise ValueError("Trajectories.stage decreases within an episode")
        # (No check ties stages_completed to the stages reached: a stage that ran out
        # of budget ends without counting and the next one begins.)
        return self


def _template_str(template: Sequence[Union[str, int]]) -> str:
    return "(" + ", ".join(str(d) for d in template) + ")"


def _check_range(a: Mapping[str, np.ndarray], name: str, lo: int, hi: int,
                 mask: Optional[str] = "valid") -> None:
    values = a[name] if mask is None else a[name][a[mask]]
    if values.size and (values.min() < lo or values.max() > hi):
        raise ValueError(f"Trajectories.{name} must lie in [{lo}, {hi}]"
                         f"{' on valid steps' if mask else ''}; got min {values.min()} "
                         f"max {values.max()}")


def pad_trajectories(traj: Trajectories, steps: int) -> Trajectories:
    """Pads the time axis to ``steps`` (>= T) with :data:`PAD_VALUES`."""
    t = traj.max_steps
    if steps < t:
        raise ValueError(f"pad_trajectories: steps {steps} is below the current T={t}")
    if steps == t:
        return traj
    fields = traj.arrays()
    for name in _TIME_FIELDS:
        x = np.asarray(fields[name])
        widths = [(0, 0)] * x.ndim
        widths[1] = (0, steps - t)
        fields[name] = np.pad(x, widths, constant_values=np.asarray(PAD_VALUES[name], x.dtype))
    return Trajectories(**fields)


def concat_trajectories(parts: Sequence[Trajectories]) -> Trajectories:
    """Concatenates along N, padding each part's time axis to the largest T."""
    if not parts:
        raise ValueError("concat_trajectories needs at least one Trajectories")
    steps = max(p.max_steps for p in parts)
    padded = [pad_trajectories(p, steps).arrays() for p in parts]
    return Trajectories(**{name: np.concatenate([p[name] for p in padded], axis=0)
                           for name in FIELDS})


# ----------------------------------------------------------------------------- files


def save_npz(path: Union[str, os.PathLike], traj: Trajectories, overwrite: bool = False) -> str:
    """Validates ``traj`` and writes it atomically as an uncompressed ``.npz`` of each
    trajectory's own steps (module docstring; the padding is not stored).

    Creates missing parent folders. Returns the sha256 hex of the written file.

    Raises:
      FileExistsError: ``path`` exists and ``overwrite`` is False.
      ValueError: ``traj`` fails :meth:`Trajectories.validate`.
    """
    path = os.fspath(path)
    traj.validate()
    arrays = _pack(traj)
    atomic_write(path, lambda f: np.savez(f, **arrays), overwrite)
    return sha256_file(path)


def _pack(traj: Trajectories) -> dict[str, np.ndarray]:
    """The file arrays (:data:`FILE_FIELDS`) of validated trajectories."""
    a = traj.arrays()
    # valid is a prefix mask of lengths (validate): row-major masking keeps trajectory
    # order and, within one, time order.
    obs_rows = np.arange(traj.max_steps + 1)[None] <= np.asarray(traj.lengths)[:, None]
    out = {"observations": np.asarray(a["observations"])[obs_rows]}
    out.update({n: np.asarray(a[n])[np.asarray(traj.valid)] for n in _STEP_FIELDS})
    out.update({n: np.ascontiguousarray(a[n]) for n in _PER_TRAJECTORY})
    out["max_steps"] = np.asarray(traj.max_steps, np.int32)
    return out


def _unpack(z: Mapping[str, np.ndarray], path: str) -> Trajectories:
    """Trajectories padded to ``max_steps`` from checked file arrays (:data:`FILE_FIELDS`)."""
    def fail(msg: str) -> None:
        raise ValueError(f"dataset file {path} does not match the format: {msg}")

    for name, (dtype, template) in FILE_FIELDS.items():
        if z[name].dtype != dtype or z[name].ndim != len(template) or any(
                not isinstance(d, str) and d != got for d, got in zip(template, z[name].shape)):
            fail(f"{name} has shape {z[name].shape} and dtype {z[name].dtype}, expected "
                 f"{_template_str(template)} {dtype}")
    lengths = z["lengths"].astype(np.int64)
    num, t = lengths.shape[0], int(z["max_steps"])
    if t < 0 or np.any(lengths < 0) or np.any(lengths > t):
        fail(f"lengths must lie in [0, max_steps] with max_steps >= 0, got max_steps {t}")
    rows = {"S": int(lengths.sum()), "N": num}
    rows["S+N"] = rows["S"] + num
    for name, (_, template) in FILE_FIELDS.items():
        if template and z[name].shape[0] != rows[template[0]]:
            fail(f"{name} has {z[name].shape[0]} rows, expected {template[0]} = "
                 f"{rows[template[0]]} for the {num} trajectories' lengths")
    valid = np.arange(t)[None] < lengths[:, None]
    fields = {name: z[name] for name in _PER_TRAJECTORY}
    fields["valid"] = valid
    masks = {"observations": np.arange(t + 1)[None] <= lengths[:, None],
             **{name: valid for name in _STEP_FIELDS}}
    for name, mask in masks.items():
        x = z[name]
        fields[name] = np.full(mask.shape + x.shape[1:], PAD_VALUES[name], x.dtype)
        fields[name][mask] = x
    return Trajectories(**fields)


def load_npz(path: Union[str, os.PathLike]) -> Trajectories:
    """Reads and validates one dataset file (no manifest or checksum check).

    Returns:
      The file's :class:`Trajectories`, padded to its ``max_steps`` with
      :data:`PAD_VALUES`.

    Raises:
      FileNotFoundError: no such file.
      ValueError: the file is corrupt or truncated, lacks or adds arrays, has arrays of
        the wrong shape or dtype, or fails :meth:`Trajectories.validate` (the message
        names the file).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"dataset file {path} does not exist")
    try:
        archive = np.load(path, allow_pickle=False)
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise ValueError(f"dataset file {path} is not an .npz archive")
        with archive as z:
            names = set(z.files)
            arrays = {name: z[name] for name in FILE_FIELDS if name in names}
    except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, OSError, EOFError, KeyError,
            _struct.error, NotImplementedError) as e:
        raise ValueError(f"dataset file {path} is corrupt or truncated: "
                         f"{type(e).__name__}: {e}") from e
    missing = [n for n in FILE_FIELDS if n not in names]
    extra = sorted(n for n in names if n not in FILE_FIELDS)
    if missing or extra:
        hint = " (a format-1 file, padded: regenerate it)" if "valid" in names else ""
        raise ValueError(f"dataset file {path} does not match the format: arrays missing "
                         f"{missing or 'none'}, unexpected {extra or 'none'}{hint}")
    traj = _unpack(arrays, path)
    try:
        return traj.validate()
    except ValueError as e:
        raise ValueError(f"dataset file {path}: {e}") from e


# -------------------------------------------------------------------------- manifest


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


__all__ = [
    "ALL_DONE", "FIELDS", "FILE_FIELDS", "FORMAT_VERSION", "MANIFEST_NAME", "NO_SUBTASK",
    "PAD_VALUES", "Trajectories", "concat_trajectories", "config_from_json", "config_to_json",
    "dataset_entry", "dataset_path", "find_entry", "load_dataset", "load_npz",
    "manifest_path", "new_manifest", "pad_trajectories", "read_manifest", "save_npz",
    "validate_manifest", "write_manifest",
]
