"""DuSkill model, DDPM utilities and config: fast CPU tests on synthetic arrays."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from duskill_mjx import diffusion
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import Window
from duskill_mjx.duskill import MODULE_NAMES, make_duskill, make_update
from duskill_mjx.nets import EpsMLP, Gaussian, gaussian_log_prob, gaussian_sample, kl_diag_gaussian
from envs.tasks import OMEGA_MAX

TINY = dict(hidden=32, depth=2, horizon=4, latent_rho=4, latent_sigma=4, obs_size=6,
            time_embed_dim=8)


@functools.partial(jax.jit, static_argnums=(1, 2))
def synthetic_windows(key, n, cfg):
    """n windows whose states drift from s_t and whose actions are tanh(W s + c(omega))."""
    h, S, A = cfg.horizon, cfg.obs_size, cfg.action_size
    kw, kv, ks, ko = jax.random.split(key, 4)
    W = jax.random.normal(kw, (S, A)) / np.sqrt(S)
    V = jax.random.normal(kv, (S, S)) / np.sqrt(S)
    c = jnp.array([1.0, -1.0, 0.5, -0.5])[:A]
    s0 = jax.random.uniform(ks, (n, S), minval=-1.0, maxval=1.0)
    omega = jax.random.randint(ko, (n,), 0, 5).astype(jnp.float32) * 2.0  # {0, 2, .., 8}
    t = jnp.arange(h, dtype=jnp.float32)[None, :, None]
    obs = s0[:, None] + 0.1 * t * jnp.tanh(s0 @ V)[:, None]
    act = jnp.tanh(obs @ W + (omega[:, None, None] / OMEGA_MAX - 0.5) * 2.0 * c)
    zeros = jnp.zeros((n,), jnp.int32)
    return Window(obs=obs, actions=act, omega=jnp.broadcast_to(omega[:, None], (n, h)),
                  subtask=jnp.zeros((n, h), jnp.int32), next_obs=obs[:, -1], traj=zeros, start=zeros)


@pytest.fixture(scope="module")
def tiny():
    """(config, model, init_opt, update, params) of a tiny DuSkill, compiled once."""
    cfg = DuSkillConfig(**TINY)
    model = make_duskill(cfg)
    init_opt, update = make_update(cfg, model)
    return cfg, model, init_opt, update, jax.jit(model.init)(jax.random.key(0))


# --------------------------------------------------------------------------- config


def test_config_defaults_follow_paper():
    cfg = DuSkillConfig()
    assert (cfg.lr, cfg.batch_size, cfg.num_steps) == (1e-3, 128, 100_000)
    assert (cfg.hidden, cfg.depth, cfg.horizon) == (128, 5, 10)
    assert (cfg.latent_rho, cfg.latent_sigma) == (32, 32)
    assert (cfg.beta_rho, cfg.beta_sigma) == (5e-4, 1e-4)
    assert (cfg.diffusion_steps, cfg.delta, cfg.zeta) == (50, 0.5, 0.0)
    assert (cfg.obs_size, cfg.action_size, cfg.omega_max) == (80, 4, OMEGA_MAX)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.lr = 1.0
    sched = diffusion.Schedule.linear(cfg.diffusion_steps, cfg.beta_start, cfg.beta_end)
    assert sched.betas.shape == (50,)
    assert float(sched.alpha_bars[-1]) < 1e-3  # x^K is ~N(0, I), as the sampler assumes
    assert float(sched.posterior_std[0]) == 0.0


@pytest.mark.parametrize("field,value", [
    ("hidden", 0), ("depth", -1), ("horizon", 0), ("latent_rho", 0), ("latent_sigma", -3),
    ("obs_size", 0), ("action_size", 0), ("batch_size", 0), ("num_steps", 0),
    ("diffusion_steps", 0), ("horizon", 2.5), ("batch_size", True), ("lr", 0.0),
    ("lr", -1e-3), ("delta", 1.5), ("delta", -0.1), ("beta_start", 0.0), ("beta_end", -0.1),
    ("beta_end", 1.0), ("beta_rho", -1e-4), ("beta_sigma", float("nan")), ("zeta", -1.0),
    ("sample_steps", 0), ("sample_steps", 51), ("omega_max", 0.0), ("time_embed_dim", 7),
    ("head_loss_weight", -1.0), ("fuse_heads", 1),
])
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        DuSkillConfig(**{field: value})


def test_fused_heads_compute_the_same_model(tiny):
    """fuse_heads runs both eps heads as one batched MLP: same loss, gradients, actions."""
    cfg, _, _, _, params = tiny
    assert cfg.latent_rho == cfg.latent_sigma and cfg.fuse_heads is None and cfg.fused_heads
    model = make_duskill(dataclasses.replace(cfg, fuse_heads=False))
    fused = make_duskill(dataclasses.replace(cfg, fuse_heads=True))
    window = synthetic_windows(jax.random.key(3), 8, cfg)
    key = jax.random.key(4)
    (l0, m0), g0 = jax.jit(jax.value_and_grad(model.loss, has_aux=True))(params, window, key)
    (l1, m1), g1 = jax.jit(jax.value_and_grad(fused.loss, has_aux=True))(params, window, key)
    np.testing.assert_allclose(l0, l1, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    s = window.obs[:, 0]
    z = jax.random.normal(key, (8, cfg.latent_rho))
    a0 = jax.jit(model.decode)(params, s, z, -z, key)
    a1 = jax.jit(fused.decode)(params, s, z, -z, key)
    np.testing.assert_allclose(a0, a1, atol=1e-5)
    with pytest.raises(ValueError, match="fuse_heads"):
        DuSkillConfig(fuse_heads=True, latent_rho=8, latent_sigma=4)
    assert not DuSkillConfig(latent_rho=8, latent_sigma=4).fused_heads  # auto: unfused


def test_config_rejects_inverted_ranges():
    with pytest.raises(ValueError, match="beta_end"):
        DuSkillConfig(beta_start=0.1, beta_end=0.01)
    with pytest.raises(ValueError, match="log_std_min"):
        DuSkillConfig(log_std_min=3.0, log_std_max=2.0)


# ------------------------------------------------------------------------------ KL


def test_kl_matches_monte_carlo():
    key = jax.random.key(0)
    k1, k2, k3 = jax.random.split(key, 3)
    d = 3
    q = Gaussian(jax.random.normal(k1, (d,)), 0.3 * jax.random.normal(k2, (d,)))
    p = Gaussian(jnp.array([0.5, -0.2, 0.1]), jnp.array([0.2, -0.3, 0.4]))
    x = gaussian_sample(k3, Gaussian(jnp.broadcast_to(q.mean, (400_000, d)),
                                     jnp.broadcast_to(q.log_std, (400_000, d))))
    log_ratio = np.asarray(gaussian_log_prob(q, x) - gaussian_log_prob(p, x), np.float64)
    mc, se = log_ratio.mean(), log_ratio.std() / np.sqrt(log_ratio.size)
    closed = float(kl_diag_gaussian(q.mean, q.log_std, p.mean, p.log_std))
    assert closed > 0
    assert abs(mc - closed) < 4 * se + 1e-3, (mc, se, closed)
    assert float(kl_diag_gaussian(q.mean, q.log_std, q.mean, q.log_std)) == pytest.approx(0.0,
                                                                                           abs=1e-6)
    # broadcast against N(0, I): 0.5 * sum(s^2 + mu^2 - 1 - 2 log s)
    ref = 0.5 * float(np.sum(np.exp(2 * q.log_std) + q.mean ** 2 - 1 - 2 * q.log_std))
    assert float(kl_diag_gaussian(q.mean, q.log_std, 0.0, 0.0)) == pytest.approx(ref, rel=1e-5)


# ------------------------------------------------------------------------ diffusion


def _train_eps_1d(sample_x0, steps=3000, seed=0):
    """Trains a tiny unconditional EpsMLP on 1-D samples; returns (eps_fn, schedule)."""
    cfg = DuSkillConfig()
    sched = diffusion.Schedule.linear(cfg.diffusion_steps, cfg.beta_start, cfg.beta_end)
    net = EpsMLP(64, 3, 16)
    params = net.init(jax.random.key(seed), jnp.zeros((1, 1)), jnp.ones((1,), jnp.int32))["params"]
    tx = optax.adam(3e-3)

    def step(carry, key):
        p, o = carry
        k_data, k_loss = jax.random.split(key)
        x0 = sample_x0(k_data, 256)
        loss_fn = lambda p: jnp.mean(diffusion.noise_prediction_loss(
            lambda x, k: net.apply({"params": p}, x, k), sched, x0, k_loss))
        loss, g = jax.value_and_grad(loss_fn)(p)
        u, o = tx.update(g, o, p)
        return (optax.apply_updates(p, u), o), loss

    train = jax.jit(lambda c, ks: jax.lax.scan(step, c, ks))
    (params, _), losses = train((params, tx.init(params)),
                                jax.random.split(jax.random.key(seed + 1), steps))
    assert float(losses[-200:].mean()) < 0.7 * float(losses[:200].mean())
    return (lambda x, k: net.apply({"params": params}, x, k)), sched


@pytest.fixture(scope="module")
def bimodal_eps():
    def x0(key, n):
        k1, k2 = jax.random.split(key)
        sign = jnp.where(jax.random.bernoulli(k1, 0.5, (n, 1)), 0.5, -0.5)
        return sign + 0.05 * jax.random.normal(k2, (n, 1))
    return _train_eps_1d(x0)


@pytest.mark.parametrize("kw,max_between", [
    (dict(zeta=1.0), 0.04),  # DDPM ancestral sampling, all K steps
    (dict(zeta=1.0, clip_x0=True), 0.04),
    (dict(steps=25), 0.08),  # deterministic strided DDIM
])
def test_sampler_recovers_bimodal(bimodal_eps, kw, max_between):
    eps_fn, sched = bimodal_eps
    x = jax.jit(lambda key: diffusion.sample(eps_fn, sched, key, (4000, 1), **kw))(
        jax.random.key(7))
    x = np.asarray(x)[:, 0]
    assert np.all(np.abs(x) <= 1.0)
    hi, lo = np.mean(x > 0.25), np.mean(x < -0.25)
    assert 0.4 < hi < 0.6 and 0.4 < lo < 0.6, (hi, lo)
    assert np.mean(np.abs(x) <= 0.25) < max_between
    assert abs(np.median(x[x > 0.25]) - 0.5) < 0.05 and abs(np.median(x[x < -0.25]) + 0.5) < 0.05


def test_zero_temperature_sampler_is_mode_seeking():
    """zeta = 0 (the paper's low temperature) contracts x^K by prod sqrt(alpha_k) =
    sqrt(alpha_bar_K): the sample is ~deterministic and lands on a unimodal target's mode."""
    eps_fn, sched = _train_eps_1d(
        lambda key, n: 0.3 + 0.05 * jax.random.normal(key, (n, 1)), steps=1500, seed=3)
    x = np.asarray(diffusion.sample(eps_fn, sched, jax.random.key(1), (500, 1), zeta=0.0))
    assert abs(np.mean(x) - 0.3) < 0.05
    assert np.std(x) < 0.01


def test_clipped_posterior_mean_matches_paper_update():
    """With an x0 clip that never binds, the posterior-mean form equals the paper's
    x^{k-1} = (x^k - beta_k / sqrt(1 - alpha_bar_k) eps) / sqrt(alpha_k) (+ noise)."""
    sched = diffusion.Schedule.linear(20, 1e-2, 0.3)
    eps_fn = lambda x, k: 0.3 * jnp.sin(x) + 0.01 * k[..., None]
    key = jax.random.key(0)
    for zeta in (0.0, 1.0):
        a = diffusion.sample(eps_fn, sched, key, (64, 2), zeta=zeta, clip=None)
        b = diffusion.sample(eps_fn, sched, key, (64, 2), zeta=zeta, clip=1e9, clip_x0=True)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)


def test_q_sample_moments():
    sched = diffusion.Schedule.linear(50, 2e-3, 0.4)
    x0 = jnp.full((100_000, 1), 0.7)
    k = jnp.full((100_000,), 10, jnp.int32)
    xk = np.asarray(diffusion.q_sample(sched, x0, k, jax.random.normal(jax.random.key(0), x0.shape)))
    ab = float(sched.alpha_bars[9])
    assert abs(xk.mean() - np.sqrt(ab) * 0.7) < 0.01
    assert abs(xk.std() - np.sqrt(1 - ab)) < 0.01


# --------------------------------------------------------------------------- DuSkill


def _constant_head(head, value):
    """An eps head's params whose output is ``value`` (A,) for every input: its output
    layer's kernel zeroed, its bias the value."""
    mlp = dict(head["MLP_0"])
    last = f"Dense_{len(mlp) - 1}"
    mlp[last] = {"kernel": jnp.zeros_like(mlp[last]["kernel"]),
                 "bias": jnp.asarray(value, jnp.float32)}
    return {**head, "MLP_0": mlp}


@pytest.mark.parametrize("fuse", (False, True))
def test_guidance_combines_the_two_heads_as_the_paper_says(fuse):
    """The guided decoder is eps = (1 - delta) eps_rho(x^k, k, s_t, z_rho) + delta
    eps_sigma(x^k, k, s_t, z_sigma) (the paper's text; its Eq. swaps the z subscripts):
    each head reads its own latent only, and their combination weighs them by delta.
    Decoding with stub heads of known constant outputs c_rho, c_sigma is the reverse
    diffusion of the constant noise prediction (1 - delta) c_rho + delta c_sigma, so delta
    moves the actions from c_rho's (delta 0) to c_sigma's (delta 1)."""
    cfg = DuSkillConfig(**TINY, diffusion_steps=5, fuse_heads=fuse)
    model = make_duskill(cfg)
    params = jax.jit(model.init)(jax.random.key(0))
    k1, k2, k3, k4, k5 = jax.random.split(jax.random.key(1), 5)
    n, A = 6, cfg.action_size
    x = jax.random.normal(k1, (n, A))
    k = jax.random.randint(k2, (n,), 1, cfg.diffusion_steps + 1)
    s = jax.random.normal(k3, (n, cfg.obs_size))
    z_rho = jax.random.normal(k4, (n, cfg.latent_rho))
    z_sigma = jax.random.normal(k5, (n, cfg.latent_sigma))
    eps = jax.jit(model.eps)
    for delta in (0.0, 0.3, 1.0):
        combined, e_rho, e_sigma = eps(params, x, k, s, z_rho, z_sigma, delta)
        np.testing.assert_allclose(combined, (1 - delta) * e_rho + delta * e_sigma,
                                   rtol=1e-5, atol=1e-6)
    # eps_rho reads z_rho, not z_sigma; eps_sigma the other way round
    _, r0, s0 = eps(params, x, k, s, z_rho, z_sigma, 0.5)
    _, r1, s1 = eps(params, x, k, s, z_rho, -z_sigma, 0.5)
    _, r2, s2 = eps(params, x, k, s, -z_rho, z_sigma, 0.5)
    np.testing.assert_array_equal(r0, r1)
    np.testing.assert_array_equal(s0, s2)
    assert float(jnp.max(jnp.abs(s1 - s0))) > 1e-4 and float(jnp.max(jnp.abs(r2 - r0))) > 1e-4

    c_rho, c_sigma = jnp.array([0.8, -0.4, 0.3, 0.0]), jnp.array([-0.6, 0.5, 0.0, 0.2])
    stub = {**params, "eps_rho": _constant_head(params["eps_rho"], c_rho),
            "eps_sigma": _constant_head(params["eps_sigma"], c_sigma)}
    key = jax.random.key(2)
    decode = jax.jit(model.decode)
    actions = {}
    for delta in (0.0, 0.25, 0.5, 1.0):
        actions[delta] = np.asarray(decode(stub, s, z_rho, z_sigma, key, delta=delta))
        c = (1 - delta) * c_rho + delta * c_sigma
        want = diffusion.sample(lambda x_k, k_: jnp.broadcast_to(c, x_k.shape), model.schedule,
                                key, (n, A), zeta=cfg.zeta, clip_x0=cfg.clip_x0, clip=1.0)
        np.testing.assert_allclose(actions[delta], want, rtol=1e-5, atol=1e-6)
    assert np.max(np.abs(actions[1.0] - actions[0.0])) > 0.1  # delta moves the actions
    # the config's delta (the paper's 0.5) by default
    np.testing.assert_array_equal(np.asarray(decode(stub, s, z_rho, z_sigma, key)),
                                  actions[cfg.delta])


def test_decoder_shape_and_range():
    cfg = DuSkillConfig()
    model = make_duskill(cfg)
    params = jax.jit(model.init)(jax.random.key(0))
    assert set(params) == set(MODULE_NAMES)
    key = jax.random.key(1)
    s = 3.0 * jax.random.normal(key, (2, 3, cfg.obs_size))
    z_r = jax.random.normal(key, (2, 3, cfg.latent_rho))
    z_s = jax.random.normal(key, (2, 3, cfg.latent_sigma))
    decode = jax.jit(model.decode, static_argnames="steps")
    for steps in (None, 5):
        a = decode(params, s, z_r, z_s, key, steps=steps)
        assert a.shape == (2, 3, cfg.action_size) and a.dtype == jnp.float32
        assert bool(jnp.all(jnp.isfinite(a))) and bool(jnp.all(jnp.abs(a) <= 1.0))
        # zeta = 0 and DDIM are deterministic given the key
        np.testing.assert_array_equal(np.asarray(a), np.asarray(decode(params, s, z_r, z_s, key,
                                                                        steps=steps)))
    enc = model.encode(params, jnp.zeros((5, cfg.horizon, cfg.obs_size)),
                       jnp.zeros((5, cfg.horizon, cfg.action_size)), jnp.full((5, cfg.horizon), 4.0),
                       key)
    assert enc.z_rho.shape == (5, cfg.latent_rho) and enc.z_sigma.shape == (5, cfg.latent_sigma)
    pri = model.prior(params, jnp.zeros((5, cfg.obs_size)), key)
    assert pri.z_rho.shape == (5, cfg.latent_rho) and pri.p_sigma.mean.shape == (5, cfg.latent_sigma)


def test_loss_routes_gradients_as_algorithm_1(tiny):
    """L_prior moves only the priors; L_rec moves encoders and decoders, not the priors."""
    cfg, model, _, _, params = tiny
    window = synthetic_windows(jax.random.key(1), 16, cfg)
    norms = lambda g: {n: float(optax.tree.norm(g[n])) for n in MODULE_NAMES}
    terms = lambda p: jnp.stack([model.loss(p, window, jax.random.key(2))[1][t]
                                 for t in ("prior", "rec")])
    jac = jax.jit(jax.jacrev(terms))(params)  # leaves (2, ...): d prior, d rec
    g_prior = norms(jax.tree.map(lambda j: j[0], jac))
    g_rec = norms(jax.tree.map(lambda j: j[1], jac))
    for n in MODULE_NAMES:
        is_prior = n.startswith("prior")
        assert (g_prior[n] > 0) == is_prior, (n, g_prior)
        assert (g_rec[n] > 0) == (not is_prior), (n, g_rec)


def test_training_lowers_losses():
    cfg = DuSkillConfig(**TINY, beta_rho=1e-2, beta_sigma=1e-2)
    model = make_duskill(cfg)
    init_opt, update = make_update(cfg, model)
    data = synthetic_windows(jax.random.key(0), 512, cfg)
    n_steps, batch = 400, 64

    def run(key):
        kp, kl = jax.random.split(key)
        params = model.init(kp)

        def step(carry, k):
            p, o = carry
            kb, ku = jax.random.split(k)
            window = jax.tree.map(lambda x: x[jax.random.randint(kb, (batch,), 0, 512)], data)
            p, o, m = update(p, o, window, ku)
            return (p, o), m

        (final, _), ms = jax.lax.scan(step, (params, init_opt(params)), jax.random.split(kl, n_steps))
        return params, final, ms

    init_params, params, ms = jax.jit(run)(jax.random.key(1))
    for v in ms.values():
        assert np.all(np.isfinite(np.asarray(v)))
    rec = np.asarray(ms["rec"])
    assert rec[-50:].mean() < 0.5 * rec[:50].mean(), rec
    # The raw L_prior starts near 0 (q and p both start ~N(0, I)) and grows while the
    # encoders sharpen, so compare the trained priors to untrained ones on the final
    # encoders: the prior updates must have fitted them.
    fresh = dict(params, prior_rho=init_params["prior_rho"], prior_sigma=init_params["prior_sigma"])
    key = jax.random.key(5)
    trained = model.loss(params, data, key)[1]
    untrained = model.loss(fresh, data, key)[1]
    for term in ("prior_rho", "prior_sigma"):  # measured 3.7 vs 6.6 and 1.1 vs 7.3
        assert float(trained[term]) < 0.75 * float(untrained[term]), (term, trained, untrained)
    assert float(trained["prior"]) < 0.5 * float(untrained["prior"])


def test_update_jits_and_vmaps_over_seeds(tiny):
    cfg, model, init_opt, update, _ = tiny
    window = synthetic_windows(jax.random.key(0), 8, cfg)

    def init_and_update(key):
        k_init, k_upd = jax.random.split(key)
        params = model.init(k_init)
        params, _, metrics = update(params, init_opt(params), window, k_upd)
        return params, metrics

    params, metrics = jax.jit(jax.vmap(init_and_update))(jax.random.split(jax.random.key(3), 2))
    assert metrics["loss"].shape == (2,) and bool(jnp.all(jnp.isfinite(metrics["loss"])))
    for leaf in jax.tree.leaves(params):
        assert leaf.shape[0] == 2 and bool(jnp.all(jnp.isfinite(leaf)))
        assert not np.allclose(np.asarray(leaf[0]), np.asarray(leaf[1]))
