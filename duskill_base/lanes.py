"""Lanes and seeds over every device of the run with ``jax.sharding`` (one code path, 1..N
devices, one or several processes).

A *lane* is one independent episode (dataset generation, evaluation, SAC collection); a
*seed* is one independent training run of a vmapped pretraining. Both are a leading axis
with no communication between its entries, so the plan is plain data parallelism on a
1-D :class:`~jax.sharding.Mesh` whose single axis is :data:`LANE_AXIS`:

* :func:`map_lanes` runs a per-lane
  function under ``jax.shard_map``: device d gets lanes ``[d * m, (d + 1) * m)`` of the
  (padded) batch and maps them with ``lax.map`` in batches of ``lanes_per_call``.
* :func:`shard_leading` places a pytree's leading axis (vmapped seeds, SAC runs) over
  the mesh with a :class:`~jax.sharding.NamedSharding`; a jitted ``vmap`` over that axis
  then runs each device's share where it lives (GSPMD splits element-wise work along it).

Batches that do not divide by the device count: :func:`map_lanes` pads the lane axis
with copies of the last lane and trims the result, so callers never see the padding (a
copy finishes when the lane it copies does, so on a GPU it costs no extra loop
iterations); :func:`shard_leading` raises a ``ValueError`` instead, since a padded seed
would be a training run nobody asked for: pick a seed count that divides, or a mesh over
fewer devices (``lane_mesh(jax.devices()[:k])``).

Several processes (:mod:`duskill_base.distributed`, ``jax.distributed``): the default
mesh spans every process's devices (``jax.devices()``, process by process), and every
process runs the same programs on the same inputs. Host values and arrays of one device
passed to a jitted program over that mesh are taken as the same on every process
(JAX's rule for inputs that are not global arrays), so each device uses its block of
the lanes and no input is sent anywhere; :func:`shard_leading` and :func:`replicate`
place whole host copies the same way. A result spread over the processes is read on
the host with :func:`to_host`, which gathers it first (every process gets every lane).

Determinism: on one device a lane's result depends on its inputs alone, not on the
other lanes or their number (bit for bit on a CPU). The number of devices changes the
program XLA compiles (a partitioned one, whose per-device code is fused and folded
differently), which moves float results by about 1e-7 at first (tests/test_sharding.py
measures how far that grows); the number of processes over a given device count does
not (tests/test_multiprocess.py: 2 processes x 2 devices give the files and scores of 1
process x 4, bit for bit).
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

LANE_AXIS = "lanes"


def lane_mesh(devices: Optional[Sequence[jax.Device]] = None) -> Mesh:
    """A 1-D mesh with axis :data:`LANE_AXIS` over ``devices`` (default: every device of the
    run, ``jax.devices()``: this process's alone when it is the only one, and every
    process's, process by process, in a run of several).

    Raises:
      ValueError: ``devices`` is empty or names a device twice.
    """
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("lane_mesh needs at least one device, got an empty list")
    ids = [d.id for d in devices]
    if len(set(ids)) != len(ids):
        raise ValueError(f"lane_mesh got a device twice: ids {ids}")
    return Mesh(np.array(devices), (LANE_AXIS,))


def _leading(tree) -> int:
    """The common leading-axis size of a pytree's leaves; ValueError if they disagree."""
    leaves = jax.tree.leaves(tree)
    if not leaves:
        raise ValueError("expected a pytree with at least one array leaf, got none")
    sizes = {np.shape(x)[0] if np.ndim(x) else None for x in leaves}
    if None in sizes or len(sizes) != 1:
        raise ValueError(f"all leaves need the same leading (lane) axis, got sizes "
                         f"{sorted(str(s) for s in sizes)}")
    return sizes.pop()


def pad_lanes(tree, multiple: int):
    """Pads the leading axis of every leaf to a multiple of ``multiple`` with copies of the
    last lane. Works on numpy arrays and inside ``jit``.

    Args:
      tree: pytree of arrays with a common leading axis n >= 1.
      multiple: >= 1.
    Returns:
      (padded tree with leading axis ceil(n / multiple) * multiple, n).
    Raises:
      ValueError: n is 0, the leaves' leading axes differ, or ``multiple`` < 1.
    """
    if multiple < 1:
        raise ValueError(f"pad_lanes: multiple must be >= 1, got {multiple}")
    n = _leading(tree)
    if n == 0:
        raise ValueError("pad_lanes: the lane axis is empty (0 lanes)")
    extra = -n % multiple
    if extra == 0:
        return tree, n
    pad = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)], axis=0)
    return jax.tree.map(pad, tree), n


def map_local(one_lane, xs, lanes_per_call: Optional[int] = None):
    """``one_lane(*x)`` for every lane x of the tuple pytree ``xs`` on the current device:
    all lanes in one ``vmap`` on a GPU, one lane at a time on a CPU (where MJX under vmap
    is ~20x slower per lane), or in vmapped groups of ``lanes_per_call``.

    A single lane runs unbatched (its result gains the lane axis back). Whole batches,
    one-lane groups and groups that divide the lane count avoid
    ``lax.map(batch_size=...)``, whose reshape of the outputs fails on zero-size arrays
    (an MJX Data has some); other group sizes use it for the remainder.
    """
    n = _leading(xs)
    if n == 1:  # a vmap of one lane would batch the whole step while tracing (MJX: ~9 s)
        out = one_lane(*jax.tree.map(lambda x: x[0], xs))
        return jax.tree.map(lambda y: y[None], out)
    b = min(lanes_per_call or (n if jax.default_backend() != "cpu" else 1), n)
    if b == n:
        return jax.vmap(one_lane)(*xs)
    if b == 1:
        return jax.lax.map(lambda x: one_lane(*x), xs)
    if n % b:
        return jax.lax.map(lambda x: one_lane(*x), xs, batch_size=b)
    grouped = jax.tree.map(lambda x: x.reshape((n // b, b) + x.shape[1:]), xs)
    out = jax.lax.map(lambda x: jax.vmap(one_lane)(*x), grouped)
    return jax.tree.map(lambda y: y.reshape((n,) + y.shape[2:]), out)


def map_lanes(one_lane: Callable, xs, lanes_per_call: Optional[int] = None,
              mesh: Optional[Mesh] = None):
    """``one_lane(*x)`` for every lane x of the tuple pytree ``xs``, the lanes split over
    ``mesh`` (default :func:`lane_mesh`).

    Each device maps its m = ceil(n / devices) lanes with ``lax.map`` in batches of
    ``lanes_per_call`` (per device; default: all m at once in one ``vmap`` on a GPU, one
    lane at a time on a CPU, where MJX under vmap is ~20x slower per lane). A lane count
    that does not divide is padded with copies of the last lane and the result trimmed to
    n. Lanes never communicate; a lane's result depends on the other lanes neither on a
    CPU nor (up to the float effects of the vmap width, as with changing
    ``lanes_per_call``) on a GPU, and on the device count as the module's "Determinism"
    says. Callable inside ``jit``; values ``one_lane`` closes over are replicated to every
    device. Over several processes the result is spread over them: read it with
    :func:`to_host`.

    Args:
      one_lane: per-lane function of ``len(xs)`` arguments, returning a pytree.
      xs: tuple of pytrees with a common leading axis n >= 1.
      lanes_per_call: ``lax.map`` batch size per device, >= 1.
      mesh: 1-D mesh with axis :data:`LANE_AXIS`.
    Returns:
      ``one_lane``'s pytree with a leading axis n.
    Raises:
      ValueError: no lanes, mismatched lane axes, a mesh without :data:`LANE_AXIS`, or
        ``lanes_per_call`` < 1.
    """
    if lanes_per_call is not None and lanes_per_call < 1:
        raise ValueError(f"lanes_per_call must be >= 1 or None, got {lanes_per_call}")
    return shard_map_local(lambda x: map_local(one_lane, x, lanes_per_call), xs, mesh)


def shard_map_local(local: Callable, xs, mesh: Optional[Mesh] = None):
    """``local(x)`` on each device's block x of the lanes of ``xs`` (a tuple of pytrees with a
    common leading axis n), the results concatenated along the lane axis: the per-device
    half of :func:`map_lanes`, for functions that batch their block themselves (the
    dataset collector's slot queue). Pads as :func:`map_lanes` does; ``local`` must
    return one row per lane of its block, each row depending on that lane alone. A padded
    copy there is an extra episode (in lockstep it costs no extra loop iterations, in a
    queue it takes a slot).
    """
    mesh = lane_mesh() if mesh is None else mesh
    if tuple(mesh.axis_names) != (LANE_AXIS,):
        raise ValueError(f"the lane mesh needs the single axis {LANE_AXIS!r}, got "
                         f"{tuple(mesh.axis_names)}")
    padded, n = pad_lanes(xs, mesh.devices.size)
    # check_vma off: the per-lane while_loops mix per-lane (varying) and closed-over
    # (replicated) values, which is correct here since nothing is reduced over devices.
    out = jax.shard_map(local, mesh=mesh, in_specs=(P(LANE_AXIS),), out_specs=P(LANE_AXIS),
                        check_vma=False)(padded)
    return out if _leading(out) == n else jax.tree.map(lambda y: y[:n], out)


def shard_leading(tree, mesh: Optional[Mesh] = None):
    """Places every leaf's leading axis over ``mesh`` (default :func:`lane_mesh`), e.g. the
    vmapped seeds of pretraining or the parallel SAC runs; the rest of each leaf stays whole.

    Args:
      tree: pytree of arrays with a common leading axis n.
    Returns:
      the same pytree as ``jax.Array`` s with ``NamedSharding(mesh, P(LANE_AXIS))``.
    Raises:
      ValueError: n does not divide by the mesh's device count (no padding: a padded seed
        would be an extra training run), or the leading axes differ.

    Over several processes each passes the whole tree (the same values everywhere) and
    keeps the blocks of its own devices.
    """
    mesh = lane_mesh() if mesh is None else mesh
    n, n_dev = _leading(tree), mesh.devices.size
    if n % n_dev:
        raise ValueError(f"shard_leading: leading axis {n} does not divide by {n_dev} devices; "
                         f"use a multiple of {n_dev} or a mesh over fewer devices "
                         "(lane_mesh(jax.devices()[:k]))")
    return jax.device_put(tree, NamedSharding(mesh, P(LANE_AXIS)))


def replicate(tree, mesh: Optional[Mesh] = None):
    """A full copy of every leaf on each device of ``mesh`` (shared inputs such as a dataset
    or a frozen model next to :func:`shard_leading` ed state, so that ``jit`` sees one mesh)."""
    mesh = lane_mesh() if mesh is None else mesh
    return jax.device_put(tree, NamedSharding(mesh, P()))


def _identity(*xs):
    return xs


def to_host(tree):
    """Every array leaf of ``tree`` as a whole numpy array on this host (other leaves as they
    are): ``jax.device_get`` in a run of one process. In a run of several, leaves spread
    over the processes (the results of :func:`map_lanes`, :func:`shard_leading` ed state)
    are first gathered in one program, so that every process gets every lane: call it on
    every process, with leaves of the same shapes, as any program over the mesh.
    """
    if jax.process_count() == 1:
        return jax.device_get(tree)
    leaves, treedef = jax.tree.flatten(tree)
    spread = [i for i, x in enumerate(leaves) if isinstance(x, jax.Array)
              and not x.is_fully_addressable and not x.is_fully_replicated]
    if spread:
        shardings = tuple(_replicated(leaves[i].sharding) for i in spread)
        whole = jax.jit(_identity, out_shardings=shardings)(*(leaves[i] for i in spread))
        for i, x in zip(spread, whole):
            leaves[i] = x.addressable_data(0)
    return treedef.unflatten([np.asarray(x) if isinstance(x, jax.Array) else x
                              for x in leaves])


def _replicated(sharding):
    """A full copy on every device of ``sharding`` (a NamedSharding or a jit's output one)."""
    if isinstance(sharding, NamedSharding):
        return NamedSharding(sharding.mesh, P())
    devices = sorted(sharding.device_set, key=lambda d: d.id)
    return NamedSharding(Mesh(np.array(devices), ("all",)), P())


def as_fresh(tree):
    """Restored arrays placed as a run's own arrays are, so that a resumed run calls the
    programs it compiled instead of compiling them again.

    orbax restores every array committed to its device, while a run's arrays on one device
    are uncommitted (made from host values and computed from them), and ``jax.jit`` compiles
    a program per placement: a resumed SAC run compiled its chunk program twice more, a
    resumed pretraining its chunk program once more (tests/test_sac.py's resume test, cache
    off: 3 compiles of about 8 s for its tiny trainer; 1 with this).
    Leaves on one device become uncommitted copies (through the host, once per restore);
    leaves placed over several devices (:func:`shard_leading`) are kept, as a run's own
    sharded arrays are committed too."""
    def one(x):
        if (isinstance(x, jax.Array) and getattr(x, "committed", False)
                and len(x.sharding.device_set) == 1):
            return jnp.asarray(np.asarray(x))
        return x

    return jax.tree.map(one, tree)


def select_lanes(mask, a, b):
    """Per lane, ``a`` where ``mask`` else ``b``: pytrees whose leaves have the mask's shape
    as their leading axes (a (B,) mask over B lanes; a () mask selects whole pytrees)."""
    mask = jnp.asarray(mask)

    def sel(x, y):
        return jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim)), x, y)

    return jax.tree.map(sel, a, b)


def process_lanes(n: int, process_index: Optional[int] = None,
                  process_count: Optional[int] = None) -> slice:
    """This process's contiguous block of n global lanes in a multi-host run (the first
    ``n % process_count`` processes get one lane more). Single process: ``slice(0, n)``.

    Raises:
      ValueError: n < 0, process_count < 1, or process_index outside [0, process_count).
    """
    index = jax.process_index() if process_index is None else process_index
    count = jax.process_count() if process_count is None else process_count
    if n < 0:
        raise ValueError(f"process_lanes: n must be >= 0, got {n}")
    if count < 1 or not 0 <= index < count:
        raise ValueError(f"process_lanes: process_index {index} not in [0, {count})")
    base, rest = divmod(n, count)
    start = index * base + min(index, rest)
    return slice(start, start + base + (index < rest))
