"""One process of tests/test_multiprocess.py: a tiny dataset suite, an evaluation, a
pretraining, a few-shot fine-tuning and its evaluation, and an online run, on whatever
devices and processes the environment gives (XLA_FLAGS' forced CPU devices; the JAX_*
variables of duskill_base.distributed, or none for a run of one process)::

  python -m duskill_base.distributed --processes 2 --cpu-devices 2 -- \\
      python tests/multiprocess_worker.py OUT

Every process writes ``OUT/process<i>.json``: the devices it saw, the manifest's datasets
it returned, the evaluation's scores, how many dataset files it wrote itself, what the
training stages returned (digests of their parameters and states, their logs without
times), the lines they logged, and what it did under OUT (``written``: the files it
opened for writing, the paths it moved things to and those it made or removed, from
Python's audit events, orbax's own and the run logs' included); process 0 also writes
``OUT/evaluation.npz`` (every leaf of the evaluation's final TaskState) and the suite
under ``OUT/data``.

The suite is 3 few-shot sets of speed/source, 1 trajectory each plus a spare: one round
of 6 lanes (padded to 8 over 4 devices) through the 150-step collector of
tests/shared_programs.py, with every episode counted as a success (150 steps complete no
four stages; tests/test_experts.py counts them so too). The evaluation is the matched
scripted expert as a method: 3 runs (padded to 4) of 2 episodes each, 150 steps.

The training stages (:func:`train_stages`, into ``OUT/pt``, ``OUT/fs`` and ``OUT/online``)
are tests/fault_worker.py's tiny runs with 4 runs each, one per device: DuSkill pretrained
on the first few-shot set for 2 chunks, stopped after the first and resumed from its
checkpoint (the runs spread over every process's devices); 4 few-shot steps on the
second set and 1 episode of 40 steps per seed in MJX; and 4 BC+SAC runs on
fault_worker's point task, stopped after a chunk and resumed.
"""

from __future__ import annotations

import json
import os
import sys
from types import SimpleNamespace

import numpy as np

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


def audit_writes(root: str) -> dict:
    """Starts recording what this process does under ``root`` from Python (its audit
    events): the files it opens for writing (open, os.open), the paths it moves things to
    (os.rename, os.replace) and those it makes or removes (os.mkdir, os.remove, os.rmdir,
    shutil.rmtree); paths relative to ``root``."""
    root = os.path.abspath(root)
    seen = {"opened": set(), "moved_to": set(), "made_or_removed": set()}
    writing = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC

    def note(kind, path):
        if isinstance(path, (str, bytes, os.PathLike)):
            path = os.path.abspath(os.fsdecode(path))
            if path.startswith(root + os.sep):
                seen[kind].add(os.path.relpath(path, root))

    def hook(event, args):
        if event == "open" and isinstance(args[2], int) and args[2] & writing:
            note("opened", args[0])
        elif event == "os.rename":
            note("made_or_removed", args[0])
            note("moved_to", args[1])
        elif event in ("os.mkdir", "os.remove", "os.rmdir", "shutil.rmtree"):
            note("made_or_removed", args[0])

    sys.addaudithook(hook)
    return seen


def _untimed(rows):
    """Log rows or records without their wall times and folders (which differ by run)."""
    if isinstance(rows, dict):
        return {k: _untimed(v) for k, v in rows.items()
                if "wall" not in k and k not in ("checkpoint", "data", "device")}
    if isinstance(rows, list):
        return [_untimed(r) for r in rows]
    return rows


def train_stages(out: str, data: str, manifest: dict) -> dict:
    """Pretraining (stopped and resumed), few-shot, evaluation and online (stopped and
    resumed) into ``out``; what each returned."""
    import fault_worker
    import jax
    import jax.numpy as jnp

    from duskill_mjx.data import stack_datasets, to_device
    from duskill_mjx.fewshot import FewShotConfig
    from duskill_mjx.methods.bc import BCConfig, make_bc_method
    from duskill_mjx.online import make_train
    from duskill_mjx.online_state import RunInputs
    from experts.manifest import load_dataset
    from train import adapt
    from train.adapt import evaluate_run, fewshot_run
    from train.checkpoints import tree_digest
    from train.online import run_online
    from train.pretrain import PretrainConfig, load_pretrained, pretrain

    first, second = (e["configs"][0] for e in manifest["datasets"][:2])
    name = lambda c: f"{c['sequence']}_{'-'.join(str(int(w)) for w in c['omega'])}"  # noqa: E731
    traj = load_dataset(data, "speed", "source", "fewshot", name(first))
    cfg = PretrainConfig(steps=4, chunk=2, seeds=4,
                         checkpoint_dir=os.path.join(out, "pt", "checkpoints"))
    msgs = []
    pretrain(fault_worker.MODEL, to_device(traj), cfg, log=msgs.append, stop_after_chunks=1)
    state, rows = pretrain(fault_worker.MODEL, to_device(traj), cfg, log=msgs.append)
    _, loaded, _ = load_pretrained(os.path.join(out, "pt"))
    record = dict(messages=msgs, pretrain=dict(
        params=tree_digest(state.params), loaded=tree_digest(loaded), logs=_untimed(rows)))

    fs = os.path.join(out, "fs")
    record["fewshot"] = _untimed(fewshot_run(
        os.path.join(out, "pt", "checkpoints"), data, "speed", "source", name(second), fs,
        FewShotConfig(steps=4, batch_size=8), chunk=2, log=msgs.append))
    seen = {}  # what the evaluation read back (the policies) and played (its final states)

    def evaluate_runs(env, method, params, policy, *rest, **kw):
        final = run_episodes(env, method, params, policy, *rest, **kw)
        seen.update(params=tree_digest(params), policy=tree_digest(policy),
                    final=tree_digest(final))
        return final

    run_episodes, adapt.evaluate_runs = adapt.evaluate_runs, evaluate_runs
    record["evaluation"] = dict(_untimed(evaluate_run(fs, episodes=1, max_steps=40,
                                                      log=msgs.append)), **seen)

    # fault_worker.online's BC+SAC on the point task, with 4 runs
    method = make_bc_method(BCConfig(obs_size=4, action_size=2, hidden=16, depth=1,
                                     batch_size=8))
    demos = stack_datasets([_point_demo(np.random.default_rng(0), 12)], method.horizon)
    trainer = make_train(fault_worker.ONLINE, fault_worker.PointEnv(), method,
                         method.online_agent(), demos)
    params = jax.jit(method.init)(jax.random.PRNGKey(0))
    four = lambda x: jnp.stack([jnp.asarray(x)] * 4)  # noqa: E731
    runs = RunInputs(params=jax.tree.map(four, params), env_params=four(jnp.zeros(())),
                     demo_index=jnp.zeros((4,), jnp.int32))
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    kw = dict(checkpoint_dir=os.path.join(out, "online", "checkpoints"),
              identity={"test": "processes"}, log=msgs.append)
    run_online(trainer, keys, runs, stop_after_chunks=1, **kw)
    state, logs = run_online(trainer, keys, runs, **kw)
    record["online"] = dict(state=tree_digest(state), logs=_untimed(logs))
    return record


def _point_demo(rng, t: int):
    """fault_worker.online's one demonstration of the point task, ``t`` steps."""
    import jax.numpy as jnp

    from duskill_mjx.data import DeviceDataset

    return DeviceDataset(
        observations=jnp.asarray(rng.uniform(-1, 1, (1, t + 1, 4)), jnp.float32),
        actions=jnp.asarray(np.tanh(rng.normal(size=(1, t, 2))), jnp.float32),
        valid=jnp.ones((1, t), bool), omega=jnp.full((1, t), 4.0),
        subtask=jnp.zeros((1, t), jnp.int32), stage=jnp.zeros((1, t), jnp.int32),
        lengths=jnp.full((1,), t, jnp.int32))


def cache_every_process() -> None:
    """Lets every process of the run write its compiles to JAX's persistent cache.

    JAX writes entries from process 0 alone (jax/_src/compiler.py's ``_cache_write``),
    and on a CPU the keys of a run of several processes differ by process (they hash the
    compile options and the devices as that process sees them), so process 1 found none
    and compiled every program of this worker in each run (about 150 CPU-s). Here the
    other processes write their own entries too, under their own keys (no file is
    written by two processes), and read them back in the next run as process 0 does.
    """
    from jax._src import compilation_cache, compiler
    from jax._src import distributed as jax_distributed

    write = getattr(compiler, "_cache_write", None)
    if write is None or jax_distributed.global_state.process_id == 0:
        return

    def every_process(cache_key, compile_time_secs, module_name, backend, executable,
                      host_callbacks):
        import jax

        if (host_callbacks or compile_time_secs
                < jax.config.jax_persistent_cache_min_compile_time_secs):
            return write(cache_key, compile_time_secs, module_name, backend, executable,
                         host_callbacks)  # not written, for the reason process 0 logs
        compilation_cache.put_executable_and_time(cache_key, module_name, executable,
                                                  backend, int(compile_time_secs))

    compiler._cache_write = every_process


def main(out: str) -> None:
    written = audit_writes(out)
    joined = distributed.initialize_from_env()
    cache_every_process()
    import jax
    import jax.numpy as jnp
    from shared_programs import COLLECTOR

    import envs
    from duskill_mjx.evaluate import EvalConfig, evaluate_runs
    from experts import dataset_format as fmt
    from experts import datasets
    from experts.datasets import SuiteRequest, generate_suite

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
    final = evaluate_runs(env, scripted_method(env.config), jnp.zeros(RUNS), dict(task=tasks),
                          tasks, keys, EvalConfig(max_steps=HORIZON, chunk=50))
    final = jax.device_get(final)
    scores = np.asarray(final.completed).sum(-1)
    index = jax.process_index()
    record = dict(joined=joined, process=index, processes=jax.process_count(),
                  devices=jax.device_count(), local_devices=jax.local_device_count(),
                  datasets=manifest["datasets"], files_written=len(saved),
                  scores=scores.tolist(), steps=np.asarray(final.t).tolist())
    record.update(train_stages(out, os.path.join(out, "data"), manifest))
    record["written"] = {k: sorted(v) for k, v in written.items()}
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
