"""The skill-level transitions the online trainer stores, on a toy env whose observations
say which lane and which step they come from (so every replay row can be checked).

The toy env: obs = [lane id, t, T_end, 0], reward t after step t (1, 2, ...), a true end at
t == T_end and a time limit at t == episode_length (7), which sets done with
info['truncation'] 1 unless the true end falls on the same step (as envs.MultiStageEnv).
Its privileged state is [t, T_end - t, 7 - t] of the pipeline state. A skill decision
spans h = 3 env steps, so episodes end inside decisions, at the time limit and at true
ends.
"""

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State

from duskill_mjx.config import DuSkillConfig
from duskill_mjx.methods import make_method
from duskill_mjx.online import make_train
from duskill_mjx.online_config import OnlineConfig
from duskill_mjx.online_state import RunInputs
from duskill_mjx.sac import SACConfig

H = 3
CAP = 7


class LaneTaggedEnv:
    observation_size = 4
    action_size = 2
    episode_length = CAP
    privileged_size = 3

    def privileged_state(self, state):
        _, t, end = state.pipeline_state
        return jnp.stack([t, end - t, CAP - t])

    def reset_with_params(self, key, params):
        k1, k2 = jax.random.split(key)
        uid = jax.random.uniform(k1)
        end = jax.random.randint(k2, (), 2, 12).astype(jnp.float32)  # > 7: time limit first
        return State(pipeline_state=(uid, jnp.float32(0), end),
                     obs=jnp.stack([uid, 0.0, end, 0.0]), reward=jnp.float32(0),
                     done=jnp.float32(0),
                     metrics={"stages_completed": jnp.float32(0), "stages_reached": jnp.float32(0),
                              "reward_dense": jnp.float32(0)},
                     info={"truncation": jnp.float32(0)})

    def step(self, state, action):
        uid, t, end = state.pipeline_state
        t = t + 1
        ended, timed_out = t >= end, t >= self.episode_length
        return state.replace(pipeline_state=(uid, t, end), obs=jnp.stack([uid, t, end, 0.0]),
                             reward=t, done=(ended | timed_out).astype(jnp.float32),
                             metrics=state.metrics,
                             info={"truncation": (timed_out & ~ended).astype(jnp.float32)})


def test_transitions_sum_their_steps_keep_their_lane_and_bootstrap_time_limits():
    """Every replay row: one decision of one lane (s and s' of the same episode), its
    reward the sum of its env steps', terminal only at a true end (done without
    truncation), and the privileged state of s and of s' (the pipeline state's, for the
    critics) beside their observations."""
    cfg = DuSkillConfig(hidden=16, depth=1, horizon=H, latent_rho=2, latent_sigma=2,
                        diffusion_steps=3, obs_size=4, action_size=2, batch_size=8)
    method = make_method("duskill", cfg)
    envs_, iters = 4, 8
    online = OnlineConfig(total_env_steps=envs_ * H * iters * 2, num_envs=envs_,
                          chunk_env_steps=envs_ * H * iters, updates_per_iteration=1,
                          eval_envs=2, warmup_steps=0,
                          sac=SACConfig(hidden=16, depth=1, batch_size=8))
    trainer = make_train(online, LaneTaggedEnv(), method, method.online_agent())
    run = RunInputs(params=jax.jit(method.init)(jax.random.PRNGKey(0)),
                    env_params=jnp.zeros(()), demo_index=jnp.int32(0))
    state, _ = jax.jit(lambda k: trainer.init(k, run, None))(jax.random.PRNGKey(1))
    state, _ = jax.jit(trainer.run_chunk)(state, jnp.int32(iters))
    d = jax.device_get(state.replay.data)
    n = int(state.replay.size)
    assert n == envs_ * iters  # one row per env and decision, none lost or doubled
    obs, nxt = np.asarray(d.obs[:n]), np.asarray(d.next_obs[:n])
    uid, t0, end = obs[:, 0], obs[:, 1], obs[:, 2]
    t1 = nxt[:, 1]
    np.testing.assert_array_equal(nxt[:, 0], uid)  # s' is the same lane's episode
    np.testing.assert_array_equal(nxt[:, 2], end)
    # a decision runs h steps, or fewer where its episode ends (true end or time limit)
    stop = np.minimum(np.minimum(t0 + H, end), CAP)
    np.testing.assert_array_equal(t1, stop)
    # the reward is the sum of its env steps' rewards (t0 + 1 ... t1), none after the end
    np.testing.assert_allclose(np.asarray(d.reward[:n]), (t1 * (t1 + 1) - t0 * (t0 + 1)) / 2)
    # terminal only at a true end (done without truncation), also one on the cap's own
    # step; the time limit is bootstrapped through
    np.testing.assert_array_equal(np.asarray(d.terminal[:n]), (t1 >= end).astype(np.float32))
    assert ((t1 == CAP) & (end == CAP)).any()  # a true end on the cap's step is among them
    # the privileged state of s and of s', the env's function of its pipeline state
    priv, next_priv = np.asarray(d.privileged[:n]), np.asarray(d.next_privileged[:n])
    np.testing.assert_array_equal(priv, np.stack([t0, end - t0, CAP - t0], axis=1))
    np.testing.assert_array_equal(next_priv, np.stack([t1, end - t1, CAP - t1], axis=1))
    # the set holds all three kinds of decision end
    assert (t1 - t0 == H).any() and ((t1 >= end) & (t1 - t0 < H)).any()
    assert ((t1 == CAP) & (end > CAP)).any()
    # a row after an episode's end starts its lane's next episode at t = 0
    assert (t0 == 0).sum() > envs_
