"""Checked checkpoints: orbax checkpoints sealed with the digests of their files, and verified
before anything in them is read.

A sealed folder (a checkpoint step of :class:`Checkpoints`, or a tree saved by
:func:`save_tree`) holds ``digests.json``, written once orbax has finished writing it::

    {"format": "duskill-mjx-digests-v1",
     "files": {"state/manifest.ocdbt": {"sha256": "<64 hex>", "bytes": 113}, ...},
     "nonfinite": ["['params']['...']", ...],   # float arrays that held NaN or inf when saved
     "self_sha256": "<sha256 of the canonical JSON of files and nonfinite>"}

Loading verifies every listed file (present, same size, same sha256) and the record's own
digest, then restores, then checks that every float array which was finite when saved
still is. Each failure is a ValueError of one line naming the file: flipped bytes, a
truncated file, a deleted ``state/``, a checkpoint without ``digests.json`` (its save was
cut off by a kill, or it was written without digests). A step newer than the newest sealed
one is a save a kill interrupted: a run resumes from the sealed step
(:meth:`Checkpoints.resume_step`) and removes the newer ones once it has checked that the
checkpoint is its own (:meth:`Checkpoints.drop_unsealed`).

A step is sealed on a thread once orbax has written it, while the run goes on: the files
are read back once (about a second per GB), and loading reads them once more. A step's meta
names the format (``checkpoint_format``), so that a step a kill left unsealed is told
from one written without digests: the first is dropped on resume, the second refused.

In a run of several processes (:mod:`duskill_base.distributed`) every process makes the
same calls, and process 0 alone touches the folder: a save gathers the state onto the
hosts (:func:`duskill_base.lanes.to_host`) and process 0 writes and seals it, the others
waiting for its seal at the next save and at :meth:`Checkpoints.close`; process 0 reads,
verifies and restores, and the others get its steps and metas (JSON) and its arrays
(:func:`duskill_base.distributed.from_main`), placed as their target's. An error of
process 0 (a damaged file) is raised on every process with its message.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import threading
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from duskill_base import distributed
from duskill_base.files import jsonable, read_json, sha256_file, write_json
from duskill_base.lanes import to_host

SEAL = "digests.json"
SEAL_FORMAT = "duskill-mjx-digests-v1"
FORMAT_KEY = "checkpoint_format"  # in a Checkpoints step's meta: SEAL_FORMAT
# orbax on process 0 alone: its barriers then wait for no other process
ORBAX_ON_MAIN = ocp.options.MultiprocessingOptions(primary_host=0, active_processes={0})


def _listed(folder: str) -> list[str]:
    """Every file under ``folder`` ('/'-separated, relative), but the seal itself."""
    out = []
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames.sort()
        for f in sorted(filenames):
            rel = os.path.relpath(os.path.join(dirpath, f), folder).replace(os.sep, "/")
            if rel != SEAL:
                out.append(rel)
    return out


def _self_digest(files: dict, nonfinite: list) -> str:
    body = json.dumps({"files": files, "nonfinite": nonfinite}, sort_keys=True)
    return hashlib.sha256(body.encode()).hexdigest()


def _flat(tree) -> list[tuple[str, Any]]:
    return [(jax.tree_util.keystr(p), x) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]]


@jax.jit
def _all_finite(xs):
    return [jnp.all(jnp.isfinite(x)) for x in xs]


def _dtype(x):
    return x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype


def nonfinite_leaves(tree) -> list[str]:
    """The paths (``jax.tree_util.keystr``) of the float leaves holding a NaN or an inf."""
    floats = [(p, x) for p, x in _flat(tree) if jnp.issubdtype(_dtype(x), jnp.inexact)]
    if not floats:
        return []
    flags = to_host(_all_finite([x for _, x in floats]))
    return [p for (p, _), ok in zip(floats, flags) if not bool(ok)]


def seal(folder: str, nonfinite: list[str]) -> None:
    """Writes ``folder/digests.json`` for the files now in ``folder`` (see the module doc)."""
    files = {rel: {"sha256": sha256_file(os.path.join(folder, rel)),
                   "bytes": os.path.getsize(os.path.join(folder, rel))}
             for rel in _listed(folder)}
    write_json(os.path.join(folder, SEAL), {
        "format": SEAL_FORMAT, "files": files, "nonfinite": list(nonfinite),
        "self_sha256": _self_digest(files, list(nonfinite))})


def verify(folder: str, what: str = "checkpoint") -> dict:
    """Checks the files of a sealed ``folder`` against its ``digests.json``; returns the
    record. Raises ValueError, one line naming the file, for a missing seal or file, or one
    whose size or sha256 differs from the recorded."""
    path = os.path.join(folder, SEAL)
    if not os.path.isdir(folder):
        raise ValueError(f"{what} {folder} does not exist")
    if not os.path.exists(path):
        raise ValueError(f"{what} {folder} has no {SEAL} (its save was cut off, or it was "
                         "written without digests): it cannot be verified")
    rec = read_json(path, f"the {what} cannot be verified")
    files = rec.get("files") if isinstance(rec, dict) else None
    nonfinite = rec.get("nonfinite") if isinstance(rec, dict) else None
    if (not isinstance(rec, dict) or rec.get("format") != SEAL_FORMAT
            or not isinstance(files, dict)
            or not isinstance(nonfinite, list)
            or rec.get("self_sha256") != _self_digest(files, nonfinite)):
        raise ValueError(f"{path} is corrupt (its own digest or fields differ): the {what} "
                         "cannot be verified")
    missing = [rel for rel in files if not os.path.isfile(os.path.join(folder, rel))]
    if missing:
        more = f" and {len(missing) - 1} more of its files are" if len(missing) > 1 else " is"
        raise ValueError(f"{what} file {os.path.join(folder, missing[0])}{more} missing "
                         f"(listed in {path})")
    for rel, d in files.items():
        p = os.path.join(folder, rel)
        size = os.path.getsize(p)
        if size != d.get("bytes"):
            raise ValueError(f"{what} file {p} is truncated or altered: {size} bytes, "
                             f"{d.get('bytes')} when saved")
        if sha256_file(p) != d.get("sha256"):
            raise ValueError(f"{what} file {p} was modified: its sha256 differs from the "
                             f"one saved in {path}")
    return rec


def check_finite(tree, rec: dict, where: str) -> None:
    """Raises ValueError naming ``where`` if a float leaf of ``tree`` holds NaN or inf that
    was finite when saved (``rec``: the seal's record)."""
    bad = [p for p in nonfinite_leaves(tree) if p not in set(rec.get("nonfinite", ()))]
    if bad:
        more = f" and {len(bad) - 1} more arrays" if len(bad) > 1 else ""
        raise ValueError(f"{where} holds NaN or inf in {bad[0]}{more}, finite when saved")


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0][:200] if text else ''}"


def tree_digest(tree) -> str:
    """sha256 of a pytree's leaves: each one's path, dtype, shape and bytes (host copies;
    arrays spread over processes are gathered, so call it on every process)."""
    h = hashlib.sha256()
    for p, x in _flat(to_host(tree)):
        a = np.asarray(x)
        h.update(f"{p}|{a.dtype.str}|{a.shape}|".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def differences(saved: Any, now: Any, prefix: str = "") -> list[str]:
    """``"name: X there, Y here"`` for each value that differs between two JSON values."""
    if isinstance(saved, dict) and isinstance(now, dict):
        out = []
        for k in sorted(set(saved) | set(now), key=str):
            out += differences(saved.get(k), now.get(k), f"{prefix}.{k}" if prefix else str(k))
        return out
    if json.dumps(saved, sort_keys=True, default=str) == json.dumps(now, sort_keys=True,
                                                                      default=str):
        return []

    def short(v):
        s = json.dumps(v, default=str)
        return s if len(s) <= 60 else s[:57] + "..."

    return [f"{prefix or 'value'}: {short(saved)} there, {short(now)} here"]


def shown(diffs: list[str], most: int = 3) -> str:
    """The first ``most`` of :func:`differences`, joined, with a count of the rest."""
    return "; ".join(diffs[:most]) + (f"; and {len(diffs) - most} more" if len(diffs) > most
                                      else "")


def _several() -> bool:
    return jax.process_count() > 1


def _on_main(name: str, work: Callable[[], Any]) -> Any:
    """``work()`` on process 0 alone, its JSON-able result returned on every process (just
    ``work()`` in a run of one); its ValueError (a damaged file) or FileNotFoundError is
    raised on every process with its message (:func:`duskill_base.distributed.on_main`)."""
    return distributed.on_main(f"checkpoint {name}", work)


def _host_like(target):
    """Zeros of ``target``'s shapes and dtypes (arrays or ShapeDtypeStructs): numpy arrays,
    which orbax restores numpy arrays into."""
    return jax.tree.map(lambda t: np.zeros(t.shape, t.dtype), target)


def _check_like(tree, target, where: str) -> None:
    """Raises ValueError naming ``where`` if a restored leaf's shape or dtype is not its
    target's (the bytes that :func:`distributed.from_main` sends must match)."""
    for (p, x), (_, t) in zip(_flat(tree), _flat(target)):
        if np.shape(x) != tuple(t.shape) or np.asarray(x).dtype != np.dtype(t.dtype):
            raise ValueError(f"{where} holds {p} of shape {np.shape(x)} "
                             f"{np.asarray(x).dtype}, expected {tuple(t.shape)} {t.dtype}")


def _placed(host, target):
    """Process 0's restored arrays, sent to every process and placed as ``target``'s leaves
    are (a leaf without a placement goes to this process's default device)."""
    host = distributed.from_main(host)

    def place(x, t):
        sharding = getattr(t, "sharding", None)
        return jax.device_put(x, sharding) if sharding is not None else jnp.asarray(x)

    return jax.tree.map(place, host, target)



class Checkpoints:
    """Sealed orbax checkpoints in ``directory`` (one step folder each, the latest
    ``max_to_keep`` kept): each holds ``state`` (arrays) and ``meta`` (JSON). In a run of
    several processes, process 0 alone holds the orbax manager (see the module doc)."""

    def __init__(self, directory: str, max_to_keep: int = 2, create: bool = True):
        self.directory = os.path.abspath(directory)
        self._manager = None  # process 0's alone
        self._verified: dict[int, dict] = {}
        self._sealer: Optional[threading.Thread] = None
        self._seal_error: Optional[tuple[int, BaseException]] = None

        def open_manager():
            if not create and not os.path.isdir(self.directory):
                raise FileNotFoundError(f"no checkpoint folder {self.directory}")
            # made here: orbax refuses create=True with active_processes set
            os.makedirs(self.directory, exist_ok=True)
            self._manager = ocp.CheckpointManager(
                self.directory, options=ocp.CheckpointManagerOptions(
                    max_to_keep=max_to_keep, create=False,
                    multiprocessing_options=ORBAX_ON_MAIN))

        _on_main("open", open_manager)

    def step_dir(self, step: int) -> str:
        return os.path.join(self.directory, str(int(step)))

    def all_steps(self) -> list[int]:
        return _on_main("steps", self._all_steps)

    def sealed_steps(self) -> list[int]:
        return _on_main("sealed steps", self._sealed_steps)

    # The underscored methods below run on process 0 alone (inside _on_main's work).

    def _all_steps(self) -> list[int]:
        return sorted(int(s) for s in self._manager.all_steps())

    def _sealed_steps(self) -> list[int]:
        return [s for s in self._all_steps()
                if os.path.exists(os.path.join(self.step_dir(s), SEAL))]

    def _cut_off(self, step: int) -> bool:
        """Whether unsealed step ``step`` is a save of this class that a kill cut off before
        its seal (its meta names the format), not a checkpoint written without digests."""
        try:
            meta = self._manager.restore(int(step), args=ocp.args.Composite(
                meta=ocp.args.JsonRestore())).meta
        except Exception:  # a finalized step whose meta does not read: nothing to keep
            return True
        return isinstance(meta, dict) and meta.get(FORMAT_KEY) == SEAL_FORMAT

    def _unsealed(self) -> list[int]:
        """The steps newer than the newest sealed one (all of them where none is sealed)."""
        sealed = self._sealed_steps()
        return [s for s in self._all_steps() if not sealed or s > sealed[-1]]

    def resume_step(self) -> Optional[int]:
        """The newest sealed step (None: no checkpoint). Newer steps without a seal, saves a
        kill cut off, are left for :meth:`drop_unsealed` to remove once the run is checked.

        Raises:
          ValueError: a step without a seal that this class did not write (written
            without digests): it cannot be verified.
        """
        def newest():
            for s in self._unsealed():
                if not self._cut_off(s):
                    verify(self.step_dir(s))  # raises, naming the missing seal
            sealed = self._sealed_steps()
            return sealed[-1] if sealed else None

        return _on_main("resume step", newest)

    def drop_unsealed(self, log: Callable[[str], None] = print) -> None:
        """Removes the steps newer than the newest sealed one, so that the run goes on from
        that one and saves those steps again."""
        def drop():
            sealed = self._sealed_steps()
            for s in self._unsealed():
                log(f"checkpoint {self.step_dir(s)} has no {SEAL} (its save was cut off): "
                    "removed" + (f", resuming from step {sealed[-1]}" if sealed
                                 else ", starting afresh"))
                self._manager.delete(s)

        _on_main("drop unsealed", drop)

    def _verify(self, step: int) -> dict:
        if step not in self._verified:
            self._verified[step] = verify(self.step_dir(step))
        return self._verified[step]

    def save(self, step: int, state, meta: dict) -> None:
        """Saves step ``step`` and seals it once written, on a thread (orbax writes in the
        background, and the run goes on meanwhile); the next save or :meth:`close` waits
        for the seal. A kill before the seal leaves the step to be dropped on resume."""
        nonfinite = nonfinite_leaves(state)
        # a copy: orbax may write the JSON on its thread, after the caller's lists have grown
        meta = {**jsonable(meta), FORMAT_KEY: SEAL_FORMAT}
        if _several():  # every process takes part in the gather; process 0 writes
            state = to_host(state)
        self._join()
        if not distributed.is_main():
            return
        self._manager.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)))
        self._sealer = threading.Thread(target=self._seal_when_written, args=(step, nonfinite),
                                        name="checkpoint-seal", daemon=True)
        self._sealer.start()

    def _seal_when_written(self, step: int, nonfinite: list[str]) -> None:
        try:
            self._manager.wait_until_finished()
            seal(self.step_dir(step), nonfinite)
        except BaseException as e:  # raised in the thread that joins
            self._seal_error = (step, e)

    def _join(self) -> None:
        """Waits for the last save's seal (every process: process 0's), raising its error."""
        _on_main("seal", self._join_sealer)

    def _join_sealer(self) -> None:
        if self._sealer is not None:
            self._sealer.join()
            self._sealer = None
        if self._seal_error is not None:
            step, e = self._seal_error
            self._seal_error = None
            raise ValueError(f"checkpoint {self.step_dir(step)} could not be written and "
                             f"sealed ({_one_line(e)})") from e

    def meta(self, step: int) -> dict:
        """The verified ``meta`` of step ``step``."""
        def read():
            self._verify(step)
            try:
                return self._manager.restore(int(step), args=ocp.args.Composite(
                    meta=ocp.args.JsonRestore())).meta
            except Exception as e:  # verified files that orbax cannot read: one line
                raise ValueError(f"checkpoint {self.step_dir(step)} could not be read "
                                 f"({_one_line(e)})") from None

        return _on_main("meta", read)

    def restore(self, step: int, target):
        """The verified ``state`` of step ``step``, restored into ``target``'s structure
        (arrays or ShapeDtypeStructs) and checked for arrays no longer finite."""
        if not _several():
            return self._restore(step, target)
        host = {}

        def read():
            host["tree"] = self._restore(step, _host_like(target))
            _check_like(host["tree"], target, f"checkpoint {self.step_dir(step)}")

        _on_main("restore", read)
        return _placed(host.get("tree", _host_like(target)), target)

    def _restore(self, step: int, target):
        rec = self._verify(step)
        try:
            state = self._manager.restore(int(step), args=ocp.args.Composite(
                state=ocp.args.StandardRestore(target))).state
        except Exception as e:
            raise ValueError(f"checkpoint {self.step_dir(step)} could not be restored "
                             f"({_one_line(e)})") from None
        check_finite(state, rec, f"checkpoint {self.step_dir(step)}")
        return state

    def close(self) -> None:
        """Waits for the last save and its seal, and closes the manager."""
        try:
            self._join()
        finally:
            if self._manager is not None:
                self._manager.wait_until_finished()
                self._manager.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def save_tree(path: str, tree) -> None:
    """Saves a pytree of arrays to the folder ``path`` (orbax) and seals it; a folder there
    is replaced. In a run of several processes every process calls it, and process 0
    writes."""
    path = os.path.abspath(path)
    nonfinite = nonfinite_leaves(tree)
    if _several():
        tree = to_host(tree)

    def write():
        if os.path.exists(path):
            shutil.rmtree(path)
        with ocp.StandardCheckpointer(multiprocessing_options=ORBAX_ON_MAIN) as ckpt:
            ckpt.save(path, tree)
            ckpt.wait_until_finished()
        seal(path, nonfinite)

    _on_main("save tree", write)


def restore_tree(path: str, target, what: str = "checkpoint"):
    """The verified pytree of a :func:`save_tree` folder, in ``target``'s structure (read by
    process 0 in a run of several, and sent to the others)."""
    path = os.path.abspath(path)
    host = {}

    def read():
        rec = verify(path, what)
        into = _host_like(target) if _several() else target
        try:
            with ocp.StandardCheckpointer(multiprocessing_options=ORBAX_ON_MAIN) as ckpt:
                tree = ckpt.restore(path, into)
        except Exception as e:
            raise ValueError(f"{what} {path} could not be restored ({_one_line(e)})") from None
        check_finite(tree, rec, f"{what} {path}")
        if _several():
            _check_like(tree, target, f"{what} {path}")
        host["tree"] = tree

    _on_main("restore tree", read)
    if not _several():
        return host["tree"]
    return _placed(host.get("tree", _host_like(target)), target)


__all__ = ["Checkpoints", "ORBAX_ON_MAIN", "SEAL", "check_finite", "differences",
           "nonfinite_leaves", "restore_tree", "save_tree", "seal", "shown", "tree_digest",
           "verify"]
