"""The SAC core (duskill_mjx/sac.py) on fixed batches: the critics-first phase, per-run
settings under vmap, AWAC's actor update, and the config's checks."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from duskill_mjx.agent import make_action_agent
from duskill_mjx.methods.bc import BCConfig, bc_actor, make_bc_method
from duskill_mjx.sac import SACConfig, Transition, make_sac, sac_hyper

BC_TOY = BCConfig(obs_size=4, action_size=2, hidden=64, depth=2)


def _core(config):
    agent = make_action_agent(bc_actor(BC_TOY), BC_TOY.action_size)
    return agent, make_sac(agent, BC_TOY.obs_size, config)


def _batch(n=16, key=jax.random.PRNGKey(3)):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    return Transition(obs=jax.random.normal(k1, (n, 4)),
                      action=jnp.tanh(jax.random.normal(k2, (n, 2))),
                      reward=jax.random.normal(k3, (n,)), terminal=jnp.zeros((n,)),
                      next_obs=jax.random.normal(k4, (n, 4)))


def test_actor_start_lets_the_critics_learn_alone_first():
    base = SACConfig(hidden=16, depth=1, batch_size=16)
    agent, sac = _core(dataclasses.replace(base, actor_start=2))
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]
    s0 = sac.init(jax.random.PRNGKey(1), actor)
    update = jax.jit(sac.update)
    s1, m1 = update(s0, None, _batch(), jax.random.PRNGKey(4))
    s2, m2 = update(s1, None, _batch(), jax.random.PRNGKey(5))
    s3, m3 = update(s2, None, _batch(), jax.random.PRNGKey(6))
    same = lambda a, b: all(np.array_equal(x, y) for x, y in  # noqa: E731
                            zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    for s in (s1, s2):  # updates 0 and 1: actor, temperature and their Adam states kept
        assert same(s.actor, s0.actor) and same(s.actor_opt, s0.actor_opt)
        assert float(s.log_alpha) == float(s0.log_alpha)
    assert not same(s1.critic, s0.critic) and not same(s2.critic, s1.critic)
    assert [float(m["actor_on"]) for m in (m1, m2, m3)] == [0.0, 0.0, 1.0]
    assert not same(s3.actor, s2.actor) and float(s3.log_alpha) != float(s2.log_alpha)
    # the default (0) moves the actor at the first update
    _, sac0 = _core(base)
    t1, _ = jax.jit(sac0.update)(sac0.init(jax.random.PRNGKey(1), actor), None, _batch(),
                                 jax.random.PRNGKey(4))
    assert not same(t1.actor, s0.actor)
    # alpha_lr 0: a fixed temperature
    _, sacf = _core(dataclasses.replace(base, alpha_lr=0.0))
    f1, _ = jax.jit(sacf.update)(sacf.init(jax.random.PRNGKey(1), actor), None, _batch(),
                                 jax.random.PRNGKey(4))
    assert float(f1.log_alpha) == float(s0.log_alpha) and not same(f1.actor, s0.actor)


def test_vmapped_runs_read_their_own_settings():
    """Two runs under one vmap, one of them with another SACConfig's SACHyper, equal each
    config's own learner run alone: the settings come from the state, not the closure."""
    base = SACConfig(hidden=16, depth=1, batch_size=16)
    other = dataclasses.replace(base, reward_scale=10.0, actor_lr=1e-3, init_alpha=0.5,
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


def test_awac_actor_moves_only_towards_replayed_actions():
    """awac_beta > 0: the actor regresses onto the replayed action with the larger
    advantage and stops there; the reparameterized update (awac_beta 0) follows the
    critic's gradient past every replayed action. Two runs (one per setting) under one
    vmap on a fixed one-step batch: half the rows a = -0.5 with reward 0, half a = +0.5
    with reward 1, every row terminal (Q's target is the reward)."""
    n = 32
    obs = jnp.ones((n, 4))
    batch = Transition(obs=obs, action=jnp.repeat(jnp.array([[-0.5], [0.5]]), n // 2, 0)
                       * jnp.ones((1, 2)), reward=jnp.repeat(jnp.array([0.0, 1.0]), n // 2),
                       terminal=jnp.ones((n,)), next_obs=obs)
    base = SACConfig(hidden=32, depth=2, batch_size=n, lr=1e-3, init_alpha=1e-3, alpha_lr=0.0)
    agent, sac = _core(base)
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]
    hyper = jax.tree.map(lambda *x: jnp.stack(x), *[
        sac_hyper(agent, dataclasses.replace(base, awac_beta=b)) for b in (0.0, 0.1)])

    def train(h):
        def body(s, i):
            return sac.update(s, None, batch, jax.random.fold_in(jax.random.PRNGKey(2), i))
        s, m = jax.lax.scan(body, sac.init(jax.random.PRNGKey(1), actor, h), jnp.arange(1000))
        return (agent.mode(s.actor, None, obs[:1])[0], m["awac_weight_max"][-1],
                m["replay_gap"][-1], m["policy_spread"][-1])

    mode, w_max, gap, spread = jax.jit(jax.vmap(train))(hyper)
    mode = np.asarray(mode)
    # the replay's gap from the mode: half the rows at -0.5, half at +0.5, so the mean
    # distance is the mode's own value once it is past 0.5, and 0.5 at AWAC's 0.5
    np.testing.assert_allclose(np.asarray(gap), mode.mean(axis=1), atol=0.05)
    assert np.all(np.asarray(spread) > 0)
    assert np.all(mode[0] > 0.8), mode  # reparameterized: past the best replayed action
    np.testing.assert_allclose(mode[1], 0.5, atol=0.05)  # AWAC: at it
    # the weights' metric: 0 where the update is off; about 2 (the weight on half the rows,
    # shared unevenly since V(s) is one sample of pi per row)
    assert float(w_max[0]) == 0.0 and 1.5 < float(w_max[1]) < 3.0
    with pytest.raises(ValueError, match="SACConfig.awac_beta"):
        SACConfig(awac_beta=-0.1)


def test_skill_level_hyper_targets_the_kl_and_the_action_level_the_entropy():
    """sac_hyper's c_target: target_kl at the skill level; -target_entropy at the action
    level, by default the action size (the SAC paper's -A)."""
    agent, _ = _core(SACConfig())
    assert float(sac_hyper(agent, SACConfig()).cost_target) == 2.0
    assert float(sac_hyper(agent, SACConfig(target_entropy=-0.5)).cost_target) == 0.5
    skill = agent._replace(name="skill")
    assert float(sac_hyper(skill, SACConfig(target_kl=3.0)).cost_target) == 3.0


def test_bad_sac_configs_raise():
    with pytest.raises(ValueError, match="discount"):
        SACConfig(discount=1.5)
    for bad in (0.0, -1, True):  # a float zero and a bool are not ints
        with pytest.raises(ValueError, match="SACConfig.actor_start must be an int >= 0"):
            SACConfig(actor_start=bad)
    assert SACConfig(actor_start=0).actor_start == 0
    for name in ("dense_reward", "awac_beta", "target_kl"):
        with pytest.raises(ValueError, match=f"SACConfig.{name}"):
            SACConfig(**{name: -0.1})
    with pytest.raises(ValueError, match="SACConfig.alpha_lr"):
        SACConfig(alpha_lr=-1.0)
