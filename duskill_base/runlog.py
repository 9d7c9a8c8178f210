"""A training run's log as it goes: JSON lines and TensorBoard event files in the run folder.

:class:`RunLog` appends each row (a chunk's metrics) to ``log.jsonl`` and its scalars to
a TensorBoard event file (``events.out.tfevents.*``, written through tensorboardX's
record writer and protos), and flushes both before :meth:`RunLog.append` returns, so a
run killed at any point keeps every row that it logged; ``tensorboard --logdir <run
folder>`` shows the run while it goes on.

A run resumed from a checkpoint opens its log with the checkpoint's rows: ``log.jsonl`` is
rewritten to hold exactly those (a killed run may have logged chunks after its last
checkpoint), and a new event file starts with a TensorBoard purge marker (a
``SessionLog.START`` at step 0, which makes TensorBoard drop every earlier event of the
folder) followed by those rows' scalars again. So both logs of a resumed run read as those
of a run never stopped: no row twice, none missing. :func:`read_jsonl` and
:func:`read_scalars` read them back (the latter applying the purge markers as TensorBoard
does).

The event file is written synchronously: tensorboardX's ``SummaryWriter`` queues events
for a background thread, and its ``flush`` does not wait for that queue, so a kill right
after a flush can lose the chunk's scalars.
"""

from __future__ import annotations

import json
import math
import os
import struct
import time
from typing import Any, Callable, Iterable, Mapping, Optional

from duskill_base.files import write_text

LOG_NAME = "log.jsonl"
EVENTS_PREFIX = "events.out.tfevents."

Scalars = Callable[[Mapping[str, Any]], Mapping[str, float]]


def _json_line(row: Mapping[str, Any]) -> str:
    return json.dumps(row, default=str, separators=(",", ":")) + "\n"


def read_jsonl(path: str) -> list[dict]:
    """The rows of a JSON-lines file ([] where there is none). A last line cut off by a kill
    (no newline, or not JSON) is left out; a bad line before it raises ValueError naming
    the file and the line."""
    if not os.path.exists(path):
        return []
    with open(path, "rb") as f:
        lines = f.read().split(b"\n")
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            if i == len(lines) - 1:  # the last line, unterminated: a write cut off
                break
            raise ValueError(f"{path} line {i + 1} is not JSON ({e})") from None
    return rows


class RunLog:
    """The log of one run in ``folder``: ``log.jsonl`` and TensorBoard events.

    Args:
      folder: the run folder (created if missing).
      rows: the rows the run has already done (a resumed run's, from its checkpoint);
        ``log.jsonl`` is rewritten to hold exactly them, and their scalars are written
        again after a purge marker (see the module doc).
      scalars: ``row -> {tag: value}``, the TensorBoard scalars of a row.
      step: ``row -> int``, a row's TensorBoard step (``global_step``).
    """

    def __init__(self, folder: str, rows: Iterable[Mapping[str, Any]] = (), *,
                 scalars: Scalars, step: Callable[[Mapping[str, Any]], int]):
        from tensorboardX.event_file_writer import EventsWriter
        from tensorboardX.proto.event_pb2 import Event, SessionLog

        self.folder = folder
        self.path = os.path.join(folder, LOG_NAME)
        self._scalars, self._step = scalars, step
        os.makedirs(folder, exist_ok=True)
        rows = list(rows)
        write_text(self.path, "".join(_json_line(r) for r in rows))
        self._jsonl = open(self.path, "a", encoding="utf-8")
        # a name of its own (time in ns, pid) so that two writers of one second never share
        # a file; names sort in the order they were opened, as TensorBoard reads them
        self._events = EventsWriter(os.path.join(folder, "events"),
                                    f".{time.time_ns()}.{os.getpid()}")
        self._events.write_event(Event(wall_time=time.time(), step=0,
                                       session_log=SessionLog(status=SessionLog.START)))
        for r in rows:
            self._write_scalars(r)
        self._events.flush()

    def _write_scalars(self, row: Mapping[str, Any]) -> None:
        from tensorboardX.proto.event_pb2 import Event
        from tensorboardX.proto.summary_pb2 import Summary

        values = [Summary.Value(tag=tag, simple_value=float(v))
                  for tag, v in self._scalars(row).items() if v is not None]
        if values:
            self._events.write_event(Event(wall_time=time.time(), step=int(self._step(row)),
                                           summary=Summary(value=values)))

    def append(self, row: Mapping[str, Any]) -> None:
        """Appends ``row`` to both logs and flushes them."""
        self._jsonl.write(_json_line(row))
        self._jsonl.flush()
        self._write_scalars(row)
        self._events.flush()

    def close(self) -> None:
        self._jsonl.close()
        self._events.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_PLACE = frozenset({"step", "chunk", "wall_s"})


def mean_scalars(prefix: str, row: Mapping[str, Any], keys: Optional[Iterable[str]] = None
                 ) -> dict[str, float]:
    """``{prefix/key: mean}`` of a row's numeric values (numbers, or lists of numbers: one
    per run, averaged), for ``keys`` (default: every such value but the row's place and
    time, ``step``, ``chunk`` and ``wall_s``)."""
    out = {}
    for k in (row if keys is None else keys):
        v = row.get(k)
        if (keys is None and k in _PLACE) or isinstance(v, bool):
            continue
        vals = v if isinstance(v, list) else [v]
        if vals and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in vals):
            out[f"{prefix}/{k}"] = math.fsum(vals) / len(vals)
    return out


# ----------------------------------------------------------------------------- reading


def _masked_crc(data: bytes) -> int:
    from tensorboardX.crc32c import crc32c

    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def read_records(path: str) -> list[bytes]:
    """The TFRecord payloads of an event file; a last record cut off by a kill (short, or
    failing its CRC) ends the list."""
    out = []
    with open(path, "rb") as f:
        data = f.read()
    pos = 0
    while pos + 12 <= len(data):
        header = data[pos:pos + 8]
        (length,) = struct.unpack("<Q", header)
        (length_crc,) = struct.unpack("<I", data[pos + 8:pos + 12])
        end = pos + 12 + length + 4
        if length_crc != _masked_crc(header) or end > len(data):
            break
        payload = data[pos + 12:pos + 12 + length]
        (crc,) = struct.unpack("<I", data[end - 4:end])
        if crc != _masked_crc(payload):
            break
        out.append(payload)
        pos = end
    return out


def event_files(folder: str) -> list[str]:
    """The folder's event files in the order TensorBoard reads them (by name)."""
    return sorted(os.path.join(folder, f) for f in os.listdir(folder)
                  if f.startswith(EVENTS_PREFIX))


def read_scalars(folder: str) -> dict[str, list[tuple[int, float]]]:
    """``{tag: [(step, value), ...]}`` of the folder's event files as TensorBoard shows them:
    files in name order, and a ``SessionLog.START`` event at step s dropping every earlier
    point of step >= s."""
    from tensorboardX.proto.event_pb2 import Event, SessionLog

    out: dict[str, list[tuple[int, float]]] = {}
    for path in event_files(folder):
        for payload in read_records(path):
            ev = Event.FromString(payload)
            if ev.HasField("session_log") and ev.session_log.status == SessionLog.START:
                out = {t: [p for p in pts if p[0] < ev.step] for t, pts in out.items()}
            if ev.HasField("summary"):
                for v in ev.summary.value:
                    if v.HasField("simple_value"):
                        out.setdefault(v.tag, []).append((int(ev.step), float(v.simple_value)))
    return {t: pts for t, pts in out.items() if pts}


__all__ = ["LOG_NAME", "RunLog", "event_files", "mean_scalars", "read_jsonl", "read_records",
           "read_scalars"]
