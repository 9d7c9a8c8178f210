"""The online agents (duskill_mjx/agent.py) and the skill models DuSkill and SPiRL-c offer
them: the tanh-Gaussian action level, the skill level's KL to the prior and log-probs, and
its latent bound."""

import jax
import jax.numpy as jnp
import numpy as np

from duskill_mjx.agent import (
    LatentBound,
    latent_bound,
    make_action_agent,
    make_skill_agent,
    squash,
    tanh_gaussian_log_prob,
    tanh_gaussian_sample,
    unsquash,
)
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.duskill import make_duskill
from duskill_mjx.methods.bc import BCConfig, bc_actor, make_bc_method
from duskill_mjx.methods.duskill import make_duskill_skill_model
from duskill_mjx.methods.spirl import SPiRLConfig, make_spirl, make_spirl_skill_model
from duskill_mjx.nets import Gaussian, gaussian_log_prob, kl_diag_gaussian

BC_TOY = BCConfig(obs_size=4, action_size=2, hidden=64, depth=2)


def test_tanh_gaussian_log_prob_matches_sampler():
    dist = Gaussian(jnp.array([[0.3, -1.0]]), jnp.array([[-0.5, 0.2]]))
    a, logp = tanh_gaussian_sample(dist, jax.random.PRNGKey(0))
    np.testing.assert_allclose(tanh_gaussian_log_prob(dist, a, clip=1 - 1e-7), logp, rtol=1e-4,
                               atol=1e-4)
    # it is a density on (-1, 1)^2: integrates to ~1 on a grid
    g = jnp.linspace(-0.9995, 0.9995, 801)
    aa = jnp.stack(jnp.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    d1 = Gaussian(jnp.zeros((1, 2)), jnp.full((1, 2), -0.7))
    mass = jnp.sum(jnp.exp(tanh_gaussian_log_prob(d1, aa))) * (g[1] - g[0]) ** 2
    assert abs(float(mass) - 1.0) < 0.02


KL_CFG = DuSkillConfig(hidden=16, depth=2, horizon=2, latent_rho=3, latent_sigma=2,
                       diffusion_steps=3, obs_size=4, action_size=2)


def test_hierarchical_kl_to_prior_matches_monte_carlo():
    model = make_duskill(KL_CFG)
    skill = jax.jit(model.init)(jax.random.PRNGKey(0))
    sm = make_duskill_skill_model(KL_CFG, model)
    obs = jax.random.normal(jax.random.PRNGKey(1), (3, 4))
    # The policy starts as the prior: the KL is exactly 0.
    _, kl0 = sm.sample_policy(sm.init_policy(skill), skill, obs, jax.random.PRNGKey(2))
    np.testing.assert_allclose(kl0, 0.0, atol=1e-5)
    # A moved policy: the single-z_rho closed form, averaged, equals a Monte-Carlo
    # estimate of E_pi[log pi(z_rho, z_sigma | s) - log p(z_rho, z_sigma | s)].
    leaves, tree = jax.tree.flatten(sm.init_policy(skill))
    keys = jax.random.split(jax.random.PRNGKey(7), len(leaves))
    policy = jax.tree.unflatten(tree, [x + 0.3 * jax.random.normal(k, x.shape)
                                       for x, k in zip(leaves, keys)])
    rho, sig = model.modules["prior_rho"], model.modules["prior_sigma"]
    n = 20000
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    kl = jax.jit(jax.vmap(lambda k: sm.sample_policy(policy, skill, obs, k)[1]))(keys)  # (n, 3)

    def log_ratio(k):
        k1, k2 = jax.random.split(k)
        pr = rho.apply({"params": policy["pi_rho"]}, obs)
        zr = pr.mean + jnp.exp(pr.log_std) * jax.random.normal(k1, pr.mean.shape)
        ps = sig.apply({"params": policy["pi_sigma"]}, zr)
        zs = ps.mean + jnp.exp(ps.log_std) * jax.random.normal(k2, ps.mean.shape)
        qr = rho.apply({"params": skill["prior_rho"]}, obs)
        qs = sig.apply({"params": skill["prior_sigma"]}, zr)
        return (gaussian_log_prob(pr, zr) + gaussian_log_prob(ps, zs)
                - gaussian_log_prob(qr, zr) - gaussian_log_prob(qs, zs))

    mc = jax.jit(jax.vmap(log_ratio))(jax.random.split(jax.random.PRNGKey(4), n))
    closed, monte = np.asarray(kl.mean(0)), np.asarray(mc.mean(0))
    se = np.asarray(mc.std(0)) / np.sqrt(n)
    assert np.all(closed > 0.05)  # the test is not vacuous
    np.testing.assert_allclose(closed, monte, atol=float(4 * se.max() + 1e-3))
    # the second level matters: dropping it breaks the agreement
    kl_rho_only = _kl_rho(policy, skill, obs, rho)
    assert np.max(np.abs(np.asarray(kl_rho_only) - monte)) > 4 * se.max()


def test_policy_log_probs_match_the_closed_form_kl():
    """log_prob_policy (the advantage-weighted update's likelihood) is the density that
    sample_policy samples: E_pi[log pi(z | s) - log p(z | s)], both terms from
    log_prob_policy (p: the prior as a policy), equals the closed-form KL, for DuSkill's
    hierarchical policy and SPiRL-c's; the action level's log_prob is its sampler's."""
    spirl_cfg = SPiRLConfig(hidden=16, depth=2, latent=4, horizon=3, obs_size=4, action_size=2)
    cases = [(make_duskill_skill_model(KL_CFG), make_duskill(KL_CFG).init),
             (make_spirl_skill_model(spirl_cfg), make_spirl(spirl_cfg, closed_loop=True).init)]
    obs = jax.random.normal(jax.random.PRNGKey(1), (3, 4))
    n = 20000
    for sm, init in cases:
        skill = jax.jit(init)(jax.random.PRNGKey(0))
        prior = sm.init_policy(skill)
        leaves, tree = jax.tree.flatten(prior)
        keys = jax.random.split(jax.random.PRNGKey(7), len(leaves))
        policy = jax.tree.unflatten(tree, [x + 0.3 * jax.random.normal(k, x.shape)
                                           for x, k in zip(leaves, keys)])

        def one(k):
            z, kl = sm.sample_policy(policy, skill, obs, k)
            return kl, (sm.log_prob_policy(policy, skill, obs, z)
                        - sm.log_prob_policy(prior, skill, obs, z))

        kl, ratio = jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(3), n))
        closed, monte = np.asarray(kl.mean(0)), np.asarray(ratio.mean(0))
        se = np.asarray(ratio.std(0)) / np.sqrt(n)
        assert np.all(closed > 0.05)  # not vacuous
        np.testing.assert_allclose(closed, monte, atol=float(4 * se.max() + 1e-3))
    agent = make_action_agent(bc_actor(BC_TOY), BC_TOY.action_size)
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]
    a, logp = agent.sample(actor, None, obs, jax.random.PRNGKey(5))
    np.testing.assert_allclose(agent.log_prob(actor, None, obs, a), logp, rtol=1e-4, atol=1e-4)


def _kl_rho(policy, skill, obs, rho):
    a = rho.apply({"params": policy["pi_rho"]}, obs)
    b = rho.apply({"params": skill["prior_rho"]}, obs)
    return kl_diag_gaussian(a.mean, a.log_std, b.mean, b.log_std)


# ---- online loop ---------------------------------------------------------------------------


def test_spirl_c_skill_model_starts_at_its_prior():
    cfg = SPiRLConfig(hidden=16, depth=2, latent=4, horizon=3, obs_size=6, action_size=2)
    params = make_spirl(cfg, closed_loop=True).init(jax.random.PRNGKey(0))
    skill = make_spirl_skill_model(cfg)
    policy = skill.init_policy(params)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 6))
    z, kl = skill.sample_policy(policy, params, obs, jax.random.PRNGKey(2))
    assert z.shape == (5, 4) and kl.shape == (5,)
    np.testing.assert_allclose(np.asarray(kl), 0.0, atol=1e-6)  # pi == prior at the start
    moved = jax.tree.map(lambda x: x + 0.1, policy)
    assert float(skill.sample_policy(moved, params, obs, jax.random.PRNGKey(2))[1].min()) > 0
    a = skill.decode(params, obs, z * 100.0, jnp.int32(0), jax.random.PRNGKey(3))
    assert a.shape == (5, 2) and float(jnp.abs(a).max()) <= 1.0
    assert skill.mode_policy(policy, params, obs).shape == (5, 4)


# ---- per-run SAC settings (SACHyper) and sweeps ---------------------------------------------


def test_skill_agent_decodes_the_latents_of_a_policy_at_its_prior():
    """DuSkill's skill agent (its Method's online_agent): latents of size
    latent_rho + latent_sigma, KL 0 for the policy that is the prior, and env actions in
    [-1, 1] from the guided decoder."""
    model = make_duskill(KL_CFG)
    params = jax.jit(model.init)(jax.random.PRNGKey(0))
    agent = make_skill_agent(make_duskill_skill_model(KL_CFG, model))
    assert (agent.name, agent.horizon, agent.action_size) == ("skill", 2, 5)
    policy = {"pi_rho": params["prior_rho"], "pi_sigma": params["prior_sigma"]}
    obs = jnp.zeros((3, 4))
    frozen, info = agent.bind(params, obs, jnp.ones((3,), bool))
    assert info["latent_center"].shape == (5,) and info["latent_halfwidth"].shape == (5,)
    u, c = agent.sample(policy, frozen, obs, jax.random.PRNGKey(0))
    assert u.shape == (3, 5) and c.shape == (3,)
    np.testing.assert_allclose(c, 0.0, atol=1e-5)  # the policy is the prior: no KL
    a = agent.low_level(frozen, obs, u, jnp.int32(0), jax.random.PRNGKey(1))
    assert a.shape == (3, 2) and bool(jnp.all(jnp.abs(a) <= 1.0))


# ---- the latent bound -----------------------------------------------------------------------


def test_the_bound_spans_the_prior_and_keeps_latents_inside():
    """latent_bound: per dimension the least and greatest mu -+ 2 sigma over the valid
    states (a unit-Gaussian prior gives SPiRL's +-2); squash keeps any latent strictly
    inside, is the identity to first order at the centre and is undone by unsquash."""
    mean = jnp.array([[0.0, 1.0], [0.0, 3.0], [50.0, 50.0]])
    std = jnp.array([[1.0, 0.5], [1.0, 0.5], [1.0, 1.0]])
    b = latent_bound(mean, std, jnp.array([True, True, False]))  # the third state left out
    np.testing.assert_allclose(b.low, [-2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(b.high, [2.0, 4.0], atol=1e-6)
    x = jnp.array([[1e4, -1e4], [-1e4, 1e4], [0.0, 2.0], [0.01, 2.01]])
    z = squash(x, b)
    assert bool(jnp.all((z >= b.low) & (z <= b.high)))
    np.testing.assert_allclose(z[:2], [[2.0, 0.0], [-2.0, 4.0]], atol=1e-5)  # saturated
    np.testing.assert_allclose(z[3], x[3], atol=1e-5)  # the identity at the centre
    back, _ = unsquash(z[2:], b)
    np.testing.assert_allclose(back, x[2:], atol=1e-4)
    # a point prior in some dimension still gives a positive half-width
    tight = latent_bound(jnp.zeros((2, 1)), jnp.zeros((2, 1)), jnp.ones((2,), bool))
    assert float(tight.halfwidth[0]) > 0 and bool(jnp.isfinite(squash(jnp.ones((1, 1)), tight)).all())


def test_skill_agents_latents_lie_inside_the_bound_and_their_density_is_the_squashed_one():
    """DuSkill's and SPiRL-c's skill agents: bind takes the prior's moments (SkillModel
    .prior_moments) at the states; a policy moved far from the prior still samples and
    chooses latents inside the bound; log_prob of a sampled latent is the density of the
    squashed sample (the unsquashed policy density minus log |dz/dx|), and the KL is that
    of the unsquashed latents (0 for the policy that is the prior)."""
    spirl_cfg = SPiRLConfig(hidden=16, depth=2, latent=4, horizon=3, obs_size=4, action_size=2)
    # (skill model, init, the latent dims whose moments are the prior's marginal ones:
    # DuSkill's z_rho; its z_sigma's are p_sigma's at p_rho's mean)
    cases = [(make_duskill_skill_model(KL_CFG), make_duskill(KL_CFG).init, KL_CFG.latent_rho),
             (make_spirl_skill_model(spirl_cfg), make_spirl(spirl_cfg, closed_loop=True).init,
              spirl_cfg.latent)]
    obs = jax.random.normal(jax.random.PRNGKey(1), (6, 4))
    for sm, init, lat in cases:
        params = jax.jit(init)(jax.random.PRNGKey(0))
        agent = make_skill_agent(sm)
        frozen, info = agent.bind(params, obs, jnp.ones((6,), bool))
        mean, std = sm.prior_moments(params, obs)
        np.testing.assert_allclose(frozen.bound.low, jnp.min(mean - 2 * std, 0), rtol=1e-5)
        np.testing.assert_allclose(frozen.bound.high, jnp.max(mean + 2 * std, 0), rtol=1e-5)
        np.testing.assert_allclose(info["latent_halfwidth"], frozen.bound.halfwidth)
        prior = sm.init_policy(params)
        # the prior's own moments: its samples' mean and std (the upper level at its mean)
        z = jax.vmap(lambda k: sm.sample_policy(prior, params, obs, k)[0])(
            jax.random.split(jax.random.PRNGKey(2), 4000))
        np.testing.assert_allclose(z.mean(0)[..., :lat], mean[..., :lat], atol=0.15)
        np.testing.assert_allclose(z.std(0)[..., :lat], std[..., :lat], rtol=0.1, atol=0.02)
        assert float(jnp.max(jnp.abs(agent.sample(prior, frozen, obs, jax.random.PRNGKey(3))[1]))) < 1e-4
        moved = jax.tree.map(lambda x: x + 3.0, prior)
        for k in range(4):
            u, kl = agent.sample(moved, frozen, obs, jax.random.PRNGKey(10 + k))
            assert bool(jnp.all((u >= frozen.bound.low) & (u <= frozen.bound.high)))
            assert float(kl.min()) > 0
        m = agent.mode(moved, frozen, obs)
        assert bool(jnp.all((m >= frozen.bound.low) & (m <= frozen.bound.high)))
        # the density of a squashed sample, by the change of variables
        x, _ = sm.sample_policy(prior, params, obs, jax.random.PRNGKey(5))
        u, _ = agent.sample(prior, frozen, obs, jax.random.PRNGKey(5))
        y = (x - frozen.bound.center) / frozen.bound.halfwidth
        want = sm.log_prob_policy(prior, params, obs, x) - jnp.sum(
            jnp.log1p(-jnp.tanh(y) ** 2), axis=-1)
        np.testing.assert_allclose(agent.log_prob(prior, frozen, obs, u), want, rtol=1e-3,
                                   atol=1e-3)
    assert isinstance(frozen.bound, LatentBound)
