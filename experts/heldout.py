"""Held-out target configurations: few-shot targets that no dataset of the suite contains,
and the shifted configurations of a target whose one stage's omega is swept.

Two kinds of held-out targets per level (:data:`KINDS`), each adapted from its own few-shot
set (expert demonstrations generated as the suite's few-shot sets are, through
:class:`experts.datasets.SuiteRequest`'s ``fewshot_targets``):

* ``odd_omega``: each of the level's few-shot targets (:mod:`experts.suite`, same order)
  with every omega moved to an odd one (:data:`ODD_OMEGA`): 0 -> 1, 2 -> 3, 4 -> 5,
  6 -> 7 and 8 -> 7 (8 + 1 is outside [0, 8]). The suite's omegas are all even, so no
  dataset holds a stage at any of these.
* ``unseen_order``: the 15 of the 24 sub-task orders that no dataset uses
  (:data:`UNSEEN_ORDERS`; the suite uses 9: its 6 source orders and its 3 target orders),
  the i-th of them (in ``envs.ALL_SEQUENCES`` order) at the omegas of the level's
  (i mod n)-th few-shot target (n targets), so that only the order is new. A subset of the
  orders keeps each order's own omegas.
"""

from __future__ import annotations

from collections.abc import Iterable

from envs.tasks import ALL_SEQUENCES, NUM_STAGES, parse_omega, parse_sequence, sequence_name
from experts import suite

KINDS: tuple[str, ...] = ("odd_omega", "unseen_order")

ODD_OMEGA: dict[float, float] = {0.0: 1.0, 2.0: 3.0, 4.0: 5.0, 6.0: 7.0, 8.0: 7.0}
"""Each of the suite's (even) omegas -> the odd one a held-out target has in its place."""

SUITE_ORDERS: tuple[str, ...] = suite.all_sequences()
"""The 9 orders some dataset of the suite holds (source and target), in table order."""

UNSEEN_ORDERS: tuple[str, ...] = tuple(s for s in ALL_SEQUENCES if s not in SUITE_ORDERS)
"""The 15 orders no dataset holds, in ``envs.ALL_SEQUENCES`` order."""


def odd_omega(omega: float) -> float:
    """The held-out (odd) omega of one of the suite's omegas (:data:`ODD_OMEGA`).

    Raises:
      ValueError: ``omega`` is not one of the suite's omegas 0, 2, 4, 6, 8.
    """
    w = float(omega)
    if w not in ODD_OMEGA:
        raise ValueError(f"omega {omega!r} is not one of the suite's omegas "
                         f"({', '.join(f'{v:g}' for v in ODD_OMEGA)})")
    return ODD_OMEGA[w]


def parse_orders(orders: Iterable[str] | None) -> tuple[str, ...]:
    """The held-out orders asked for (None: all of :data:`UNSEEN_ORDERS`), each as its
    canonical name, in the order given.

    Raises:
      ValueError: an unknown order (a name that is no order of the four sub-tasks), one
        that some dataset of the suite holds, one given twice, or none at all.
    """
    if orders is None:
        return UNSEEN_ORDERS
    out = []
    for order in orders:
        name = sequence_name(parse_sequence(order))  # ValueError naming an unknown order
        if name in SUITE_ORDERS:
            raise ValueError(f"order {order!r} is one of the suite's {len(SUITE_ORDERS)} orders, "
                             f"which a dataset holds; held-out orders: {', '.join(UNSEEN_ORDERS)}")
        if name in out:
            raise ValueError(f"order {order!r} is given twice")
        out.append(name)
    if not out:
        raise ValueError("no held-out order given")
    return tuple(out)


def odd_omega_targets(level: str) -> tuple[suite.TaskConfig, ...]:
    """The level's few-shot targets with every omega moved by :func:`odd_omega`."""
    return tuple(suite.TaskConfig(t.sequence, tuple(odd_omega(w) for w in t.omega))
                 for t in suite.configs(level, "fewshot"))


def unseen_order_targets(level: str, orders: Iterable[str] | None = None
                         ) -> tuple[suite.TaskConfig, ...]:
    """The held-out orders (:func:`parse_orders`) at the omegas of the level's few-shot
    targets: :data:`UNSEEN_ORDERS`' i-th order at the (i mod n)-th target's."""
    targets = suite.configs(level, "fewshot")
    return tuple(suite.TaskConfig(o, targets[UNSEEN_ORDERS.index(o) % len(targets)].omega)
                 for o in parse_orders(orders))


def heldout_targets(level: str, orders: Iterable[str] | None = None
                    ) -> dict[str, tuple[suite.TaskConfig, ...]]:
    """{kind: the level's held-out targets of that kind} for every kind of :data:`KINDS`."""
    return {"odd_omega": odd_omega_targets(level),
                "unseen_order": unseen_order_targets(level, orders)}


def shifted(target: suite.TaskConfig, stage: int, omega: float) -> suite.TaskConfig:
    """``target`` with stage ``stage``'s (1 to 4) omega replaced by ``omega``; the other
    stages keep the target's.

    Raises:
      ValueError: a stage outside 1..4, or an omega outside [0, 8].
    """
    if isinstance(stage, bool) or not isinstance(stage, int) or not 1 <= stage <= NUM_STAGES:
        raise ValueError(f"stage {stage!r} is not one of 1..{NUM_STAGES}")
    w = parse_omega(omega)[0]  # ValueError outside [0, 8]
    omegas = list(target.omega)
    omegas[stage - 1] = w
    return suite.TaskConfig(target.sequence, tuple(omegas))


__all__ = ["KINDS", "ODD_OMEGA", "SUITE_ORDERS", "UNSEEN_ORDERS", "heldout_targets",
           "odd_omega", "odd_omega_targets", "parse_orders", "shifted", "unseen_order_targets"]
