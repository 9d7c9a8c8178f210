"""On-device circular replay buffer: a pytree that lives in the training state.

The buffer holds any pytree of rows (e.g. a SAC ``Transition``); every leaf has a leading
``capacity`` axis. Inserting n rows writes them at ``insert, insert + 1, ...`` modulo the
capacity (the oldest rows are overwritten once it is full); sampling draws uniformly, with
replacement, among the rows written so far only. All functions are pure and jittable and
vmap over a leading run axis (each run its own buffer).

Shapes: C = capacity, n = rows inserted at once (n <= C), B = sample batch size, W = rows
per window (:func:`sample_windows`; W = 1 draws single rows).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from duskill_mjx.config import is_positive_int


@struct.dataclass
class ReplayState:
    """Attributes:
      data: pytree of (C, ...) arrays, the rows (unwritten rows are zeros).
      insert: () int32, index the next row goes to, in [0, C).
      size: () int32, rows written so far, capped at C.
    """

    data: Any
    insert: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]


def init(capacity: int, example: Any) -> ReplayState:
    """An empty buffer for rows shaped like ``example`` (a pytree of per-row arrays).

    Raises:
      ValueError: capacity is not an int >= 1, or ``example`` has no array leaves.
    """
    if not is_positive_int(capacity):
        raise ValueError(f"replay capacity must be an int >= 1, got {capacity!r}")
    if not jax.tree.leaves(example):
        raise ValueError("replay example row has no array leaves")
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype),
                        example)
    return ReplayState(data=data, insert=jnp.int32(0), size=jnp.int32(0))


def insert(state: ReplayState, rows: Any) -> ReplayState:
    """Writes the n rows of ``rows`` (leaves (n, ...)) after the last written one, wrapping.

    Raises:
      ValueError: n > capacity (rows would overwrite each other), or leaves disagree on n.
    """
    ns = {x.shape[0] for x in jax.tree.leaves(rows)}
    if len(ns) != 1:
        raise ValueError(f"replay insert: leaves have different row counts {sorted(ns)}")
    n = ns.pop()
    cap = state.capacity
    if n > cap:
        raise ValueError(f"replay insert: {n} rows do not fit a buffer of capacity {cap}")
    idx = (state.insert + jnp.arange(n, dtype=jnp.int32)) % cap
    data = jax.tree.map(lambda buf, x: buf.at[idx].set(x.astype(buf.dtype)), state.data, rows)
    return ReplayState(data=data, insert=(state.insert + n) % cap,
                       size=jnp.minimum(state.size + n, cap).astype(jnp.int32))


def sample_windows(state: ReplayState, key: jax.Array, batch_size: int, window: int,
                   stride: int):
    """``batch_size`` windows of ``window`` rows: a row drawn uniformly with replacement from
    the written rows (the same rows for the same key, whatever the window), then the rows
    ``stride``, 2 ``stride``, ... inserts after it (with ``stride`` rows inserted at once,
    one per env, the same env's next rows).

    Rows 0..size-1 are the written ones (writes start at 0 and wrap only once full). An
    empty buffer gives copies of row 0 (zeros): callers start updates only after enough
    rows are in (SAC's ``learning_starts``).

    Returns (rows: the pytree with (B, W, ...) leaves, column 0 the drawn rows; valid:
    (B, W) bool, row k written after column 0's and not yet overwritten; rows not valid
    are copies of whatever the buffer holds there).
    """
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))
    cap = state.capacity
    offsets = stride * jnp.arange(window, dtype=jnp.int32)
    # insertion order: position 0 is the oldest row held (row 0 until the buffer wraps)
    start = jnp.where(state.size == cap, state.insert, 0)
    pos = (idx - start) % cap
    valid = pos[:, None] + offsets[None, :] < state.size
    rows = (idx[:, None] + offsets[None, :]) % cap
    return jax.tree.map(lambda buf: buf[rows], state.data), valid


__all__ = ["ReplayState", "init", "insert", "sample_windows"]
