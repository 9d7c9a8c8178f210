"""What every ``duskill-mjx`` command shares: the parser whose errors are one line, the
value types of its flags, the checks of output folders made before any work, one-line
errors that name the flag (progress bars are :mod:`duskill_base.progress`'s).

Conventions of the flags:

- a flag is plural exactly when it takes several values (``--domains speed wind``,
  ``--domain speed``);
- counts are whole numbers and accept what help shows, scientific notation included
  (``--steps 1e5``); a count is never 0 to mean a default: every default is a value, or
  written in help ("default: the method's");
- a phase's own counts are named after it where a command has several phases
  (``--pretrain-steps``, ``--pretrain-chunk``, ``--fewshot-steps``, ``--env-steps``), and
  plain (``--steps``, ``--chunk``) where it has one;
- ``--out`` is always a folder; a command writes its named files into it and refuses to
  replace any of them unless ``--overwrite`` is given (for a run folder that resumes,
  ``--overwrite`` starts the run afresh).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import shutil
from typing import Mapping, Optional

SEED_LIMIT = 2**31  # --seed is in [0, 2**31): the datasets' and PRNGKey's range
COUNT_LIMIT = 2**31 - 1  # counts feed int32 step counters
PIXEL_LIMIT = 4096  # --height / --width of a picture

# file name endings that name a file, not a folder: an --out ending in one is refused
_FILE_ENDINGS = (".png", ".jpg", ".jpeg", ".gif", ".bmp", ".webp", ".tif", ".tiff", ".json",
                 ".jsonl", ".csv", ".md", ".npz", ".txt", ".pdf", ".svg")


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr (exit status 2), and
    which reads a negative number in scientific notation (``--lr -1e-3``) as a value, as
    argparse reads ``-1`` and ``-0.5``."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(
            r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|nan)$")

    def error(self, message: str):
        message = message.replace("argument ", "", 1) if message.startswith("argument ") \
            else message
        self.exit(2, f"error: {message} (see `{self.prog} --help`)\n")


def fail(message: str):
    """Ends the command with a one-line ``error: ...`` (exit status 1)."""
    raise SystemExit(f"error: {' '.join(str(message).split())}")


@contextlib.contextmanager
def flag_errors(prefix: str = "", names: Optional[Mapping[str, str]] = None):
    """Turns a library's ValueError, FileNotFoundError or FileExistsError raised inside
    into a one-line error: ``prefix`` first (e.g. ``--omega '-1'``), and each internal name
    of ``names`` (e.g. ``PretrainConfig.steps``) replaced by the flag it came from."""
    try:
        yield
    except (ValueError, TypeError, FileNotFoundError, FileExistsError) as e:
        text = str(e)
        for internal, flag in sorted((names or {}).items(), key=lambda kv: -len(kv[0])):
            text = text.replace(internal, flag)
        fail(f"{prefix}: {text}" if prefix else text)


# ---- value types --------------------------------------------------------------------------

def _whole(text: str) -> int:
    """An int from '100000', '1e5', '1_000' or '2.0'; ValueError otherwise."""
    try:
        return int(text)
    except ValueError:
        pass
    value = float(text)  # ValueError for no number
    if not math.isfinite(value) or value != int(value):
        raise ValueError(text)
    return int(value)


def count(minimum: int = 1, maximum: int = COUNT_LIMIT):
    """An argparse type: a whole number in [minimum, maximum], scientific notation
    accepted (``1e5``)."""
    def parse(text: str) -> int:
        try:
            value = _whole(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if not minimum <= value <= maximum:
            bound = f">= {minimum}" if maximum == COUNT_LIMIT else f"in [{minimum}, {maximum}]"
            raise argparse.ArgumentTypeError(f"{text!r} is out of range: it must be {bound}")
        return value
    parse.__name__ = "count"
    return parse


def integer(text: str) -> int:
    """An argparse type: a whole number (``1e3`` accepted), its range the command's to
    check."""
    return count(-COUNT_LIMIT)(text)


def seed(text: str) -> int:
    """An argparse type: a PRNG seed, a whole number in [0, 2**31)."""
    return count(0, SEED_LIMIT - 1)(text)


def pixels(text: str) -> int:
    """An argparse type: a picture's height or width in pixels, in [1, 4096]."""
    return count(1, PIXEL_LIMIT)(text)


def positive(maximum: float = math.inf):
    """An argparse type: a finite number > 0 (and <= ``maximum``)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not (math.isfinite(value) and 0 < value <= maximum):
            bound = "> 0" if maximum == math.inf else f"in (0, {maximum:g}]"
            raise argparse.ArgumentTypeError(f"{text!r} is out of range: it must be {bound}")
        return value
    parse.__name__ = "number"
    return parse


def lower(text: str) -> str:
    """An argparse type for names matched case-insensitively (methods)."""
    return text.lower()


# ---- output folders -----------------------------------------------------------------------

def check_folder(flag: str, path: str) -> None:
    """Refuses an output folder that is a file, or whose name ends like a file's
    (``--out x.jpg``: the command writes its own files into the folder)."""
    if os.path.isfile(path):
        fail(f"{flag} {path!r} is a file; {flag} is a folder to write into")
    if path.lower().endswith(_FILE_ENDINGS):
        fail(f"{flag} {path!r} names a file; {flag} is a folder that the command writes its "
             "own files into")


def check_outputs(flag: str, folder: str, names, overwrite: bool) -> list[str]:
    """Checks ``folder`` (:func:`check_folder`) and that none of its files ``names`` exists
    unless ``overwrite``; returns their paths. Called before any work."""
    check_folder(flag, folder)
    paths = [os.path.join(folder, n) for n in names]
    for p in paths:
        if os.path.isdir(p):
            fail(f"{flag} {folder!r}: {p} is a folder; choose another {flag}")
        if os.path.exists(p) and not overwrite:
            fail(f"{flag} {folder!r}: {p} exists; pass --overwrite to replace it")
    return paths


def is_empty(folder: str) -> bool:
    return not (os.path.isdir(folder) and os.listdir(folder))


def remove_run(folder: str) -> None:
    """Deletes a run folder that :func:`check_folder` and the command have checked is one
    of its own runs (``--overwrite``: start afresh)."""
    if os.path.isdir(folder):
        shutil.rmtree(folder)


def check_data(data: str, needs, asked: str) -> dict:
    """Reads the dataset root ``data`` and checks that its manifest lists every dataset of
    ``needs`` ((domain, level, split, target name or None), ...); ``asked`` names the flags
    that asked for them (e.g. ``--domains speed --levels level1``). Returns the manifest."""
    from experts.manifest import find_entry, read_manifest

    with flag_errors(f"--data {data!r}"):
        manifest = read_manifest(data)
    for domain, level, split, target in needs:
        try:
            find_entry(manifest, domain, level, split, target)
        except ValueError as e:
            fail(f"--data {data!r} lacks a dataset that {asked} needs: {e}")
    return manifest


__all__ = ["COUNT_LIMIT", "PIXEL_LIMIT", "Parser", "SEED_LIMIT", "check_data",
           "check_folder", "check_outputs", "count", "fail", "flag_errors", "integer",
           "is_empty", "lower", "pixels", "positive", "remove_run", "seed"]
