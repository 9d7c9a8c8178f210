"""BC as a Method: pretraining by maximum likelihood, few-shot fine-tuning, acting, and its
policy as the BC+SAC actor."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from duskill_mjx.data import DeviceDataset, make_window_sampler
from duskill_mjx.methods import make_method
from duskill_mjx.methods.bc import BCConfig, make_bc_method
from train.pretrain import PretrainConfig, pretrain

TINY = BCConfig(obs_size=6, action_size=2, hidden=32, depth=2, batch_size=64, lr=3e-3,
                num_steps=300)


def _dataset(n=8, t=40):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, t + 1, TINY.obs_size)).astype(np.float32)
    w = rng.normal(size=(TINY.obs_size, TINY.action_size)).astype(np.float32)
    actions = np.tanh(obs[:, :-1] @ w).astype(np.float32)  # a deterministic expert
    return DeviceDataset(observations=jnp.asarray(obs), actions=jnp.asarray(actions),
                         valid=jnp.ones((n, t), bool), omega=jnp.full((n, t), 4.0),
                         subtask=jnp.zeros((n, t), jnp.int32), stage=jnp.zeros((n, t), jnp.int32),
                         lengths=jnp.full((n,), t, jnp.int32)), obs, actions


def test_bc_pretrains_and_acts_like_the_expert():
    method = make_method("bc", TINY)
    assert method.name == "BC" and method.horizon == 1
    data, obs, actions = _dataset()
    state, logs = pretrain(method, data, PretrainConfig(chunk=100, seeds=1), log=lambda m: None)
    first, last = logs[0], logs[-1]
    assert np.mean(last["mse"]) < 0.5 * np.mean(first["mse"])
    assert np.mean(last["nll"]) < np.mean(first["nll"])
    params = jax.tree.map(lambda x: x[0], state.params)
    policy = method.init_policy(params, None, None)
    a, carry = jax.jit(method.act)(params, policy, jnp.asarray(obs[0, 3]), jnp.int32(3),
                                   method.init_carry(), jax.random.PRNGKey(0))
    assert a.shape == (2,) and bool(jnp.all(jnp.abs(a) <= 1.0))
    assert float(jnp.sum((a - actions[0, 3]) ** 2)) < 0.3
    # the same parameters are the BC+SAC actor (its online agent's): its mode is BC's action
    agent = method.online_agent()
    assert agent.name == "action"
    np.testing.assert_allclose(agent.mode(policy, None, jnp.asarray(obs[0, 3:4]))[0], a,
                               rtol=1e-5, atol=1e-6)


def test_fewshot_loss_moves_only_the_policy():
    method = make_bc_method(TINY)
    params = method.init(jax.random.PRNGKey(0))
    data, _, _ = _dataset()
    window = make_window_sampler(data, 1, 16)(jax.random.PRNGKey(1))
    g = jax.jit(jax.grad(lambda p: method.fewshot_loss(p, params, window, jax.random.PRNGKey(2))[0]))(
        method.init_policy(params))
    assert all(float(jnp.abs(x).sum()) > 0 for x in jax.tree.leaves(g))


def test_bad_config_raises():
    with pytest.raises(ValueError, match="horizon"):
        BCConfig(horizon=10)
    with pytest.raises(ValueError, match="lr"):
        BCConfig(lr=0.0)
    with pytest.raises(ValueError, match="action_clip"):
        BCConfig(action_clip=1.0)
