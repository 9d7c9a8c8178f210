"""Few-shot imitation (duskill_mjx/fewshot.py) of DuSkill's policy (its Method's few-shot
loss): starts at the priors, lowers L_rec, moves only the policy, each run on its own demos."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from program_consts import largest_inner_constant

from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import DeviceDataset, stack_datasets
from duskill_mjx.fewshot import (
    FewShotConfig,
    init_policies,
    make_fewshot_fit,
    make_fewshot_trainer,
)
from duskill_mjx.methods import make_method
from duskill_mjx.methods.duskill import merge_policy

CFG = DuSkillConfig(hidden=16, depth=2, horizon=4, latent_rho=4, latent_sigma=4, batch_size=16,
                    diffusion_steps=5, obs_size=6, action_size=2, lr=3e-3)


def _demos(offset, seed=0, n=2, t=30):
    """n trajectories whose actions are tanh(s[:A] + offset)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, t + 1, CFG.obs_size)).astype(np.float32)
    act = np.tanh(obs[:, :-1, :CFG.action_size] + offset).astype(np.float32)
    return DeviceDataset(observations=jnp.asarray(obs), actions=jnp.asarray(act),
                         valid=jnp.ones((n, t), bool), omega=jnp.full((n, t), 4.0),
                         subtask=jnp.zeros((n, t), jnp.int32), stage=jnp.zeros((n, t), jnp.int32),
                         lengths=jnp.full((n,), t, jnp.int32))


def _differ(a, b) -> bool:
    return any(not np.allclose(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_fewshot_lowers_its_loss_and_moves_only_the_policy():
    method = make_method("duskill", CFG)
    skill = jax.jit(method.init)(jax.random.PRNGKey(0))  # jitted: one compile, not op by op
    policy0 = method.init_policy(skill, None, None)
    # the policy starts as a copy of the priors
    assert set(policy0) == {"pi_rho", "pi_sigma"}
    for name, prior in (("pi_rho", "prior_rho"), ("pi_sigma", "prior_sigma")):
        for a, b in zip(jax.tree.leaves(policy0[name]), jax.tree.leaves(skill[prior])):
            np.testing.assert_array_equal(a, b)
    stack = stack_datasets([_demos(0.5)], CFG.horizon)
    steps = 200
    fit = jax.jit(make_fewshot_fit(method, stack, FewShotConfig(steps=steps, batch_size=16)))
    policy, trace = fit(skill, policy0, jnp.int32(0), jax.random.PRNGKey(1))
    rec = np.asarray(trace["rec"])
    assert rec.shape == (steps,) and np.all(np.isfinite(rec))
    np.testing.assert_array_equal(rec, np.asarray(trace["loss"]))  # the loss is L_rec
    # few-shot training lowers its loss: L_rec on the same 512 windows and 64 keys (of the
    # diffusion steps, noises and latents) before and after, so that only the policy differs
    window = stack.sample(jnp.int32(0), jax.random.PRNGKey(2), 512)
    keys = jax.random.split(jax.random.PRNGKey(3), 64)
    loss = jax.jit(lambda pol: jnp.mean(jax.vmap(
        lambda k: method.fewshot_loss(pol, skill, window, k)[0])(keys)))
    before, after = float(loss(policy0)), float(loss(policy))
    assert after < 0.97 * before, (before, after)
    # the policy moved away from the priors
    assert _differ(policy["pi_rho"], policy0["pi_rho"])
    assert _differ(policy["pi_sigma"], policy0["pi_sigma"])
    # the skill model the policy acts with: the pretrained encoders and decoder, exactly,
    # and the fine-tuned policy in the priors' place
    merged = merge_policy(skill, policy)
    for name in skill:
        want = policy[name.replace("prior", "pi")] if name.startswith("prior") else skill[name]
        for a, b in zip(jax.tree.leaves(merged[name]), jax.tree.leaves(want)):
            np.testing.assert_array_equal(a, b)
    # the skill model gets no gradient from the few-shot loss, nor through the whole fit
    grads = jax.jit(jax.grad(lambda s: method.fewshot_loss(policy, s, window,
                                                           jax.random.PRNGKey(3))[0]))(skill)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads))
    short = make_fewshot_fit(method, stack, FewShotConfig(steps=2, batch_size=8))
    grads = jax.jit(jax.grad(lambda s: sum(
        jnp.sum(x) for x in jax.tree.leaves(short(s, policy0, jnp.int32(0),
                                                  jax.random.PRNGKey(4))[0]))))(skill)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads))


def test_shared_trainer_fine_tunes_each_run_on_its_own_demos():
    cfg = dataclasses.replace(CFG, batch_size=16)
    method = make_method("duskill", cfg)
    sets = [_demos(-0.5, seed=0), _demos(0.5, seed=1)]
    stack = stack_datasets(sets, cfg.horizon)
    params = jax.tree.map(lambda x: jnp.stack([x, x]),
                          jax.jit(method.init)(jax.random.PRNGKey(0)))
    policy = init_policies(method, params, [0, 1], sets, [None, None])
    config = FewShotConfig(steps=300, batch_size=16)
    train = make_fewshot_trainer(method, stack, config)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    # the demos are not baked in
    assert largest_inner_constant(train, params, policy, jnp.asarray([0, 1], jnp.int32),
                                  keys) < stack.data.actions.size
    # run 0 on set 1 and run 1 on set 0: each run reads the set its demo_index names
    tuned, metrics = train(params, policy, jnp.asarray([1, 0], jnp.int32), keys)
    assert np.all(np.asarray(metrics["last_rec"]) < np.asarray(metrics["first_rec"]))
    # each run is the single-run fit on its own set with its own key
    fit = jax.jit(make_fewshot_fit(method, stack, config))
    for run, demo in ((0, 1), (1, 0)):
        one = lambda tree: jax.tree.map(lambda x: x[run], tree)  # noqa: E731
        alone, _ = fit(one(params), one(policy), jnp.int32(demo), keys[run])
        for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(one(tuned))):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    # different demos give different policies from the same start
    assert _differ(jax.tree.map(lambda x: x[0], tuned), jax.tree.map(lambda x: x[1], tuned))
    with pytest.raises(ValueError, match="steps"):
        FewShotConfig(steps=0)
