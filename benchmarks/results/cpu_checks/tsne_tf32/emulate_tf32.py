"""Why session 48's GPU t-SNE figures broke, shown on a CPU: a copy of
``duskill_mjx.probes._tsne`` as it was at 780d03e (default-precision matmuls), run once
as is and once with every matmul's operands rounded to TF32's 10-bit mantissa, which is
what a GPU's default float32 matmul does (it accumulates in float32).

    python benchmarks/results/cpu_checks/tsne_tf32/emulate_tf32.py N {clusters|walks} [OFFSET]

``walks``: 100 trajectories of N/100 slowly drifting 32-D points, OFFSET from the origin
(like the encoder means of overlapping windows); ``clusters``: 20 tight clusters. Prints
each run's distance from the layout's median point (p50, p99, max).
"""
import sys
from functools import partial
import numpy as np, jax, jax.numpy as jnp
from duskill_mjx import probes

def tf32(a):
    b = jax.lax.bitcast_convert_type(a.astype(jnp.float32), jnp.uint32)
    b = (b + jnp.uint32(0x1000)) & jnp.uint32(0xFFFFE000)
    return jax.lax.bitcast_convert_type(b, jnp.float32)

@partial(jax.jit, static_argnames=("steps", "exaggeration_steps", "emulate"))
def _tsne(x, y0, perplexity, steps, exaggeration, exaggeration_steps, learning_rate, emulate):
    r = tf32 if emulate else (lambda a: a)
    n = x.shape[0]
    sq = jnp.sum(x ** 2, axis=1)
    d2 = jnp.maximum(sq[:, None] + sq[None, :] - 2.0 * r(x) @ r(x).T, 0.0)
    p = probes._conditional_p(d2, perplexity)
    p = jnp.maximum((p + p.T) / (2.0 * n), 1e-12)
    off = ~jnp.eye(n, dtype=bool)
    def step(carry, t):
        y, update, gains = carry
        ysq = jnp.sum(y ** 2, axis=1)
        num = jnp.where(off, 1.0 / (1.0 + ysq[:, None] + ysq[None, :] - 2.0 * r(y) @ r(y).T), 0.0)
        q = jnp.maximum(num / jnp.sum(num), 1e-12)
        pe = jnp.where(t < exaggeration_steps, exaggeration, 1.0) * p
        w = (pe - q) * num
        grad = 4.0 * (jnp.sum(w, axis=1, keepdims=True) * y - r(w) @ r(y))
        same = jnp.sign(grad) == jnp.sign(update)
        gains = jnp.maximum(jnp.where(same, gains * 0.8, gains + 0.2), 0.01)
        momentum = jnp.where(t < exaggeration_steps, 0.5, 0.8)
        update = momentum * update - learning_rate * gains * grad
        y = y + update
        return (y - y.mean(0), update, gains), None
    (y, _, _), _ = jax.lax.scan(step, (y0, jnp.zeros_like(y0), jnp.ones_like(y0)), jnp.arange(steps))
    return y

rng = np.random.default_rng(0)
n = int(sys.argv[1]) if len(sys.argv) > 1 else 1000
mode = sys.argv[2] if len(sys.argv) > 2 else "clusters"
if mode == "clusters":
    centers = rng.normal(size=(20, 32)) * 3 + 5
    x = (centers[rng.integers(0, 20, n)] + 0.3 * rng.normal(size=(n, 32))).astype(np.float32)
else:  # smooth walks: 100 trajectories of n/100 steps, offset, as overlapping windows' means
    off = float(sys.argv[3]) if len(sys.argv) > 3 else 5.0
    t = n // 100
    x = (rng.normal(size=(100, 1, 32)) * 3 + off + np.cumsum(0.05 * rng.normal(size=(100, t, 32)), 1)).reshape(-1, 32).astype(np.float32)
    n = x.shape[0]
y0 = probes.pca_2d(x); y0 = y0 / np.std(y0[:, 0]) * 1e-4
lr = max(n / 12 / 4, 50.0)
for emulate in (False, True):
    y = np.asarray(_tsne(x, y0, 30.0, 1000, 12.0, 250, lr, emulate))
    rad = np.linalg.norm(y - np.median(y, 0), axis=1)
    print("tf32" if emulate else "f32 ", "finite", np.isfinite(y).all(),
          "radius p50 %.2f p99 %.2f max %.2f" % tuple(np.nanpercentile(rad, [50, 99, 100])))
