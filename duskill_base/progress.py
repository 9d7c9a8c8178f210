"""Progress for long jobs, through tqdm: bars with an ETA on stderr, drawn only where
stderr is a terminal, and log lines printed above them. Every layer's long loop (dataset
rounds, pretraining, few-shot and online chunks, video frames) draws its bar with
:func:`bar`; the CLI adds :func:`redrawing` and :func:`working` for single long calls."""

from __future__ import annotations

import contextlib
import sys
import threading
from typing import Iterator, Optional

from tqdm import tqdm


def log(message: str) -> None:
    """Prints a line of a command's log above any progress bar."""
    tqdm.write(str(message), file=sys.stdout)
    sys.stdout.flush()


def bar(total: Optional[int] = None, desc: str = "", unit: str = "it", initial: int = 0,
        **kw) -> tqdm:
    """A tqdm progress bar on stderr with its ETA, drawn only where stderr is a terminal
    (``disable=None``)."""
    return tqdm(total=total, desc=desc, unit=unit, initial=initial, disable=None,
                dynamic_ncols=True, **kw)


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


__all__ = ["bar", "log", "redrawing", "working"]
