"""Why session 48's GPU t-SNE figures broke, shown on a CPU, and which part of the fix
(28b6c3a) mends it: ``duskill_mjx.probes.tsne_2d`` run four times on the same points,

- ``f32``: as it is (full float32 matmuls; distances of centred points, clamped at 0);
- ``tf32``: its matmul helper ``probes._dot`` swapped for one whose operands are rounded
  to TF32's 10-bit mantissa, which is what a GPU's default-precision float32 matmul does
  (it accumulates in float32);
- ``tf32, uncentred``: that, and ``probes._sq_dists`` without the centring;
- ``tf32, unclamped``: that, and without the clamp as well, which is how the map's
  distances were taken before 28b6c3a (the input distances were clamped then, too; here
  neither is), i.e. what every GPU run did.

    python benchmarks/results/cpu_checks/tsne_tf32/emulate_tf32.py N {clusters|walks} [OFFSET]

``walks``: 100 trajectories of N/100 slowly drifting 32-D points, OFFSET from the origin
(like the encoder means of overlapping windows); ``clusters``: 20 tight clusters. Prints
each run's distance from the layout's median point (p50, p99, max).
"""
import sys

import jax
import jax.numpy as jnp
import numpy as np

from duskill_mjx import probes


def tf32(a):
    b = jax.lax.bitcast_convert_type(a.astype(jnp.float32), jnp.uint32)
    b = (b + jnp.uint32(0x1000)) & jnp.uint32(0xFFFFE000)  # round to nearest, 10 bits kept
    return jax.lax.bitcast_convert_type(b, jnp.float32)


def tf32_dot(a, b):
    return tf32(a) @ tf32(b)


def uncentred_sq_dists(a, clamp=True):
    """probes._sq_dists without the centring (and, with clamp=False, without the clamp)."""
    sq = jnp.sum(a ** 2, axis=1)
    d2 = sq[:, None] + sq[None, :] - 2.0 * probes._dot(a, a.T)
    return jnp.maximum(d2, 0.0) if clamp else d2


def tsne(x, **swaps):
    """probes.tsne_2d with some of its module's helpers swapped, in a program of its own."""
    kept = {name: getattr(probes, name) for name in swaps}
    for name, f in swaps.items():
        setattr(probes, name, f)
    jax.clear_caches()  # JAX keeps _tsne's trace by function: retrace it with the swaps
    try:
        return np.asarray(probes.tsne_2d(x, perplexity=30.0))
    finally:
        for name, f in kept.items():
            setattr(probes, name, f)


rng = np.random.default_rng(0)
n = int(sys.argv[1]) if len(sys.argv) > 1 else 1000
mode = sys.argv[2] if len(sys.argv) > 2 else "clusters"
if mode == "clusters":
    centers = rng.normal(size=(20, 32)) * 3 + 5
    x = (centers[rng.integers(0, 20, n)] + 0.3 * rng.normal(size=(n, 32))).astype(np.float32)
else:
    offset = float(sys.argv[3]) if len(sys.argv) > 3 else 5.0
    t = n // 100
    x = (rng.normal(size=(100, 1, 32)) * 3 + offset
         + np.cumsum(0.05 * rng.normal(size=(100, t, 32)), 1)).reshape(-1, 32).astype(np.float32)
for name, swaps in (
        ("f32             ", {}),
        ("tf32            ", {"_dot": tf32_dot}),
        ("tf32, uncentred ", {"_dot": tf32_dot, "_sq_dists": uncentred_sq_dists}),
        ("tf32, unclamped ", {"_dot": tf32_dot,
                              "_sq_dists": lambda a: uncentred_sq_dists(a, clamp=False)})):
    y = tsne(x, **swaps)
    rad = np.linalg.norm(y - np.median(y, 0), axis=1)
    print(name, "finite", np.isfinite(y).all(),
          "radius p50 %.2f p99 %.2f max %.2f" % tuple(np.nanpercentile(rad, [50, 99, 100])))
