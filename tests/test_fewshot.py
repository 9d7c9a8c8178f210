"""Few-shot imitation: starts at the priors, lowers L_rec, never moves the skill model."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import Window
from duskill_mjx.duskill import make_duskill
from duskill_mjx.fewshot import make_fewshot

CFG = DuSkillConfig(hidden=16, depth=2, horizon=4, latent_rho=4, latent_sigma=4, batch_size=16,
                    diffusion_steps=5, obs_size=6, action_size=2, lr=3e-3)


def _window(key):
    k1, k2 = jax.random.split(key)
    obs = jax.random.normal(k1, (CFG.batch_size, CFG.horizon, CFG.obs_size))
    actions = jnp.tanh(obs[..., :2] * 2.0 + 0.5)
    return Window(obs=obs, actions=actions, omega=jnp.full(obs.shape[:2], 4.0),
                  subtask=jnp.zeros(obs.shape[:2], jnp.int32), next_obs=obs[:, -1],
                  traj=jnp.zeros(CFG.batch_size, jnp.int32),
                  start=jnp.zeros(CFG.batch_size, jnp.int32))


def test_fewshot_starts_at_priors_and_leaves_decoder_unchanged():
    model = make_duskill(CFG)
    skill = jax.jit(model.init)(jax.random.PRNGKey(0))  # jitted: one compile, not op by op
    fs = make_fewshot(CFG, model)
    policy = fs.init_policy(skill)
    for a, b in zip(jax.tree.leaves(policy["pi_rho"]), jax.tree.leaves(skill["prior_rho"])):
        np.testing.assert_array_equal(a, b)
    before = jax.tree.map(np.asarray, skill)
    opt = fs.init_opt_state(policy)
    update = jax.jit(fs.update)
    key = jax.random.PRNGKey(1)
    losses = []
    for i in range(150):
        key, kw, ku = jax.random.split(key, 3)
        policy, opt, m = update(policy, opt, skill, _window(jax.random.PRNGKey(i % 4)), ku)
        losses.append(float(m["rec"]))
    # The skill model (decoder included) is untouched and gets no gradient at all.
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(skill)):
        np.testing.assert_array_equal(a, np.asarray(b))
    grads = jax.jit(jax.grad(lambda s: fs.loss(policy, s, _window(key), key)[0]))(skill)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads))
    # The policy moved away from the priors.
    assert not np.allclose(jax.tree.leaves(policy["pi_rho"])[0],
                           jax.tree.leaves(skill["prior_rho"])[0])
    z_rho, z_sigma = fs.act_latents(policy, skill, jnp.zeros((3, CFG.obs_size)), key)
    assert z_rho.shape == (3, 4) and z_sigma.shape == (3, 4)
    assert np.all(np.isfinite(losses))


def test_shared_trainer_fine_tunes_each_run_on_its_own_demos():
    import dataclasses

    from duskill_mjx.data import DeviceDataset, stack_datasets
    from duskill_mjx.fewshot import FewShotConfig, init_policies, make_fewshot_trainer
    from duskill_mjx.methods import make_method

    cfg = dataclasses.replace(CFG, batch_size=16)
    method = make_method("duskill", cfg)
    rng = np.random.default_rng(0)

    def demos(offset):
        n, t = 2, 30
        obs = rng.normal(size=(n, t + 1, cfg.obs_size)).astype(np.float32)
        act = np.tanh(obs[:, :-1, :cfg.action_size] + offset).astype(np.float32)
        return DeviceDataset(observations=jnp.asarray(obs), actions=jnp.asarray(act),
                             valid=jnp.ones((n, t), bool), omega=jnp.full((n, t), 4.0),
                             subtask=jnp.zeros((n, t), jnp.int32),
                             stage=jnp.zeros((n, t), jnp.int32),
                             lengths=jnp.full((n,), t, jnp.int32))

    sets = [demos(-0.5), demos(0.5)]
    stack = stack_datasets(sets, cfg.horizon)
    params = jax.tree.map(lambda x: jnp.stack([x, x]),
                          jax.jit(method.init)(jax.random.PRNGKey(0)))
    before = jax.tree.map(np.asarray, params)
    policy = init_policies(method, params, [0, 1], sets, [None, None])
    train = make_fewshot_trainer(method, stack, FewShotConfig(steps=300, batch_size=16))
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    from program_consts import largest_inner_constant  # the demos are not baked in
    assert largest_inner_constant(train, params, policy, jnp.asarray([0, 1], jnp.int32),
                                  keys) < stack.data.actions.size
    tuned, metrics = train(params, policy, jnp.asarray([0, 1], jnp.int32), keys)
    assert np.all(np.asarray(metrics["last_rec"]) < np.asarray(metrics["first_rec"]))
    # Different demos give different policies; the pretrained parameters are untouched.
    a, b = (jax.tree.leaves(jax.tree.map(lambda x: x[i], tuned))[0] for i in (0, 1))
    assert not np.allclose(a, b)
    for x, y in zip(jax.tree.leaves(before), jax.tree.leaves(params)):
        np.testing.assert_array_equal(x, np.asarray(y))
    with pytest.raises(ValueError, match="steps"):
        FewShotConfig(steps=0)
