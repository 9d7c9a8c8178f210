"""Registry of the few-shot methods: name -> factory returning a :class:`Method`.

Keys are the lower-case names of the paper's tables. Each factory lives in its own file
of this package and names everything of its method (pretraining, few-shot policy, acting,
online agent); modules are imported on first use, so a method's file costs nothing until
it is asked for.
"""

from __future__ import annotations

import importlib

from duskill_mjx.method import Method

# name -> (module in this package, factory name, keyword arguments)
_REGISTRY = {
    "duskill": ("duskill", "make_duskill_method", {}),
    "bc": ("bc", "make_bc_method", {}),
    "spirl": ("spirl", "make_spirl_method", {"closed_loop": False, "finetune_decoder": False}),
    "spirl*": ("spirl", "make_spirl_method", {"closed_loop": False, "finetune_decoder": True}),
    "spirl-c": ("spirl", "make_spirl_method", {"closed_loop": True, "finetune_decoder": False}),
    "spirl-c*": ("spirl", "make_spirl_method", {"closed_loop": True, "finetune_decoder": True}),
    "fist*": ("fist", "make_fist_method", {}),
    "du": ("ablations", "make_du_method", {}),
    "hdu": ("ablations", "make_hdu_method", {}),
}
# Table 1's columns in the paper's order (it has no plain SPiRL column), and Table 3's.
TABLE1_METHODS = ("bc", "spirl*", "spirl-c", "spirl-c*", "fist*", "duskill")
TABLE3_METHODS = ("du", "hdu", "duskill")


def register(name: str, module: str, factory: str, **kwargs) -> None:
    """Adds a method (used by this package's files; names are unique)."""
    if name in _REGISTRY:
        raise ValueError(f"method {name!r} is already registered")
    _REGISTRY[name] = (module, factory, kwargs)


def method_names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def make_method(name: str, config=None, **overrides) -> Method:
    """The Method called ``name`` (case-insensitive), built with ``config`` (None: its
    paper defaults) and factory keyword ``overrides``.

    Raises:
      ValueError: an unknown name (the message lists the known ones).
    """
    key = name.lower()
    if key not in _REGISTRY:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(_REGISTRY)}")
    module, factory, kwargs = _REGISTRY[key]
    fn = getattr(importlib.import_module(f"duskill_mjx.methods.{module}"), factory)
    args = () if config is None else (config,)
    return fn(*args, **{**kwargs, **overrides})


__all__ = ["TABLE1_METHODS", "TABLE3_METHODS", "Method", "make_method", "method_names", "register"]
