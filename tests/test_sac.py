"""The SAC core (duskill_mjx/sac.py) on fixed batches: the critics on the privileged state,
the clamped divergence, bootstrapping through truncations, every learner moving from the
first update, per-run settings under vmap, the reparameterized actor update and the
config's checks; and the critics' diagnostic (benchmarks/critic_check.py) on synthetic
data whose answer is known."""

import dataclasses
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from duskill_mjx.agent import SkillModel, last_layer, make_action_agent, make_skill_agent
from duskill_mjx.methods.bc import BCConfig, bc_actor, make_bc_method
from duskill_mjx.nets import GaussianMLP
from duskill_mjx.sac import (
    SACConfig,
    Transition,
    clamp_divergence,
    make_sac,
    nstep_transitions,
    sac_hyper,
)

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                "benchmarks"))
import critic_check  # noqa: E402  (benchmarks/critic_check.py)

BC_TOY = BCConfig(obs_size=4, action_size=2, hidden=64, depth=2)
PRIV = 3  # the toy batches' privileged-state size


def toy_skill_model(obs_size: int, latent: int, horizon: int, hidden: int = 16):
    """(SkillModel, init(key) -> skill params): a unit-Gaussian prior N(0, I) over a
    ``latent``-dimensional skill whose decoder plays tanh(z) (the env action is the latent,
    squashed) and a Gaussian-MLP policy started at the prior (its output layer zero: mean
    0, log-std 0 at every state); no diffusion, so that SAC tests at the skill level are
    fast. The agent's bound over this prior is SPiRL's +-2."""
    mod = GaussianMLP(hidden, 1, latent, -5.0, 2.0)

    def init(key):
        net = mod.init(key, jnp.zeros((1, obs_size)))["params"]
        head = net["MLP_0"]["Dense_1"]
        net["MLP_0"]["Dense_1"] = jax.tree.map(jnp.zeros_like, head)
        return {"start": net}

    def dist(p, obs):
        return mod.apply({"params": p}, obs)

    def prior_moments(params, obs):
        shape = obs.shape[:-1] + (latent,)
        return jnp.zeros(shape), jnp.ones(shape)

    model = SkillModel(
        horizon=horizon, latent_size=latent, init_policy=lambda p: {"pi": p["start"]},
        mode_policy=lambda policy, params, obs: dist(policy["pi"], obs).mean,
        decode=lambda params, obs, z, k, key: jnp.tanh(z),
        prior_moments=prior_moments)
    return model, init


def shift_mean(policy, by: float):
    """The toy policy with its mean head's bias moved by ``by`` in every latent dimension."""
    out = jax.tree.map(lambda x: x, policy)
    head = out["pi"]["MLP_0"]["Dense_1"]
    latent = head["bias"].shape[0] // 2
    head["bias"] = head["bias"].at[:latent].add(by)
    return out


def shift_offset(actor, by: float):
    """A residual skill actor with its offset net's mean bias moved by ``by`` in every
    latent dimension (a KL of Z by^2 / 2 to the unit Gaussian)."""
    out = jax.tree.map(lambda x: x, actor)
    mlp, last = last_layer(out["offset"])
    layers = out["offset"][mlp]
    latent = layers[last]["bias"].shape[0] // 2
    layers[last]["bias"] = layers[last]["bias"].at[:latent].add(by)
    return out


def _core(config):
    agent = make_action_agent(bc_actor(BC_TOY), BC_TOY.action_size)
    return agent, make_sac(agent, BC_TOY.obs_size, config, privileged_size=PRIV)


def _batch(n=16, key=jax.random.PRNGKey(3), terminal=0.0):
    k1, k2, k3, k4, k5, k6 = jax.random.split(key, 6)
    return Transition(obs=jax.random.normal(k1, (n, 4)),
                      privileged=jax.random.normal(k5, (n, PRIV)),
                      action=jnp.tanh(jax.random.normal(k2, (n, 2))),
                      reward=jax.random.normal(k3, (n,)), terminal=jnp.full((n,), terminal),
                      next_obs=jax.random.normal(k4, (n, 4)),
                      next_privileged=jax.random.normal(k6, (n, PRIV)),
                      last=jnp.full((n,), terminal), discount=jnp.full((n,), 0.99))


def _same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_the_critics_read_the_privileged_state_and_the_actor_does_not():
    """Q(s, s+, u) changes with s+ at fixed (s, u); the critics' first layer takes
    S + P + U inputs, the actor's S; the actor's action is a function of s alone."""
    agent, sac = _core(SACConfig(hidden=16, depth=1, batch_size=16))
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]
    state = sac.init(jax.random.PRNGKey(1), actor)
    b = _batch()
    q = sac.q_values(state.critic, b.obs, b.privileged, b.action)
    q2 = sac.q_values(state.critic, b.obs, b.privileged + 1.0, b.action)
    assert q.shape == (2, 16) and not np.allclose(q, q2)
    assert state.critic["Dense_0"]["kernel"].shape == (2, 4 + PRIV + 2, 16)
    assert actor["MLP_0"]["Dense_0"]["kernel"].shape == (4, 64)
    # the update's metrics move with s+ (the critic target and loss read it)
    m1 = jax.jit(sac.update)(state, None, b, jax.random.PRNGKey(2))[1]
    m2 = jax.jit(sac.update)(state, None, b.replace(privileged=b.privileged + 1.0,
                                                    next_privileged=b.next_privileged + 1.0),
                             jax.random.PRNGKey(2))[1]
    assert float(m1["critic_loss"]) != float(m2["critic_loss"])
    np.testing.assert_allclose(agent.mode(actor, None, b.obs), agent.mode(actor, None, b.obs))


def test_truncated_transitions_bootstrap_and_terminal_ones_do_not():
    """The critic target y = r + gamma (1 - terminal) [...]: a batch of terminal rows has
    y = r; the same rows not terminal (a time limit: the trainer leaves truncation out of
    terminal) have y = r + gamma (Q' - alpha cc)."""
    agent, sac = _core(SACConfig(hidden=16, depth=1, batch_size=16))
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]
    state = sac.init(jax.random.PRNGKey(1), actor)
    update = jax.jit(sac.update)
    b = _batch(terminal=1.0)
    _, m_term = update(state, None, b, jax.random.PRNGKey(2))
    _, m_cut = update(state, None, b.replace(terminal=jnp.zeros((16,))), jax.random.PRNGKey(2))
    np.testing.assert_allclose(float(m_term["target_q"]), float(jnp.mean(b.reward)), rtol=1e-6)
    # by hand: the bootstrapped target from the same next-state sample
    k_next = jax.random.split(jax.random.PRNGKey(2))[0]
    u_next, c_next = agent.sample(actor, None, b.next_obs, k_next)
    q_next = jnp.min(sac.q_values(state.critic, b.next_obs, b.next_privileged, u_next), 0)
    y = b.reward + 0.99 * (q_next - 1.0 * jnp.clip(c_next, -100.0, 100.0))
    np.testing.assert_allclose(float(m_cut["target_q"]), float(jnp.mean(y)), rtol=1e-5)
    assert abs(float(m_cut["target_q"]) - float(m_term["target_q"])) > 0.1


def _windows(reward, last, terminal, discount=0.5):
    """One window (W rows of one env) as a (1, W, ...) Transition: obs and next_obs carry
    the row's index, so the m-th row's next state is recognisable."""
    W = len(reward)
    f = lambda v: jnp.asarray(v, jnp.float32)[None]  # noqa: E731
    idx = jnp.arange(W, dtype=jnp.float32)
    return Transition(obs=f(idx[:, None] * jnp.ones((1, 4))), privileged=jnp.zeros((1, W, PRIV)),
                      action=jnp.zeros((1, W, 2)), reward=f(reward), terminal=f(terminal),
                      next_obs=f((idx[:, None] + 1) * jnp.ones((1, 4))),
                      next_privileged=jnp.zeros((1, W, PRIV)), last=f(last),
                      discount=f([discount] * W))


def test_nstep_rows_sum_to_the_episode_end_or_the_newest_row():
    """r = sum_{k<m} gamma^k r_k over the first m rows, g = gamma^m, and the m-th row's next
    state and terminal; m stops at n, at the row that ends the episode, or at the last
    valid row; n = 1 and windows of one row give row 0 itself."""
    rows = _windows([1.0, 2.0, 3.0, 4.0], last=[0, 0, 1, 0], terminal=[0, 0, 1, 0])
    ok = jnp.ones((1, 4), bool)
    for n, m, r in ((4, 3, 1 + 0.5 * 2 + 0.25 * 3), (2, 2, 1 + 0.5 * 2), (1, 1, 1.0)):
        got = jax.jit(nstep_transitions)(rows, ok, jnp.int32(n))
        np.testing.assert_allclose(got.reward, [r])
        np.testing.assert_allclose(got.discount, [0.5 ** m])
        np.testing.assert_array_equal(got.terminal, [1.0 if m == 3 else 0.0])
        np.testing.assert_array_equal(got.next_obs, [[m] * 4])
        np.testing.assert_array_equal(got.obs, rows.obs[:, 0])
    newest = nstep_transitions(rows, jnp.asarray([[True, True, False, False]]), 4)
    np.testing.assert_allclose(newest.reward, [2.0])
    np.testing.assert_array_equal(newest.next_obs, [[2] * 4])
    one = nstep_transitions(jax.tree.map(lambda x: x[:, :1], rows), ok[:, :1], 8)
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(jax.tree.map(lambda x: x[:, 0],
                                                                       rows))):
        np.testing.assert_array_equal(a, b)


def test_nstep_targets_carry_a_distant_reward_back_faster():
    """A chain of L = 20 decisions with its one reward at the end: after the same updates,
    20-step targets (the realized returns) give the critic the chain's values and one-step
    targets, each decision one more backup through the Polyak target, do not yet."""
    L, gamma = 20, 0.99
    obs = jnp.stack([jnp.linspace(-1, 1, L), jnp.ones(L), jnp.zeros(L), jnp.zeros(L)], 1)
    nxt = jnp.concatenate([obs[1:], obs[-1:]])
    end = (jnp.arange(L) == L - 1).astype(jnp.float32)
    chain = Transition(obs=obs, privileged=jnp.zeros((L, PRIV)), action=jnp.zeros((L, 2)),
                       reward=end, terminal=end, next_obs=nxt,
                       next_privileged=jnp.zeros((L, PRIV)), last=end,
                       discount=jnp.full((L,), gamma))
    # window b holds rows b, b + 1, ...: valid while inside the chain
    ix = jnp.minimum(jnp.arange(L)[:, None] + jnp.arange(L)[None, :], L - 1)
    rows = jax.tree.map(lambda x: x[ix], chain)
    valid = jnp.arange(L)[:, None] + jnp.arange(L)[None, :] < L
    true_v = gamma ** (L - 1 - np.arange(L))
    config = SACConfig(hidden=32, depth=2, batch_size=L, lr=1e-3, init_alpha=1e-8,
                       alpha_lr=0.0)
    agent, sac = _core(config)
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]

    @jax.jit
    def values(n):
        batch = nstep_transitions(rows, valid, n)

        def body(s, i):
            return sac.update(s, None, batch, jax.random.fold_in(jax.random.PRNGKey(2), i))[0], None

        s, _ = jax.lax.scan(body, sac.init(jax.random.PRNGKey(3), actor), jnp.arange(400))
        return jnp.min(sac.q_values(s.critic, obs, chain.privileged, chain.action), 0)

    q_n, q_1 = np.asarray(values(jnp.int32(L))), np.asarray(values(jnp.int32(1)))
    assert np.max(np.abs(q_n - true_v)) < 0.1, q_n
    assert q_1[0] < 0.5 * true_v[0], q_1


def test_clamp_has_no_gradient_beyond_it():
    """clamp_divergence: gradient 1 inside +-max, 0 beyond; and a skill-level actor whose
    KL to the prior lies beyond the clamp gets no gradient from it (critics of zero
    weights, so Q has none either): its update leaves it where it is, while one inside
    the clamp is pulled towards the prior; alpha is tuned on the clamped value."""
    g = jax.vmap(jax.grad(lambda c: clamp_divergence(c, 100.0)))(jnp.array([-150.0, -50.0, 0.0,
                                                                            50.0, 150.0]))
    np.testing.assert_array_equal(np.asarray(g), [0.0, 1.0, 1.0, 1.0, 0.0])
    np.testing.assert_array_equal(clamp_divergence(jnp.array([-150.0, 150.0]), 100.0),
                                  [-100.0, 100.0])

    model, init = toy_skill_model(obs_size=4, latent=2, horizon=2)
    agent = make_skill_agent(model, hidden=16, depth=1)
    params = init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (16, 4))
    frozen, _ = agent.bind(params, obs, jnp.ones((16,), bool))
    sac = make_sac(agent, 4, SACConfig(hidden=16, depth=1, batch_size=16),
                   privileged_size=PRIV)
    b = _batch().replace(obs=obs, action=jnp.zeros((16, 2)))
    update = jax.jit(sac.update)
    actor0 = agent.actor(model.init_policy(params), frozen, obs, jax.random.PRNGKey(5))[0]
    out = {}
    for name, by in (("far", 100.0), ("near", 2.0)):
        actor = shift_offset(actor0, by)
        kl = agent.sample(actor, frozen, obs, jax.random.PRNGKey(4))[1]
        np.testing.assert_allclose(kl, 2 * by ** 2 / 2, rtol=1e-5)  # Z by^2 / 2
        s0 = sac.init(jax.random.PRNGKey(2), actor)
        s0 = s0.replace(critic=jax.tree.map(jnp.zeros_like, s0.critic))  # Q = 0 everywhere
        s1, m = update(s0, frozen, b, jax.random.PRNGKey(3))
        out[name] = (s0, s1, m)
    s0, s1, m = out["far"]
    assert _same(s1.actor, s0.actor) and float(m["clamped"]) == 1.0
    # the clamped KL (100) is above the target (0.5 x 2 nats): alpha grows
    assert float(s1.log_alpha) > float(s0.log_alpha)
    s0, s1, m = out["near"]
    assert not _same(s1.actor, s0.actor) and float(m["clamped"]) == 0.0
    # pulled towards the base's choice (the prior's mean, 0); the base is never trained
    mean = lambda a: agent.mode(a, frozen, obs)  # noqa: E731
    assert float(jnp.mean(jnp.abs(mean(s1.actor)))) < float(jnp.mean(jnp.abs(mean(s0.actor))))
    assert _same(s1.actor["base"], s0.actor["base"])
    np.testing.assert_allclose(frozen.bound.halfwidth, [2.0, 2.0])  # SPiRL's bound


def test_every_update_moves_the_critics_the_actor_and_the_temperature():
    """From the first update on, as in SAC and SPiRL: the critics, the actor, the
    temperature and their Adam states all move; log alpha starts at 0 (SPiRL's); alpha_lr
    0 keeps the temperature fixed while the actor moves."""
    base = SACConfig(hidden=16, depth=1, batch_size=16)
    _, sac = _core(base)
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]
    s0 = sac.init(jax.random.PRNGKey(1), actor)
    assert float(s0.log_alpha) == 0.0
    update = jax.jit(sac.update)
    s1, _ = update(s0, None, _batch(), jax.random.PRNGKey(4))
    s2, _ = update(s1, None, _batch(), jax.random.PRNGKey(5))
    for a, b in ((s0, s1), (s1, s2)):
        assert not _same(b.critic, a.critic) and not _same(b.actor, a.actor)
        assert not _same(b.actor_opt, a.actor_opt)
        assert float(b.log_alpha) != float(a.log_alpha)
    assert int(s2.steps) == 2
    # alpha_lr 0: a fixed temperature
    _, sacf = _core(dataclasses.replace(base, alpha_lr=0.0))
    f1, _ = jax.jit(sacf.update)(sacf.init(jax.random.PRNGKey(1), actor), None, _batch(),
                                 jax.random.PRNGKey(4))
    assert float(f1.log_alpha) == float(s0.log_alpha) and not _same(f1.actor, s0.actor)


def test_vmapped_runs_read_their_own_settings():
    """Two runs under one vmap, one of them with another SACConfig's SACHyper, equal each
    config's own learner run alone: the settings come from the state, not the closure."""
    base = SACConfig(hidden=16, depth=1, batch_size=16)
    other = dataclasses.replace(base, max_divergence=1.0, actor_lr=1e-3, init_alpha=0.5,
                                target_entropy=0.5)
    agent, sac = _core(base)
    _, sac_o = _core(other)
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]
    k, kb, ku = jax.random.PRNGKey(1), jax.random.PRNGKey(2), jax.random.PRNGKey(3)
    hyper = jax.tree.map(lambda *x: jnp.stack(x), sac_hyper(agent, base), sac_hyper(agent, other))

    def three_updates(learner, *hyper):
        # a scan over the 3 updates (one copy of the update to compile, not three)
        def body(s, i):
            s, _ = learner.update(s, None, _batch(key=jax.random.fold_in(kb, i)),
                                  jax.random.fold_in(ku, i))
            return s, None

        return jax.lax.scan(body, learner.init(k, actor, *hyper), jnp.arange(3))[0]

    both = jax.jit(jax.vmap(lambda h: three_updates(sac, h)))(hyper)
    # each config's own learner (its closure's settings), both in one program
    alone = jax.jit(lambda: (three_updates(sac), three_updates(sac_o)))()
    for r, s in enumerate(alone):
        for a, b in zip(jax.tree.leaves(s), jax.tree.leaves(jax.tree.map(lambda x: x[r], both))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    assert not np.allclose(both.log_alpha[0], both.log_alpha[1])


def test_the_actor_follows_the_critic_past_the_replayed_actions():
    """The reparameterized actor update follows the critic's gradient past every replayed
    action, and the metrics replay_gap and policy_spread measure the policy's reach. A fixed
    one-step batch: half the rows a = -0.5 with reward 0, half a = +0.5 with reward 1, every
    row terminal (Q's target is the reward)."""
    n = 32
    obs = jnp.ones((n, 4))
    batch = Transition(obs=obs, privileged=jnp.zeros((n, PRIV)),
                       action=jnp.repeat(jnp.array([[-0.5], [0.5]]), n // 2, 0)
                       * jnp.ones((1, 2)), reward=jnp.repeat(jnp.array([0.0, 1.0]), n // 2),
                       terminal=jnp.ones((n,)), next_obs=obs,
                       next_privileged=jnp.zeros((n, PRIV)), last=jnp.ones((n,)),
                       discount=jnp.full((n,), 0.99))
    base = SACConfig(hidden=32, depth=2, batch_size=n, lr=1e-3, init_alpha=1e-3, alpha_lr=0.0)
    agent, sac = _core(base)
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]

    def train():
        def body(s, i):
            return sac.update(s, None, batch, jax.random.fold_in(jax.random.PRNGKey(2), i))
        s, m = jax.lax.scan(body, sac.init(jax.random.PRNGKey(3), actor), jnp.arange(1000))
        return agent.mode(s.actor, None, obs[:1])[0], m["replay_gap"][-1], m["policy_spread"][-1]

    mode, gap, spread = jax.jit(train)()
    mode = np.asarray(mode)
    # the replay's gap from the mode: half the rows at -0.5, half at +0.5, so the mean
    # distance is the mode's own value once it is past 0.5
    np.testing.assert_allclose(float(gap), mode.mean(), atol=0.05)
    assert float(spread) > 0
    assert np.all(mode > 0.8), mode  # past the best replayed action


def test_the_targets_are_set_per_dimension():
    """sac_hyper's c_target: target_kl_per_dim x Z at the skill level (SPiRL's 5 nats for 10
    dimensions at the default 0.5); -target_entropy at the action level, by default the
    action size (the SAC paper's -1 per dimension). The clamp is the config's."""
    agent, _ = _core(SACConfig())
    assert float(sac_hyper(agent, SACConfig()).cost_target) == 2.0
    assert float(sac_hyper(agent, SACConfig(target_entropy=-0.5)).cost_target) == 0.5
    skill = agent._replace(name="skill", action_size=10)
    assert float(sac_hyper(skill, SACConfig()).cost_target) == 5.0
    assert float(sac_hyper(skill, SACConfig(target_kl_per_dim=0.3)).cost_target) == 3.0
    assert float(sac_hyper(skill, SACConfig()).max_divergence) == 100.0
    assert SACConfig().init_alpha == 1.0


def test_bad_sac_configs_raise():
    with pytest.raises(ValueError, match="discount"):
        SACConfig(discount=1.5)
    for bad in (0, 16.0, True):  # a float and a bool are not ints
        with pytest.raises(ValueError, match="SACConfig.batch_size must be an int >= 1"):
            SACConfig(batch_size=bad)
    for name in ("dense_reward", "target_kl_per_dim"):
        with pytest.raises(ValueError, match=f"SACConfig.{name}"):
            SACConfig(**{name: -0.1})
    with pytest.raises(ValueError, match="SACConfig.max_divergence"):
        SACConfig(max_divergence=0.0)
    with pytest.raises(ValueError, match="SACConfig.alpha_lr"):
        SACConfig(alpha_lr=-1.0)


# ---- the critics' diagnostic ----------------------------------------------------------------


def _synthetic_branches(informative: bool, n=300, k=8, seed=0):
    """N states x K latents: a state's value V(s) spread widely (N(0, 3)), each latent's
    true advantage N(0, 1), and the realized return G = V + adv + noise(0.5). The critics'
    Q: V + adv (informative), or V + noise independent of the latents' advantages (no
    action information)."""
    rng = np.random.default_rng(seed)
    v = rng.normal(0, 3, (n, 1))
    adv = rng.normal(0, 1, (n, k))
    g = v + adv + rng.normal(0, 0.5, (n, k))
    q = v + (adv if informative else rng.normal(0, 1, (n, k)))
    return q, g, v


def test_within_state_rank_correlation_measures_the_action_information():
    """Spearman(Q(s, z_i), G_i) across latents at one state, averaged over states: about 0
    for critics with no action information however well they know V(s), high for
    informative ones; pooled over states, the uninformative critics' ranking looks good,
    since V(s) alone orders the returns."""
    q, g, _ = _synthetic_branches(informative=True)
    info = critic_check.within_state_spearman(q, g)
    q0, g0, _ = _synthetic_branches(informative=False)
    none = critic_check.within_state_spearman(q0, g0)
    assert info["mean"] > 0.7 and abs(none["mean"]) < 0.05, (info, none)
    assert info["states"] == 300
    assert critic_check.spearman(q0.ravel(), g0.ravel()) > 0.8  # the pooled illusion
    # states whose returns or values are all equal carry no ranking and are left out
    g0[:10] = 1.0
    assert critic_check.within_state_spearman(q0, g0)["states"] == 290


def test_rollout_reliability_says_how_far_noisy_returns_can_rank_latents():
    """M rollouts per latent whose returns are the latent's true value plus the later
    decisions' noise: with no noise the split-half reliability is 1, with noise swamping
    the latents' spread it is about 0, and in between an exact critic's within-state
    Spearman against the M-rollout means is about the reliability's square root."""
    rng = np.random.default_rng(2)
    true = rng.normal(0, 1, (400, 8, 1))
    rel = {sd: critic_check.rollout_reliability(true + rng.normal(0, sd, (400, 8, 4)))
           for sd in (0.0, 1.0, 30.0)}
    assert rel[0.0]["reliability"] == 1.0 and rel[0.0]["states"] == 400
    assert abs(rel[30.0]["reliability"]) < 0.1
    g = true + rng.normal(0, 1.0, (400, 8, 4))
    exact = critic_check.within_state_spearman(true[..., 0], g.mean(-1))["mean"]
    assert 0.3 < rel[1.0]["reliability"] < 0.95
    assert abs(exact - np.sqrt(rel[1.0]["reliability"])) < 0.1, (exact, rel[1.0])
    assert np.isnan(critic_check.rollout_reliability(g[..., :1])["reliability"])


def test_replay_advantage_correlation_is_blind_to_state_values():
    """Over replayed rows (one latent per state), Spearman(A, G - V(s)): about 0 for
    advantages that carry no action information but grow with the state's value (what the
    old selection gain rewarded), high for informative ones, where Spearman(A, G) alone
    is positive for both."""
    rng = np.random.default_rng(1)
    n = 3000
    v = rng.normal(0, 3, n)
    adv = rng.normal(0, 1, n)
    g = v + adv + rng.normal(0, 0.5, n)
    a_state = 0.3 * v + rng.normal(0, 0.1, n)  # no action information: a function of s
    assert abs(critic_check.spearman(a_state, g - v)) < 0.05
    assert critic_check.spearman(a_state, g) > 0.5
    assert critic_check.spearman(adv, g - v) > 0.8
    assert np.isnan(critic_check.spearman(np.ones(5), np.arange(5.0)))


def test_episode_returns_of_replay_rows():
    """Rows laid out iteration-major (row i * E + e: lane e's decision i): the realized
    discounted return to the episode's end, complete only where the episode truly
    terminated inside the rows (a truncated or still open one has no full return)."""
    E, gamma = 2, 0.5
    # lane 0: an episode of 3 decisions that terminates, then one still open; lane 1: an
    # episode of 2 cut by a time limit (next_obs not the next row's obs, not terminal),
    # then one of 2 that terminates
    obs0 = np.array([[0.0], [1.0], [2.0], [10.0]])
    nxt0 = np.array([[1.0], [2.0], [3.0], [11.0]])
    obs1 = np.array([[20.0], [21.0], [30.0], [31.0]])
    nxt1 = np.array([[21.0], [22.0], [31.0], [32.0]])
    term = np.array([[0, 0], [0, 0], [1, 0], [0, 1]], np.float32)
    r = np.array([[1.0, 1.0], [2.0, 1.0], [4.0, 2.0], [1.0, 4.0]])
    lay = lambda a, b: np.stack([a, b], 1).reshape(8, -1)  # noqa: E731
    g, complete, end, cont = critic_check.episode_returns(
        lay(obs0, obs1), lay(nxt0, nxt1), r.reshape(8), term.reshape(8), E, gamma)
    g, complete = g.reshape(4, 2), complete.reshape(4, 2)
    np.testing.assert_allclose(g[:3, 0], [1 + 0.5 * 2 + 0.25 * 4, 2 + 0.5 * 4, 4])
    np.testing.assert_array_equal(complete[:, 0], [True, True, True, False])
    np.testing.assert_array_equal(complete[:, 1], [False, False, True, True])
    np.testing.assert_allclose(g[2:, 1], [2 + 0.5 * 4, 4])
    assert 0 < cont < 1
