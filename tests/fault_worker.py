"""The tiny runs of tests/test_faults.py: a pretraining, a few-shot fine-tuning and an online
run, each checkpointed in its run folder. The tests call them in their own process (the
uninterrupted runs and the resumes) and as ``python tests/fault_worker.py KIND ...`` in a
subprocess that they SIGKILL part way: run so, the worker sleeps after each chunk's log
line (after the chunk's log row is written, before its checkpoint is saved), which leaves
the test time to kill it there.
"""

import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State

import envs
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import DeviceDataset, stack_datasets, to_device
from duskill_mjx.fewshot import FewShotConfig
from duskill_mjx.methods.bc import BCConfig, make_bc_method
from duskill_mjx.online import make_train
from duskill_mjx.online_config import OnlineConfig
from duskill_mjx.online_state import RunInputs
from duskill_mjx.sac import SACConfig
from experts.manifest import load_dataset
from train.adapt import fewshot_run
from train.online import run_online
from train.pretrain import PretrainConfig, data_identity, pretrain

# the synthetic dataset root of tests/dataset_helpers.build_root: speed/level2
DOMAIN, LEVEL = "speed", "level2"
MODEL = DuSkillConfig(hidden=16, depth=2, horizon=4, latent_rho=4, latent_sigma=4,
                      batch_size=8, diffusion_steps=5, obs_size=envs.OBS_SIZE,
                      action_size=envs.ACTION_SIZE)
PRETRAIN = dict(steps=12, chunk=4, seeds=2)  # 3 chunks, a checkpoint after each
FEWSHOT = FewShotConfig(steps=12, batch_size=8)
FEWSHOT_CHUNK = 4


def pretrain_run(root: str, out: str, log=lambda m: None):
    """Pretrains MODEL on the root's training set, checkpoints in ``out/checkpoints``."""
    traj = load_dataset(root, DOMAIN, LEVEL, "train")
    cfg = PretrainConfig(**PRETRAIN, checkpoint_dir=os.path.join(out, "checkpoints"))
    return pretrain(MODEL, to_device(traj), cfg, log=log,
                    data_id=data_identity(root, DOMAIN, LEVEL))


def fewshot_target() -> str:
    from dataset_helpers import FEWSHOT as TARGETS

    return TARGETS[0].name


def fewshot(pretrained: str, root: str, out: str, log=lambda m: None):
    """Fine-tunes the pretraining run in ``pretrained`` on the root's first few-shot set."""
    return fewshot_run(os.path.join(pretrained, "checkpoints"), root, DOMAIN, LEVEL,
                       fewshot_target(), out, FEWSHOT, log=log, chunk=FEWSHOT_CHUNK)


class PointEnv:
    """A pure-JAX 2-D point reaching a random goal in 10 steps (the online trainer's env
    contract, as tests/test_online.py's)."""

    observation_size = 4
    action_size = 2
    episode_length = 10
    privileged_size = 1

    def privileged_state(self, state):
        return state.pipeline_state[2].astype(jnp.float32)[None] / self.episode_length

    def reset_with_params(self, key, params):
        pos, goal = jnp.split(jax.random.uniform(key, (4,), minval=-1.0, maxval=1.0), 2)
        zero = jnp.float32(0)
        return State(pipeline_state=(pos, goal, jnp.int32(0)), obs=jnp.concatenate([pos, goal]),
                     reward=zero, done=zero,
                     metrics={"stages_completed": zero, "stages_reached": zero,
                              "reward_dense": zero}, info={"truncation": zero})

    def step(self, state, action):
        pos, goal, t = state.pipeline_state
        pos = jnp.clip(pos + 0.2 * jnp.clip(action, -1.0, 1.0), -1.5, 1.5)
        dist = jnp.linalg.norm(pos - goal)
        t = t + 1
        done = (t >= self.episode_length).astype(jnp.float32)
        near = (dist < 0.1).astype(jnp.float32)
        return state.replace(pipeline_state=(pos, goal, t), obs=jnp.concatenate([pos, goal]),
                             reward=-dist, done=done, info={"truncation": done},
                             metrics={"stages_completed": near, "stages_reached": near,
                                      "reward_dense": -dist})


ONLINE = OnlineConfig(total_env_steps=48, num_envs=2, chunk_env_steps=16,
                      updates_per_iteration=2, eval_envs=2, max_steps=10, warmup_steps=3,
                      sac=SACConfig(hidden=16, depth=1, batch_size=8))


def online(out: str, log=lambda m: None):
    """Two BC+SAC runs on the point task (3 chunks), checkpoints in ``out/checkpoints``."""
    method = make_bc_method(BCConfig(obs_size=4, action_size=2, hidden=16, depth=1,
                                     batch_size=8))
    rng = np.random.default_rng(0)
    t = 12
    demos = stack_datasets([DeviceDataset(
        observations=jnp.asarray(rng.uniform(-1, 1, (1, t + 1, 4)), jnp.float32),
        actions=jnp.asarray(np.tanh(rng.normal(size=(1, t, 2))), jnp.float32),
        valid=jnp.ones((1, t), bool), omega=jnp.full((1, t), 4.0),
        subtask=jnp.zeros((1, t), jnp.int32), stage=jnp.zeros((1, t), jnp.int32),
        lengths=jnp.full((1,), t, jnp.int32))], method.horizon)
    trainer = make_train(ONLINE, PointEnv(), method, method.online_agent(), demos)
    params = jax.jit(method.init)(jax.random.PRNGKey(0))
    stack = lambda x: jnp.stack([jnp.asarray(x)] * 2)  # noqa: E731
    runs = RunInputs(params=jax.tree.map(stack, params), env_params=stack(jnp.zeros(())),
                     demo_index=jnp.zeros((2,), jnp.int32))
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    return run_online(trainer, keys, runs, checkpoint_dir=os.path.join(out, "checkpoints"),
                      identity={"test": "faults"}, log=log)


def _sleepy(marker: str, seconds: float):
    def log(message: str) -> None:
        print(message, flush=True)
        if message.lstrip().startswith(marker):
            time.sleep(seconds)
    return log


if __name__ == "__main__":
    kind, args = sys.argv[1], sys.argv[2:]
    if kind == "pretrain":
        pretrain_run(*args, log=_sleepy("step", 3.0))
    elif kind == "fewshot":
        fewshot(*args, log=_sleepy("few-shot step", 3.0))
    elif kind == "online":
        online(*args, log=_sleepy("chunk", 3.0))
    else:
        raise SystemExit(f"unknown kind {kind!r}")
