"""Sub-tasks, task sequences and the per-lane environment parameters.

A *task* is an ordered sequence of the four distinct sub-tasks, e.g.
``puck-door-button-drawer``. Together with a domain type and one omega per stage it
forms :class:`EnvParams`, a pytree of jax arrays: ``jax.vmap`` over a batch of them
gives every lane its own task and domain in one compiled program.
"""

from __future__ import annotations

import itertools
from typing import Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

SUBTASKS: tuple[str, ...] = ("puck", "drawer", "button", "door")
"""Sub-task names; a sub-task's id is its index here."""

DOMAINS: tuple[str, ...] = ("speed", "energy", "wind")
"""Domain types; a domain's id is its index here."""

NUM_STAGES = 4
OMEGA_MIN = 0.0
OMEGA_MAX = 8.0

ALL_SEQUENCES: tuple[str, ...] = tuple(
    "-".join(p) for p in itertools.permutations(SUBTASKS)
)
"""All 24 orders of the four sub-tasks."""

SequenceLike = Union[str, Sequence[str], Sequence[int]]
OmegaLike = Union[float, Sequence[float], np.ndarray]


@struct.dataclass
class EnvParams:
    """Per-lane task and domain; every field is a jax array (batch dims lead).

    Attributes:
      sequence: (..., 4) int32, sub-task id of each stage (see ``SUBTASKS``).
      domain: (...,) int32, domain id (see ``DOMAINS``).
      omega: (..., 4) float32, domain parameter of each stage, in [0, 8].
    """

    sequence: jax.Array
    domain: jax.Array
    omega: jax.Array


def parse_sequence(sequence: SequenceLike) -> tuple[int, ...]:
    """Turns ``'puck-door-button-drawer'`` (or names, or ids) into 4 sub-task ids.

    Raises:
      ValueError: unknown or repeated sub-task, or not exactly four of them.
      TypeError: a sequence that is neither a string nor a list of names or ids.
    """
    if isinstance(sequence, str):
        items: list = [s.strip() for s in sequence.split("-")]
    elif isinstance(sequence, np.ndarray):
        items = sequence.tolist() if sequence.ndim == 1 else [sequence.tolist()]
    elif hasattr(sequence, "__iter__") and not isinstance(sequence, (bytes, dict)):
        items = list(sequence)
    else:
        raise TypeError(
            f"sequence must be a string like 'puck-drawer-button-door' or a list of four "
            f"sub-task names or ids, got {sequence!r}"
        )
    ids = []
    for item in items:
        if isinstance(item, (int, np.integer)) and not isinstance(item, bool):
            if not 0 <= int(item) < len(SUBTASKS):
                raise ValueError(
                    f"unknown sub-task id {item!r} in sequence {sequence!r}; "
                    f"ids are 0..{len(SUBTASKS) - 1} for {SUBTASKS}"
                )
            ids.append(int(item))
        elif isinstance(item, str) and item in SUBTASKS:
            ids.append(SUBTASKS.index(item))
        else:
            raise ValueError(
                f"unknown sub-task {item!r} in sequence {sequence!r}; "
                f"known sub-tasks: {', '.join(SUBTASKS)}"
            )
    if len(ids) != NUM_STAGES:
        raise ValueError(
            f"sequence {sequence!r} has {len(ids)} sub-tasks; a task is an order of "
            f"all {NUM_STAGES}: {', '.join(SUBTASKS)}"
        )
    if len(set(ids)) != NUM_STAGES:
        repeated = sorted({SUBTASKS[i] for i in ids if ids.count(i) > 1})
        raise ValueError(
            f"sequence {sequence!r} repeats sub-task(s) {', '.join(repeated)}; "
            "each of the four sub-tasks appears exactly once"
        )
    return tuple(ids)


def sequence_name(ids: Sequence[int]) -> str:
    """The inverse of :func:`parse_sequence`: ``(0, 3, 2, 1) -> 'puck-door-button-drawer'``."""
    return "-".join(SUBTASKS[int(i)] for i in ids)


def parse_domain(domain: Union[str, int]) -> int:
    """Domain name or id -> id. Raises ValueError for an unknown domain."""
    if isinstance(domain, str) and domain in DOMAINS:
        return DOMAINS.index(domain)
    if isinstance(domain, (int, np.integer)) and not isinstance(domain, bool):
        if 0 <= int(domain) < len(DOMAINS):
            return int(domain)
    raise ValueError(f"unknown domain {domain!r}; known domains: {', '.join(DOMAINS)}")


def parse_omega(omega: OmegaLike) -> tuple[float, ...]:
    """omega for the four stages: one number (used for all) or four, each in [0, 8].

    Accepts the paper's ``'2-6-2-6'`` notation too (a value's own minus sign included, as
    in ``'-1'``, which is then out of range).

    Raises:
      TypeError: omega is no number, string or list of numbers (a bool is no number).
      ValueError: a string that is no number or 'a-b-c-d', a value outside [0, 8], or a
        count other than 1 or 4.
    """
    if isinstance(omega, str):
        try:
            values = [float(omega)]  # one number ('4', '-1', '1e-3')
        except ValueError:
            values = [_parse_omega_value(v, omega) for v in _omega_tokens(omega)]
    else:
        items = list(omega) if isinstance(omega, (list, tuple)) else [omega]
        for v in items:
            if isinstance(v, (bool, np.bool_)) or v is None or isinstance(v, (str, bytes)):
                raise TypeError(f"omega must be a number in [{OMEGA_MIN:g}, {OMEGA_MAX:g}], "
                                f"four of them or 'a-b-c-d', got {omega!r}")
        try:
            arr = np.asarray(omega, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError(f"omega must be a number in [{OMEGA_MIN:g}, {OMEGA_MAX:g}], four "
                            f"of them or 'a-b-c-d', got {omega!r}") from None
        if np.asarray(omega).dtype == bool:
            raise TypeError(f"omega must be a number in [{OMEGA_MIN:g}, {OMEGA_MAX:g}], not a "
                            f"bool, got {omega!r}")
        if arr.ndim == 0:
            values = [float(arr)]
        elif arr.ndim == 1:
            values = [float(v) for v in arr]
        else:
            raise ValueError(f"omega must be a float or {NUM_STAGES} floats, got shape {arr.shape}")
    if len(values) not in (1, NUM_STAGES):
        raise ValueError(
            f"omega {omega!r} has {len(values)} values; give one or {NUM_STAGES} (one per stage)"
        )
    for v in values:
        if not np.isfinite(v) or not OMEGA_MIN <= v <= OMEGA_MAX:
            where = f" in {omega!r}" if len(values) > 1 else ""
            raise ValueError(f"omega {v:g}{where} is outside the range "
                             f"[{OMEGA_MIN:g}, {OMEGA_MAX:g}]")
    return tuple(values) * (NUM_STAGES // len(values))


def _omega_tokens(text: str) -> list[str]:
    """'2-6-2-6' -> ['2', '6', '2', '6']; a minus after a separator (or at the start) is
    the value's sign: '-1' -> ['-1'], '2--1-3-4' -> ['2', '-1', '3', '4']."""
    parts, out, sign = text.split("-"), [], ""
    for i, part in enumerate(parts):
        if part.strip() == "" and i < len(parts) - 1 and not sign:
            sign = "-"  # an empty part before another: the next value is negative
            continue
        out.append(sign + part.strip())
        sign = ""
    return out


def _parse_omega_value(token: str, omega: str) -> float:
    try:
        return float(token)
    except ValueError:
        raise ValueError(f"omega {omega!r} is not a number or 'a-b-c-d' "
                         f"(numbers in [{OMEGA_MIN:g}, {OMEGA_MAX:g}])") from None


def make_params(
    sequence: SequenceLike = "puck-drawer-button-door",
    domain: Union[str, int] = "speed",
    omega: OmegaLike = 4.0,
) -> EnvParams:
    """Validated :class:`EnvParams` for one lane (host-side; raises before any tracing)."""
    return EnvParams(
        sequence=jnp.asarray(parse_sequence(sequence), dtype=jnp.int32),
        domain=jnp.asarray(parse_domain(domain), dtype=jnp.int32),
        omega=jnp.asarray(parse_omega(omega), dtype=jnp.float32),
    )


def stack_params(params: Sequence[EnvParams]) -> EnvParams:
    """Stacks single-lane params into a batch (leading axis = lane)."""
    if not params:
        raise ValueError("stack_params needs at least one EnvParams")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params)


def check_params(params: EnvParams) -> None:
    """Validates a (possibly batched) concrete EnvParams; raises ValueError naming the value."""
    seq = np.asarray(params.sequence)
    dom = np.asarray(params.domain)
    om = np.asarray(params.omega)
    if seq.shape[-1:] != (NUM_STAGES,) or om.shape[-1:] != (NUM_STAGES,):
        raise ValueError(
            f"EnvParams.sequence and .omega need a last axis of {NUM_STAGES}; "
            f"got {seq.shape} and {om.shape}"
        )
    if seq.shape[:-1] != dom.shape or om.shape[:-1] != dom.shape:
        raise ValueError(
            f"EnvParams batch shapes disagree: sequence {seq.shape}, domain {dom.shape}, "
            f"omega {om.shape}"
        )
    for row in seq.reshape(-1, NUM_STAGES):
        parse_sequence([int(i) for i in row])
    for d in dom.reshape(-1):
        parse_domain(int(d))
    bad = om[~((om >= OMEGA_MIN) & (om <= OMEGA_MAX))]
    if bad.size:
        raise ValueError(f"omega value {float(bad[0]):g} is outside the range "
                         f"[{OMEGA_MIN:g}, {OMEGA_MAX:g}]")
