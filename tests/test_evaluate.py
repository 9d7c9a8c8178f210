"""Evaluation rollouts of a (tiny, untrained) skill policy in the MJX env."""

import jax
import numpy as np
import pytest

import envs
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.duskill import make_duskill
from duskill_mjx.evaluate import EvalConfig, make_evaluator
from duskill_mjx.fewshot import make_fewshot

CFG = DuSkillConfig(hidden=8, depth=1, horizon=4, latent_rho=2, latent_sigma=2,
                    diffusion_steps=3)


def test_evaluator_runs_and_is_deterministic():
    env = envs.MultiStageEnv()
    model = make_duskill(CFG)
    fs = make_fewshot(CFG, model)
    skill = model.init(jax.random.PRNGKey(0))
    policy = fs.init_policy(skill)
    evaluate = make_evaluator(env, model, fs, CFG, EvalConfig(max_steps=8, chunk=4))
    params = envs.stack_params([envs.make_params("drawer-puck-button-door", "wind", 2.0)])
    keys = jax.random.split(jax.random.PRNGKey(1), 1)
    a = jax.device_get(evaluate(skill, policy, keys, params))
    b = jax.device_get(evaluate(skill, policy, keys, params))
    assert a.t.tolist() == [8]
    np.testing.assert_array_equal(a.prev_frame, b.prev_frame)
    assert np.all(np.isfinite(a.prev_frame)) and np.all(np.abs(a.prev_action) <= 1.0)
    assert not bool(a.nonfinite[0])


def test_size_mismatch_raises():
    env = envs.MultiStageEnv()
    cfg = DuSkillConfig(obs_size=10)
    model = make_duskill(cfg)
    with pytest.raises(ValueError, match="do not match the env"):
        make_evaluator(env, model, make_fewshot(cfg, model), cfg)
