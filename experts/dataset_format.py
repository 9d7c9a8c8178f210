"""The dataset file: :class:`Trajectories`, N padded expert trajectories, and their
``.npz`` file (one per dataset). The folder of a suite and its manifest are
:mod:`experts.manifest`.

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
``seeds``              (N,) u4          episode number of each trajectory (the integer
                                        its reset key is made from: see
                                        :mod:`experts.manifest`, "Episode keys")
``stages_completed``   (N,) i1          stages finished by the episode's end (0..4)
``max_steps``          () i4            T of the padded arrays (>= every L_i)
=====================  ===============  ================================================

With numpy alone, trajectory by trajectory::

    z = np.load("speed/level2/train.npz")
    actions = np.split(z["actions"], np.cumsum(z["lengths"])[:-1])            # (L_i, 4)
    observations = np.split(z["observations"], np.cumsum(z["lengths"] + 1)[:-1])  # (L_i+1, 80)

Writes are atomic (:func:`duskill_base.files.atomic_write`): a file is written to
``path + '.tmp-<pid>'`` in the same folder, fsynced and moved into place with
``os.replace``, so a reader never sees half a file.
"""

from __future__ import annotations

import os
import struct as _struct
import zipfile
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np
from flax import struct

from duskill_base.files import atomic_write, sha256_file
from envs.multistage import ACTION_SIZE, OBS_SIZE
from envs.tasks import DOMAINS, NUM_STAGES, SUBTASKS

FORMAT_VERSION = 2
"""Version of the file layout, recorded in the manifest: 2 stores each trajectory's own
steps; 1 padded every trajectory to T (refused, with a message to regenerate)."""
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
      seeds: (N,) uint32, episode number (its reset key: :mod:`experts.manifest`).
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


__all__ = [
    "ALL_DONE", "FIELDS", "FILE_FIELDS", "FORMAT_VERSION", "NO_SUBTASK", "PAD_VALUES",
    "Trajectories", "concat_trajectories", "load_npz", "pad_trajectories", "save_npz",
]
