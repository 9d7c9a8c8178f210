"""Progress for long jobs, through tqdm: bars with an ETA on stderr, drawn only where
stderr is a terminal, and log lines printed above them. Every layer's long loop (dataset
rounds, pretraining, few-shot and online chunks, video frames) draws its bar with
:func:`bar`; the CLI adds :func:`redrawing` and :func:`working` for single long calls.

In a run of several processes (:mod:`duskill_base.distributed`) only process 0 prints and
draws: the others run the same loops, and their lines would repeat its own."""

from __future__ import annotations

import contextlib
import sys
import threading
from typing import Iterator, Optional

import jax
from tqdm import tqdm


def silent() -> bool:
    """Whether this is a process other than 0 of a run of several. Asked of jax.distributed
    first, which starts no backend: a log line before the processes join must not."""
    return jax.distributed.is_initialized() and jax.process_index() != 0


def log(message: str) -> None:
    """Prints a line of a command's log above any progress bar (on process 0 alone)."""
    if silent():
        return
    tqdm.write(str(message), file=sys.stdout)
    sys.stdout.flush()


def bar(total: Optional[int] = None, desc: str = "", unit: str = "it", initial: int = 0,
        **kw) -> tqdm:
    """A tqdm progress bar on stderr with its ETA, drawn only where stderr is a terminal
    (``disable=None``), and on process 0 alone."""
    return tqdm(total=total, desc=desc, unit=unit, initial=initial,
                disable=True if silent() else None, dynamic_ncols=True, **kw)


@contextlib.contextmanager
def redrawing(every_s: float = 1.0) -> Iterator[None]:
    """Redraws every progress bar on the terminal every ``every_s`` seconds while the block
    runs, so that a bar waiting on one long device call (a compile, a jitted round of
    episodes) still shows its elapsed time. Nothing runs where stderr is no terminal."""
    if not sys.stderr.isatty():
        yield
        return
    stop = threading.Event()

    def tick():
        while not stop.wait(every_s):
            for b in list(getattr(tqdm, "_instances", ())):
                if not b.disable:
                    b.refresh()

    thread = threading.Thread(target=tick, daemon=True, name="progress-redraw")
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


@contextlib.contextmanager
def working(desc: str) -> Iterator[tqdm]:
    """A progress line for one long call whose progress the host cannot see (a jitted
    program): ``desc`` and the time elapsed (redrawn under :func:`redrawing`)."""
    with bar(desc=desc, bar_format="{desc} [{elapsed}]") as b:
        yield b


__all__ = ["bar", "log", "redrawing", "silent", "working"]
