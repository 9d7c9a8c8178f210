"""One process of tests/test_multiprocess.py: a tiny dataset suite and an evaluation, on
whatever devices and processes the environment gives (XLA_FLAGS' forced CPU devices; the
JAX_* variables of duskill_base.distributed, or none for a run of one process)::

  python -m duskill_base.distributed --processes 2 --cpu-devices 2 -- \\
      python tests/multiprocess_worker.py OUT

Every process writes ``OUT/process<i>.json``: the devices it saw, the manifest's datasets
it returned, the evaluation's scores and how many dataset files it wrote itself; process
0 also writes ``OUT/evaluation.npz`` (every leaf of the evaluation's final TaskState) and
the suite under ``OUT/data``.

The suite is 3 few-shot sets of speed/source, 1 trajectory each plus a spare: one round
of 6 lanes (padded to 8 over 4 devices) through the 150-step collector of
tests/shared_programs.py, with every episode counted as a success (150 steps complete no
four stages; tests/test_experts.py counts them so too). The evaluation is the matched
scripted expert as a method: 3 runs (padded to 4) of 2 episodes each, 150 steps.
"""

from __future__ import annotations

import json
import os
import sys
from types import SimpleNamespace

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.dirname(_HERE), _HERE]

from duskill_base import distributed  # noqa: E402

RUNS, EPISODES, HORIZON = 3, 2, 150
SUITE = dict(domains=("speed",), levels=("source",), splits=("fewshot",),
             fewshot_per_config=1, spare_per_config=1, max_rounds=1, max_steps=HORIZON)


def scripted_method(env_config):
    """The matched scripted expert as a Method: its policy is the run's task; the active
    stage comes from the observation's sub-task one-hot."""
    import jax.numpy as jnp

    from duskill_mjx.method import Method
    from envs.observation import OBS_SLICES
    from experts.scripted import expert_action

    def act(params, policy, obs, t, carry, key):
        active = jnp.argmax(obs[OBS_SLICES["active_subtask"]])
        stage = jnp.argmax(policy["task"].sequence == active)
        task = SimpleNamespace(params=policy["task"], stage=stage, stage_step=jnp.int32(1),
                               t=t, prev_action=jnp.zeros(4))
        return expert_action(obs, task, env_config), carry

    return Method(name="scripted expert", config=None, horizon=1, init=None,
                  pretrain_loss=None, init_policy=None, fewshot_loss=None,
                  init_carry=lambda: jnp.zeros(()), act=act)


def main(out: str) -> None:
    joined = distributed.initialize_from_env()
    import jax
    import jax.numpy as jnp
    import numpy as np

    import envs
    from duskill_mjx.evaluate import EvalConfig, evaluate_runs
    from experts import dataset_format as fmt
    from experts import datasets
    from experts.datasets import SuiteRequest, generate_suite
    from shared_programs import COLLECTOR

    env = envs.MultiStageEnv()
    collect = datasets.cached_collector(env, COLLECTOR)

    def all_succeed(keys, params, expert_omega, slots=None):
        rollout = collect(keys, params, expert_omega, slots=slots)
        return rollout.replace(stages_completed=jnp.full_like(rollout.stages_completed, 4))

    datasets.cached_collector = lambda env_, cfg: all_succeed
    saved = []
    save_npz = fmt.save_npz

    def counting_save(path, traj):
        saved.append(path)
        return save_npz(path, traj)

    fmt.save_npz = counting_save
    manifest = generate_suite(os.path.join(out, "data"), SuiteRequest(**SUITE), env=env,
                              collector_config=COLLECTOR, log=lambda m: print(m, flush=True))

    tasks = envs.stack_params([
        envs.make_params("drawer-puck-button-door", d, w)
        for d, w in (("speed", 8.0), ("energy", 2.0), ("wind", 4.0))][:RUNS])
    keys = jax.random.split(jax.random.PRNGKey(5), RUNS * EPISODES).reshape(RUNS, EPISODES, -1)
    final = evaluate_runs(env, scripted_method(env.config), jnp.zeros(RUNS), dict(task=tasks), tasks,
                          keys, EvalConfig(max_steps=HORIZON, chunk=50))
    final = jax.device_get(final)
    scores = np.asarray(final.completed).sum(-1)
    index = jax.process_index()
    record = dict(joined=joined, process=index, processes=jax.process_count(),
                  devices=jax.device_count(), local_devices=jax.local_device_count(),
                  datasets=manifest["datasets"], files_written=len(saved),
                  scores=scores.tolist(), steps=np.asarray(final.t).tolist())
    with open(os.path.join(out, f"process{index}.json"), "w") as f:
        json.dump(record, f)
    if index == 0:
        leaves = jax.tree_util.tree_leaves_with_path(final)
        np.savez(os.path.join(out, "evaluation.npz"),
                 **{jax.tree_util.keystr(k): np.asarray(v) for k, v in leaves})
    print(f"process {index}: {len(manifest['datasets'])} datasets, scores {scores.tolist()}",
          flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
