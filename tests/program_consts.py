"""Helper for the tests: the constants a jitted program has baked in."""

import jax


def largest_inner_constant(fn, *args) -> int:
    """Size (elements) of the largest array closed over by a jitted program that ``fn``
    calls, 0 if none: arrays a jitted function captures become constants of its program,
    which is what passing big datasets as arguments avoids. (The outer trace's own
    constants, e.g. arguments bound by a functools.partial, are inputs of the call, not
    part of a program, and are not counted.)"""
    sizes = [0]

    def visit(jaxpr, count):
        if count:
            sizes.extend(getattr(c, "size", 0) for c in jaxpr.consts)
        for eqn in jaxpr.jaxpr.eqns:
            for p in eqn.params.values():
                if isinstance(p, jax.extend.core.ClosedJaxpr):
                    visit(p, True)

    visit(jax.make_jaxpr(fn)(*args), False)
    return max(sizes)
