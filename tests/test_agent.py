"""The online agents (duskill_mjx/agent.py) and the skill models DuSkill and SPiRL-c offer
them: the tanh-Gaussian action level, the skill level's residual actor (its start and
KL) and its latent bound."""

import jax
import jax.numpy as jnp
import numpy as np
from test_sac import shift_mean, shift_offset, toy_skill_model  # tests/test_sac.py

from duskill_mjx.agent import (
    LatentBound,
    latent_bound,
    make_action_agent,
    make_skill_agent,
    squash,
    tanh_gaussian_log_prob,
    tanh_gaussian_sample,
)
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.duskill import make_duskill
from duskill_mjx.methods.bc import BCConfig, bc_actor, make_bc_method
from duskill_mjx.methods.duskill import make_duskill_skill_model
from duskill_mjx.methods.spirl import SPiRLConfig, make_spirl, make_spirl_skill_model
from duskill_mjx.nets import Gaussian, GaussianMLP, kl_diag_gaussian

BC_TOY = BCConfig(obs_size=4, action_size=2, hidden=64, depth=2)


def _unsquash(z, bound: LatentBound, clip: float = 1 - 1e-6):
    """The unsquashed latent x of z = squash(x, bound), z's scaled offset from the centre
    clipped to +-``clip`` first (the bound's edge has x = +-inf)."""
    t = jnp.clip((z - bound.center) / bound.halfwidth, -clip, clip)
    return bound.center + bound.halfwidth * jnp.arctanh(t)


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
SPIRL_CFG = SPiRLConfig(hidden=16, depth=2, latent=4, horizon=3, obs_size=4, action_size=2)


def test_action_level_agent_samples_its_actor_s_tanh_gaussian():
    """The action agent's actor is the BC policy itself; its regularizer is the sample's
    log-density under the actor's tanh-Gaussian, and its mode the tanh of the mean."""
    obs = jax.random.normal(jax.random.PRNGKey(1), (3, 4))
    module = bc_actor(BC_TOY)
    agent = make_action_agent(module, BC_TOY.action_size)
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]
    a, logp = agent.sample(actor, None, obs, jax.random.PRNGKey(5))
    dist = module.apply({"params": actor}, obs)
    np.testing.assert_allclose(tanh_gaussian_log_prob(dist, a, clip=1 - 1e-7), logp,
                               rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(agent.mode(actor, None, obs), jnp.tanh(dist.mean), atol=1e-6)
    assert agent.actor(actor, None, obs, jax.random.PRNGKey(0)) == (actor, {})


def _moved(policy, key, by=0.3):
    leaves, tree = jax.tree.flatten(policy)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(tree, [x + by * jax.random.normal(k, x.shape)
                                     for x, k in zip(leaves, keys)])


def test_residual_actor_starts_as_the_warm_up_with_the_prior_s_spread():
    """DuSkill's and SPiRL-c's skill agents: the actor made from a (warmed-up) policy
    chooses what the policy chooses (bounded), its samples spread by the prior's standard
    deviations about that choice, at KL 0; warmup_shift is 0 for the prior itself and
    positive for a moved policy; the base is the policy, kept as is."""
    cases = [(make_duskill_skill_model(KL_CFG), make_duskill(KL_CFG).init),
             (make_spirl_skill_model(SPIRL_CFG), make_spirl(SPIRL_CFG, closed_loop=True).init)]
    obs = jax.random.normal(jax.random.PRNGKey(1), (6, 4))
    for sm, init in cases:
        params = jax.jit(init)(jax.random.PRNGKey(0))
        agent = make_skill_agent(sm, hidden=16, depth=2)
        frozen, _ = agent.bind(params, obs, jnp.ones((6,), bool))
        prior = sm.init_policy(params)
        at_prior = agent.actor(prior, frozen, obs, jax.random.PRNGKey(2))[1]
        assert float(at_prior["warmup_shift"]) < 1e-6
        warm = _moved(prior, jax.random.PRNGKey(7))
        actor, metrics = agent.actor(warm, frozen, obs, jax.random.PRNGKey(2))
        assert float(metrics["warmup_shift"]) > 0.05
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(actor["base"]),
                                                        jax.tree.leaves(warm)))
        b = sm.mode_policy(warm, params, obs)
        np.testing.assert_allclose(agent.mode(actor, frozen, obs), squash(b, frozen.bound),
                                   atol=1e-6)
        z, c = jax.vmap(lambda k: agent.sample(actor, frozen, obs, k))(
            jax.random.split(jax.random.PRNGKey(3), 4000))
        np.testing.assert_allclose(c, 0.0, atol=1e-6)
        x = _unsquash(z, frozen.bound)
        std = sm.prior_moments(params, obs)[1]
        np.testing.assert_allclose(((x - b) / std).std(0), 1.0, rtol=0.1)
        assert bool(jnp.all((z >= frozen.bound.low) & (z <= frozen.bound.high)))


def test_residual_kl_is_the_kl_to_the_prior_spread_about_the_base():
    """The residual's regularizer c = KL(N(m, e^l) || N(0, I)) equals the KL of the latent's
    Gaussian N(b + sigma_p m, (sigma_p e^l)^2) to N(b, sigma_p^2)."""
    model, init = toy_skill_model(obs_size=4, latent=2, horizon=2)
    params = init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (1, 4))
    agent = make_skill_agent(model, hidden=16, depth=1)
    frozen, _ = agent.bind(params, obs, jnp.ones((1,), bool))
    warm = shift_mean(model.init_policy(params), 0.4)
    actor = shift_offset(agent.actor(warm, frozen, obs, jax.random.PRNGKey(2))[0], 0.3)
    actor = {**actor, "offset": _moved(actor["offset"], jax.random.PRNGKey(4), 0.2)}
    _, c = agent.sample(actor, frozen, obs, jax.random.PRNGKey(3))
    net = GaussianMLP(16, 1, 2, -5.0, 2.0)
    d = net.apply({"params": actor["offset"]}, obs)
    b = model.mode_policy(warm, params, obs)
    want = kl_diag_gaussian(b + d.mean, d.log_std, b, 0.0)  # sigma_p = 1 here
    np.testing.assert_allclose(c, want, rtol=1e-5)
    assert float(c[0]) > 0.05


def test_the_offset_bound_limits_the_latent_not_the_kl():
    """With an offset bound B the residual's latents stay within B prior standard
    deviations of the base's choice (mode and samples), its KL is that of the unbounded
    offset, and a small offset passes unchanged to first order; B = 0 is no bound."""
    model, init = toy_skill_model(obs_size=4, latent=2, horizon=2)
    params = init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (3, 4))
    agent = make_skill_agent(model, hidden=16, depth=1)
    free, _ = agent.bind(params, obs, jnp.ones((3,), bool))
    bounded, _ = jax.jit(agent.bind)(params, obs, jnp.ones((3,), bool), jnp.float32(0.5))
    actor = agent.actor(model.init_policy(params), free, obs, jax.random.PRNGKey(2))[0]
    far = shift_offset(actor, 10.0)  # 10 prior standard deviations (sigma_p = 1 here)
    np.testing.assert_allclose(agent.mode(far, bounded, obs), squash(jnp.full((3, 2), 0.5),
                                                                     bounded.bound), rtol=1e-5)
    np.testing.assert_allclose(agent.mode(far, free, obs), squash(jnp.full((3, 2), 10.0),
                                                                  free.bound), rtol=1e-5)
    z, c = agent.sample(far, bounded, obs, jax.random.PRNGKey(3))
    assert bool(jnp.all(jnp.abs(_unsquash(z, bounded.bound)) <= 0.5 + 1e-4))
    np.testing.assert_allclose(c, agent.sample(far, free, obs, jax.random.PRNGKey(3))[1])
    near = shift_offset(actor, 0.001)
    np.testing.assert_allclose(agent.mode(near, bounded, obs), agent.mode(near, free, obs),
                               rtol=1e-3)


def test_spirl_c_skill_model_decodes_bounded_actions():
    cfg = SPiRLConfig(hidden=16, depth=2, latent=4, horizon=3, obs_size=6, action_size=2)
    params = make_spirl(cfg, closed_loop=True).init(jax.random.PRNGKey(0))
    skill = make_spirl_skill_model(cfg)
    policy = skill.init_policy(params)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 6))
    z = skill.mode_policy(policy, params, obs)
    assert z.shape == (5, 4)
    np.testing.assert_allclose(z, skill.prior_moments(params, obs)[0], atol=1e-6)
    a = skill.decode(params, obs, z * 100.0, jnp.int32(0), jax.random.PRNGKey(3))
    assert a.shape == (5, 2) and float(jnp.abs(a).max()) <= 1.0


def test_skill_agent_decodes_the_latents_of_a_policy_at_its_prior():
    """DuSkill's skill agent (its Method's online_agent): latents of size
    latent_rho + latent_sigma, KL 0 for the actor made from the prior, and env actions in
    [-1, 1] from the guided decoder."""
    model = make_duskill(KL_CFG)
    params = jax.jit(model.init)(jax.random.PRNGKey(0))
    agent = make_skill_agent(make_duskill_skill_model(KL_CFG, model), hidden=16, depth=2)
    assert (agent.name, agent.horizon, agent.action_size) == ("skill", 2, 5)
    policy = {"pi_rho": params["prior_rho"], "pi_sigma": params["prior_sigma"]}
    obs = jnp.zeros((3, 4))
    frozen, info = agent.bind(params, obs, jnp.ones((3,), bool))
    assert info["latent_center"].shape == (5,) and info["latent_halfwidth"].shape == (5,)
    actor, _ = agent.actor(policy, frozen, obs, jax.random.PRNGKey(2))
    u, c = agent.sample(actor, frozen, obs, jax.random.PRNGKey(0))
    assert u.shape == (3, 5) and c.shape == (3,)
    np.testing.assert_allclose(c, 0.0, atol=1e-5)
    a = agent.low_level(frozen, obs, u, jnp.int32(0), jax.random.PRNGKey(1))
    assert a.shape == (3, 2) and bool(jnp.all(jnp.abs(a) <= 1.0))


# ---- the latent bound -----------------------------------------------------------------------


def test_the_bound_spans_the_prior_and_keeps_latents_inside():
    """latent_bound: per dimension the least and greatest mu -+ 2 sigma over the valid
    states (a unit-Gaussian prior gives SPiRL's +-2); squash keeps any latent strictly
    inside, is the identity to first order at the centre and is invertible inside."""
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
    back = _unsquash(z[2:], b)
    np.testing.assert_allclose(back, x[2:], atol=1e-4)
    # a point prior in some dimension still gives a positive half-width
    tight = latent_bound(jnp.zeros((2, 1)), jnp.zeros((2, 1)), jnp.ones((2,), bool))
    assert float(tight.halfwidth[0]) > 0
    assert bool(jnp.isfinite(squash(jnp.ones((1, 1)), tight)).all())


def test_bind_takes_the_bound_from_the_prior_s_moments():
    """bind's bound, for DuSkill and SPiRL-c: per dimension the least / greatest of the
    prior's mean -/+ 2 std (SkillModel.prior_moments) over the states."""
    cases = [(make_duskill_skill_model(KL_CFG), make_duskill(KL_CFG).init),
             (make_spirl_skill_model(SPIRL_CFG), make_spirl(SPIRL_CFG, closed_loop=True).init)]
    obs = jax.random.normal(jax.random.PRNGKey(1), (6, 4))
    for sm, init in cases:
        params = jax.jit(init)(jax.random.PRNGKey(0))
        frozen, info = make_skill_agent(sm, hidden=16, depth=2).bind(
            params, obs, jnp.ones((6,), bool))
        mean, std = sm.prior_moments(params, obs)
        np.testing.assert_allclose(frozen.bound.low, jnp.min(mean - 2 * std, 0), rtol=1e-5)
        np.testing.assert_allclose(frozen.bound.high, jnp.max(mean + 2 * std, 0), rtol=1e-5)
        np.testing.assert_allclose(info["latent_halfwidth"], frozen.bound.halfwidth)
        assert isinstance(frozen.bound, LatentBound)
