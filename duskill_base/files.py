"""Files written the project's one way, atomically (a reader never sees half a file,
and a killed writer leaves the old file or none), and the JSON that records and
checkpoint metadata are kept in.

A file is written to ``path + '.tmp-<pid>'`` in the same folder, fsynced and moved into
place with ``os.replace``; the folder is fsynced after the rename.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Callable, Optional, Union


def sha256_file(path: Union[str, os.PathLike]) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def atomic_write(path: str, write: Callable[[Any], None], overwrite: bool) -> None:
    """Writes via ``write(fileobj)`` to ``path + '.tmp-<pid>'``, fsyncs, renames into place."""
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    fsync_folder(folder)  # make the rename itself durable


def fsync_folder(folder: str) -> None:
    """Flushes a folder's entries (a rename into it, say) to disk, where the OS allows."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_bytes(path: str, data: bytes, overwrite: bool = True) -> None:
    """Atomically writes ``data`` to ``path`` (the project's one way to write a result file)."""
    atomic_write(str(path), lambda f: f.write(data), overwrite)


def write_text(path: str, text: str, overwrite: bool = True) -> None:
    """Atomically writes UTF-8 ``text`` to ``path``."""
    write_bytes(path, text.encode("utf-8"), overwrite)


def jsonable(obj: Any) -> Any:
    """``obj`` as :func:`write_json` stores it (non-JSON values via ``str``), read back:
    plain dicts, lists, strings and numbers, for records and checkpoint metadata."""
    return json.loads(json.dumps(obj, default=str))


def write_json(path: str, obj: Any, overwrite: bool = True) -> None:
    """Atomically writes ``obj`` as indented JSON (non-JSON values via ``str``)."""
    write_text(path, json.dumps(obj, indent=1, default=str) + "\n", overwrite)


def read_json(path: Union[str, os.PathLike], remedy: str) -> Optional[dict]:
    """The JSON file at ``path``, or None where there is none; a corrupt one raises
    ValueError naming it and ``remedy`` (what the user should delete or redo)."""
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); {remedy}")


__all__ = ["atomic_write", "fsync_folder", "jsonable", "read_json", "sha256_file", "write_bytes", "write_json", "write_text"]
