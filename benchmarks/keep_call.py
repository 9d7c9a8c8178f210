"""Keeps one GPU call's results in the repository, right after the call: session 42's were
lost with its machine before anyone copied them out of the device tool's files folder.

    .venv/bin/python benchmarks/keep_call.py FILES_AT [--commit]

FILES_AT is the `run` reply's ``files_at``: what `benchmarks/gpu_session.sh` left under
``$OUT``. Every ``results.tgz`` in it (and ``results.N.tgz``, the earlier runs of a call
that ran the script twice; else ``partial.tgz``, a call cut short) is unpacked into its
own ``benchmarks/results/<card>_<commit>/callK/``, K the next free number, the layout of
the folders already there (``card.txt``, ``steps.txt``, ``log_*.txt``, ``t1/cells/...``).
``<card>`` is read from the call's ``card.txt`` (``h100``, ``h200``). ``<commit>`` is the
last commit of this checkout that changed the code (``train.tables.SOURCE_DIRS``), so that
the calls of one session land in one folder though README commits come between them; the
checkout has to be clean, and the records' ``source`` digests equal to its own (a
record's ``commit`` can lag, since the device machine's ``.git`` does), else nothing is
written; so is nothing where a run's files equal a ``callK`` kept already. A step's folder
(``t1/``, ``t2va/``, ...) whose files equal the same folder of an earlier ``callK`` (a
warm machine's later calls bring back what its earlier ones left in ``/tmp``) is not kept
twice: the call's ``carried.txt`` names the earlier copy.
``jaxcache_<card>.tgz`` (the compilation cache) goes to the git-ignored
``.jaxcache/<card>.tgz``, replacing an older one there: it is a cache, and the newer holds
the current code's programs. ``--commit`` commits the new folders.
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def git(checkout: str, *args: str) -> str:
    proc = subprocess.run(["git", "-C", checkout, *args], capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(f"git {' '.join(args)} in {checkout} failed: {proc.stderr.strip()}")
    return proc.stdout.strip()


def tarballs(files_at: str) -> list[str]:
    """The call's result tarballs in the order its runs made them: results.1.tgz,
    results.2.tgz, ..., then results.tgz (the last run, finished) or partial.tgz (the last
    run, cut short: a finished run deletes it)."""
    numbered = sorted((int(m.group(1)), p)
                      for p in glob.glob(os.path.join(files_at, "results.*.tgz"))
                      if (m := re.search(r"results\.(\d+)\.tgz$", p)))
    last = [os.path.join(files_at, f) for f in ("results.tgz", "partial.tgz")]
    return [p for _, p in numbered] + [p for p in last if os.path.isfile(p)]


def card_of(folder: str, tarball: str) -> str:
    """``h100`` / ``h200`` from the run's card.txt (nvidia-smi's name on its first line)."""
    path = os.path.join(folder, "card.txt")
    if not os.path.isfile(path):
        raise SystemExit(f"{tarball} has no r/card.txt: not a benchmarks/gpu_session.sh result")
    with open(path) as f:
        first = f.readline()
    m = re.search(r"\b([A-Z]\d{2,3})", first)  # "NVIDIA H100 80GB HBM3, 81559 MiB"
    if not m:
        raise SystemExit(f"{path}: no card name in its first line {first.strip()!r}")
    return m.group(1).lower()


def sources_of(folder: str) -> set[str]:
    """The ``source`` digests the run's records hold (table cells, online results)."""
    out = set()
    for path in glob.glob(os.path.join(folder, "**", "*.json"), recursive=True):
        try:
            with open(path) as f:
                rec = json.load(f)
        except (OSError, ValueError):
            continue
        if isinstance(rec, dict) and isinstance(rec.get("source"), str):
            out.add(rec["source"])
    return out


def tree_digest(folder: str, skip: frozenset[str] = frozenset()) -> str:
    """SHA-256 over every file's path (relative to ``folder``) and bytes, leaving out the
    top-level entries named in ``skip``."""
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(folder):
        if dirpath == folder:
            dirnames[:] = [d for d in dirnames if d not in skip]
            filenames = [f for f in filenames if f not in skip]
        dirnames.sort()
        for f in sorted(filenames):
            path = os.path.join(dirpath, f)
            with open(path, "rb") as fh:
                h.update(os.path.relpath(path, folder).encode() + b"\0" + fh.read() + b"\0")
    return h.hexdigest()


def first_copies(folder: str, earlier: list[tuple[str, str]]) -> dict[str, int]:
    """The top-level folders of ``folder`` whose files equal the same-named folder of one
    of ``earlier`` ((name, path) of callK folders, oldest first): {folder: the index in
    ``earlier`` of the first such callK}. Those before index j are what ``folder`` would
    carry after ``earlier[:j]`` alone."""
    out = {}
    for name in sorted(os.listdir(folder)):
        mine = os.path.join(folder, name)
        if not os.path.isdir(mine):
            continue
        digest = tree_digest(mine)
        for i, (_, kept) in enumerate(earlier):
            theirs = os.path.join(kept, name)
            if os.path.isdir(theirs) and tree_digest(theirs) == digest:
                out[name] = i
                break
    return out


def carried_text(dropped: dict[str, str]) -> str:
    """carried.txt's lines for ``dropped`` ({folder: the callK holding its files})."""
    return "".join(f"{name}/: the same files as {label}/{name}/\n"
                   for name, label in sorted(dropped.items()))


def kept_digest(folder: str, dropped: dict[str, str] | None = None) -> str:
    """A digest of what a callK folder holds once its carried folders are dropped:
    ``dropped`` None for a kept folder (read from its carried.txt), else the folders
    ``drop_carried`` would drop from ``folder`` ({folder: callK})."""
    if dropped is None:
        path, text = os.path.join(folder, "carried.txt"), ""
        if os.path.isfile(path):
            with open(path) as f:
                text = f.read()
        skip = frozenset({"carried.txt"})
    else:
        text, skip = carried_text(dropped), frozenset(dropped) | {"carried.txt"}
    return hashlib.sha256((tree_digest(folder, skip) + "\0" + text).encode()).hexdigest()


def drop_carried(folder: str, dropped: dict[str, str]) -> None:
    """Removes the folders of ``dropped`` ({folder: callK}) from ``folder`` and names them
    in ``folder/carried.txt``."""
    for name in dropped:
        shutil.rmtree(os.path.join(folder, name))
    if dropped:
        with open(os.path.join(folder, "carried.txt"), "w") as f:
            f.write(carried_text(dropped))


def kept_calls(base: str) -> list[tuple[str, str]]:
    """(name, path) of the callK folders under ``base``, in K's order."""
    found = [(int(m.group(1)), os.path.join(base, d)) for d in
             (os.listdir(base) if os.path.isdir(base) else [])
             if (m := re.fullmatch(r"call(\d+)", d))]
    return [(f"call{k}", path) for k, path in sorted(found)]


def prune_empty(folder: str) -> None:
    """Removes the empty folders gpu_session.sh makes for steps that did not run."""
    for dirpath, _, _ in sorted(os.walk(folder), key=lambda w: -len(w[0])):
        if dirpath != folder and not os.listdir(dirpath):
            os.rmdir(dirpath)


def main(argv: list[str] | None = None) -> list[str]:
    """Returns the folders written (relative to the checkout)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("files_at", help="the run reply's files_at folder")
    p.add_argument("--checkout", default=ROOT,
                   help="the checkout whose code the call carried (default: this one)")
    p.add_argument("--commit", action="store_true", help="git-commit the new folders")
    args = p.parse_args(argv)
    root = os.path.abspath(args.checkout)
    results = os.path.join(root, "benchmarks", "results")

    if not os.path.isdir(args.files_at):
        p.error(f"{args.files_at} is not a folder")
    found = tarballs(args.files_at)
    if not found:
        p.error(f"{args.files_at} holds no results.tgz, results.N.tgz or partial.tgz")
    if git(root, "status", "--porcelain", "--untracked-files=no"):
        p.error("this checkout has uncommitted changes: commit the code the call carried "
                "first, so that the folder's name is that code's commit")
    # imports jax: after the checks above
    from experts.dataset_format import write_bytes
    from train.tables import SOURCE_DIRS, source_digest
    commit = git(root, "log", "-1", "--format=%h", "--", *SOURCE_DIRS)
    here = source_digest(root)

    written = []
    with tempfile.TemporaryDirectory() as tmp:
        unpacked = []
        calls = {}  # base folder -> [(callK, folder)]: those kept, then this run's
        kept_digests = {}  # base folder -> [(callK folder, tree_digest, kept_digest)]
        for i, tgz in enumerate(found):  # unpack and check every one before writing any
            dest = os.path.join(tmp, str(i))
            try:
                with tarfile.open(tgz) as t:
                    for m in t.getmembers():  # plain files and folders under r/ alone
                        parts = m.name.split("/")
                        if (os.path.isabs(m.name) or ".." in parts or parts[0] != "r"
                                or not (m.isfile() or m.isdir())):
                            p.error(f"{tgz}: unexpected member {m.name!r}")
                    if hasattr(tarfile, "data_filter"):  # Python >= 3.11.4
                        t.extractall(dest, filter="data")
                    else:
                        t.extractall(dest)
            except (tarfile.TarError, OSError) as e:
                p.error(f"{tgz} is not a readable tarball: {e}")
            folder = os.path.join(dest, "r")
            if not os.path.isdir(folder):
                p.error(f"{tgz} has no r/ folder: not a benchmarks/gpu_session.sh result")
            other = sources_of(folder) - {here}
            if other:
                p.error(f"{tgz}: its records' source digest {sorted(other)} is not this "
                        f"checkout's {here}: check out the commit the call carried")
            card = card_of(folder, tgz)
            prune_empty(folder)
            base = os.path.join(results, f"{card}_{commit}")
            if base not in calls:
                calls[base] = kept_calls(base)
                kept_digests[base] = [(kept, tree_digest(kept), kept_digest(kept))
                                      for _, kept in calls[base]]
            # Kept already: as it came (the folders kept before drop_carried existed hold
            # their carried folders), or as it would have been kept after those before.
            raw = tree_digest(folder)
            firsts = first_copies(folder, calls[base])
            for j, (kept, digest, reduced) in enumerate(kept_digests[base]):
                before = {n: calls[base][i][0] for n, i in firsts.items() if i < j}
                if raw == digest or reduced == kept_digest(folder, before):
                    p.error(f"{tgz} is kept already, as {os.path.relpath(kept, root)}")
            drop_carried(folder, {n: calls[base][i][0] for n, i in firsts.items()})
            k = 1  # the next free K: not on disk, nor taken by an earlier tarball here
            while os.path.exists(os.path.join(base, f"call{k}")) or any(
                    n == f"call{k}" for n, _ in calls[base]):
                k += 1
            name = f"call{k}"
            calls[base].append((name, folder))
            unpacked.append((tgz, folder, os.path.join(base, name)))
        for tgz, folder, dest in unpacked:
            os.makedirs(os.path.dirname(dest), exist_ok=True)
            shutil.move(folder, dest)
            written.append(os.path.relpath(dest, root))
            print(f"{os.path.basename(tgz)} -> {written[-1]}")
    for cache in glob.glob(os.path.join(args.files_at, "jaxcache_*.tgz")):
        kept = os.path.join(root, ".jaxcache", os.path.basename(cache)[len("jaxcache_"):])
        with open(cache, "rb") as f:  # at most 15 MiB (gpu_session.sh)
            write_bytes(kept, f.read())
        print(f"{os.path.basename(cache)} -> {os.path.relpath(kept, root)} (git-ignored)")
    if args.commit:
        git(root, "add", "--", *written)
        git(root, "commit", "-q", "-m", f"GPU call results kept: {', '.join(written)}",
            "--", *written)
        print(f"committed as {git(root, 'rev-parse', '--short', 'HEAD')}")
    return written


if __name__ == "__main__":
    sys.path.insert(0, ROOT)
    main()
