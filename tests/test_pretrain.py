"""Pretraining loop: chunks under jit, seeds under vmap, checkpoint and exact resume."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import DeviceDataset
from train.pretrain import PretrainConfig, make_pretrain, pretrain, run_keys

TINY = DuSkillConfig(hidden=16, depth=2, horizon=4, latent_rho=4, latent_sigma=4,
                     batch_size=8, diffusion_steps=5, obs_size=6, action_size=2, num_steps=12)


def _dataset(n=6, t=20):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, t + 1, TINY.obs_size)).astype(np.float32)
    omega = np.repeat(rng.choice([0.0, 4.0, 8.0], size=(n, 1)), t, axis=1).astype(np.float32)
    actions = np.tanh(obs[:, :-1, :TINY.action_size] + omega[..., None] / 8).astype(np.float32)
    lengths = np.full(n, t, np.int32)
    return DeviceDataset(observations=jnp.asarray(obs), actions=jnp.asarray(actions),
                         valid=jnp.ones((n, t), bool), omega=jnp.asarray(omega),
                         subtask=jnp.zeros((n, t), jnp.int32), stage=jnp.zeros((n, t), jnp.int32),
                         lengths=jnp.asarray(lengths))


def _leaves(state):
    return [np.asarray(x) for x in jax.tree.leaves(state.params)]


# Every pretrain() call below trains 2 seeds in chunks of 4 steps (the unroll test adds its
# own chunk program): the same init and chunk programs, compiled once (pretrain() traces
# anew each call; the persistent cache serves the compile).


@pytest.fixture(scope="module")
def uninterrupted():
    """12 steps of 2 seeds in chunks of 4, no checkpoints: (final state, chunk logs)."""
    return pretrain(TINY, _dataset(), PretrainConfig(chunk=4, seeds=2), log=lambda m: None)


def test_resume_equals_uninterrupted(tmp_path, uninterrupted):
    data = _dataset()
    full, logs = uninterrupted
    assert [r["step"] for r in logs] == [4, 8, 12]
    assert np.asarray(full.step).tolist() == [12, 12]
    # Two seeds train to different parameters.
    assert not np.allclose(_leaves(full)[0][0], _leaves(full)[0][1])

    ckpt = dict(checkpoint_dir=str(tmp_path / "ckpt"))
    part, _ = pretrain(TINY, data, PretrainConfig(chunk=4, seeds=2, **ckpt), log=lambda m: None,
                       stop_after_chunks=2)  # "killed" after step 8
    assert np.asarray(part.step).tolist() == [8, 8]
    msgs = []
    resumed, logs = pretrain(TINY, data, PretrainConfig(chunk=4, seeds=2, **ckpt), log=msgs.append)
    assert any("resumed from step 8" in m for m in msgs)
    # the whole run's rows: the checkpoint's, then this call's, as the uninterrupted run's
    assert [r["step"] for r in logs] == [4, 8, 12]
    assert ([{k: v for k, v in r.items() if k != "wall_s"} for r in logs]
            == [{k: v for k, v in r.items() if k != "wall_s"} for r in uninterrupted[1]])
    for a, b in zip(_leaves(full), _leaves(resumed)):
        np.testing.assert_array_equal(a, b)
    # placed as the fresh run's state (orbax restores committed arrays), so the resumed
    # chunks ran the program the fresh run compiled, not one of their own
    assert ([x.committed for x in jax.tree.leaves(resumed)]
            == [x.committed for x in jax.tree.leaves(full)])


def test_checkpoint_of_another_config_is_refused(tmp_path):
    data = _dataset()
    ckpt = str(tmp_path / "ckpt")
    cfg = PretrainConfig(chunk=4, seeds=2, checkpoint_dir=ckpt)
    pretrain(TINY, data, cfg, log=lambda m: None, stop_after_chunks=1)
    other = DuSkillConfig(**{**TINY.__dict__, "lr": 3e-4})
    with pytest.raises(ValueError, match="another model config"):
        pretrain(other, data, cfg, log=lambda m: None)


def test_moved_checkpoint_resumes(tmp_path):
    """The checkpoints' folder and bookkeeping are not the run's identity: a run folder
    copied elsewhere, resumed with another checkpoint_every, goes on from its step."""
    import shutil

    data = _dataset()
    first = str(tmp_path / "a")
    pretrain(TINY, data, PretrainConfig(chunk=4, seeds=2, checkpoint_dir=first),
             log=lambda m: None, stop_after_chunks=1)
    moved = str(tmp_path / "b")
    shutil.copytree(first, moved)
    msgs = []
    _, logs = pretrain(TINY, data, PretrainConfig(chunk=4, seeds=2, checkpoint_dir=moved,
                                                  checkpoint_every=2), log=msgs.append)
    assert any("resumed from step 4" in m for m in msgs)
    assert [r["step"] for r in logs] == [4, 8, 12]


def test_bad_schedule_raises():
    with pytest.raises(ValueError, match="chunk"):
        PretrainConfig(chunk=0)
    with pytest.raises(ValueError, match="multiple"):
        pretrain(TINY, _dataset(), PretrainConfig(steps=10, chunk=4), log=lambda m: None)


def test_unrolled_scan_trains_the_same_steps(uninterrupted):
    """unroll changes how the loop is compiled, not what it computes (to float rounding);
    unroll 3 of a 4-step chunk: an unrolled body and a remainder."""
    plain, _ = uninterrupted
    unrolled, _ = pretrain(TINY, _dataset(), PretrainConfig(chunk=4, seeds=2, unroll=3),
                           log=lambda m: None)
    assert np.asarray(unrolled.step).tolist() == [12, 12]
    for a, b in zip(_leaves(plain), _leaves(unrolled)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="unroll"):
        PretrainConfig(unroll=0)


def test_datasets_are_an_argument_of_the_program_not_a_constant():
    """A captured dataset would be baked into the compiled chunk (GBs for Table 1's stacks)."""
    from program_consts import largest_inner_constant

    data = _dataset()
    cfg = PretrainConfig(chunk=2, seeds=2)
    init, run_chunk = make_pretrain(TINY, data, cfg)
    state = init(*run_keys(cfg))
    assert largest_inner_constant(run_chunk, state) < data.actions.size


def test_a_run_does_not_depend_on_the_datasets_stacked_beside_it(uninterrupted):
    """A table pass pretrains every missing cell in one stack, padded to the largest set:
    a run must train as it would alone (the same windows for its key), so that a cell's
    models do not depend on which other cells were computed with it."""
    from duskill_mjx.data import stack_datasets

    alone, _ = uninterrupted
    bigger = _dataset(n=9, t=24)  # more and longer trajectories: pads the first set
    both, _ = pretrain(TINY, stack_datasets([_dataset(), bigger], TINY.horizon),
                       PretrainConfig(chunk=4, seeds=2), log=lambda m: None)
    for a, b in zip(_leaves(alone), _leaves(both)):
        np.testing.assert_allclose(a, b[:2], rtol=1e-4, atol=1e-5)
