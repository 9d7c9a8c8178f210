"""Which code made a result: the checkout's commit and a digest of its source files, taken
once per process and written into every record.

A record holds ``commit`` (the checkout's short hash, with ``-dirty`` where tracked files
differ from it) and ``source`` (12 hex digits of SHA-256 over the code and MJCF files). A
copy of a checkout whose ``.git`` lags its files names the wrong commit, so the digest is
what identifies the code: ``python -c "from duskill_base.provenance import source_digest;
print(source_digest())"`` in a checkout of the right commit prints the record's.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
from typing import Optional

# The checkout's root (this file is duskill_base/provenance.py in it): where git_commit asks
# git and source_digest reads the code
CHECKOUT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The folders whose files make a result (the library, its layers below and the entry
# points) and which of their files count: the code and the MJCF assets
SOURCE_DIRS = ("duskill_base", "envs", "experts", "duskill_mjx", "train")
SOURCE_SUFFIXES = (".py", ".xml")


def git_commit(root: Optional[str] = None) -> Optional[str]:
    """The checkout's short commit, with "-dirty" appended where tracked files differ from
    it (the code that ran is then not that commit's); None outside a checkout."""
    root = root or CHECKOUT

    def git(*args):
        return subprocess.run(["git", "-C", root, *args], capture_output=True, text=True,
                              timeout=5).stdout.strip()

    try:
        commit = git("rev-parse", "--short", "HEAD") or None
        if commit and git("status", "--porcelain", "--untracked-files=no"):
            commit += "-dirty"
        return commit
    except (OSError, subprocess.SubprocessError):  # no git, or not a checkout
        return None


def source_digest(root: Optional[str] = None) -> str:
    """The first 12 hex digits of SHA-256 over every SOURCE_SUFFIXES file under SOURCE_DIRS
    of ``root`` (default: this checkout), by its path relative to ``root`` and its bytes, in
    sorted order."""
    root = root or CHECKOUT
    h = hashlib.sha256()
    for top in SOURCE_DIRS:
        for dirpath, dirnames, filenames in os.walk(os.path.join(root, top)):
            dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
            for f in sorted(filenames):
                if f.endswith(SOURCE_SUFFIXES):
                    path = os.path.join(dirpath, f)
                    rel = os.path.relpath(path, root).replace(os.sep, "/")
                    with open(path, "rb") as fh:
                        data = fh.read()
                    h.update(f"{rel}\0{len(data)}\0".encode() + data)
    return h.hexdigest()[:12]


_LOADED: Optional[tuple[Optional[str], str]] = None


def loaded_code() -> tuple[Optional[str], str]:
    """(commit, source digest) of the code this process runs, taken at the first call and
    kept: asked at the end of a run instead, they would name a commit made in the checkout
    while the run was going. Entry points call it once at start (``train.cli.main`` does)."""
    global _LOADED
    if _LOADED is None:
        _LOADED = (git_commit(), source_digest())
    return _LOADED


__all__ = ["CHECKOUT", "SOURCE_DIRS", "SOURCE_SUFFIXES", "git_commit", "loaded_code",
           "source_digest"]
