"""Linear probes, projections and the embedding report (CPU, tiny models, no MJX)."""

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from duskill_mjx import probes
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import DeviceDataset
from duskill_mjx.duskill import make_duskill
from train.embeddings import OUTPUT_FILES, embedding_report, sample_windows

TINY = DuSkillConfig(hidden=16, depth=2, horizon=4, latent_rho=4, latent_sigma=4,
                     batch_size=8, diffusion_steps=5, obs_size=6, action_size=2, num_steps=4)


def _clusters(n, classes, dim, seed, spread=3.0):
    rng = np.random.default_rng(seed)
    y = rng.integers(0, classes, n)
    centers = rng.normal(size=(classes, dim)) * spread
    return (centers[y] + rng.normal(size=(n, dim))).astype(np.float32), y


def test_probe_separates_linear_clusters():
    x, y = _clusters(900, 4, 8, seed=0)
    r = probes.probe_accuracy(x, y, jax.random.PRNGKey(0))
    assert r["test_accuracy"] > 0.97 and r["train_accuracy"] > 0.97
    assert r["chance"] < 0.4
    assert r["n_train"] + r["n_test"] == 900 and r["n_test"] == 270


def test_probe_recovers_labels_that_are_a_linear_function_of_z():
    """Labels argmax(z W + b) of a random W: a linear probe holds them exactly, bar the
    points next to a class boundary; the same labels shuffled across z are at chance."""
    rng = np.random.default_rng(6)
    z = rng.normal(size=(1500, 6)).astype(np.float32)
    y = np.argmax(z @ rng.normal(size=(6, 4)) + rng.normal(size=4) * 0.3, axis=1)
    r = probes.probe_accuracy(z, y, jax.random.PRNGKey(2), config=probes.ProbeConfig(l2=1e-5))
    assert r["test_accuracy"] > 0.95 and r["train_accuracy"] > 0.95, r
    assert r["iterations"] is not None and r["iterations"] < 1000  # L-BFGS converged
    shuffled = probes.probe_accuracy(z, rng.permutation(y), jax.random.PRNGKey(2))
    assert shuffled["test_accuracy"] < shuffled["chance"] + 0.06, shuffled


def test_probe_on_random_labels_is_near_chance():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(1200, 16)).astype(np.float32)
    y = rng.integers(0, 4, 1200)
    r = probes.probe_accuracy(x, y, jax.random.PRNGKey(1))
    assert abs(r["test_accuracy"] - 0.25) < 0.07, r
    assert abs(r["chance"] - 0.25) < 0.07


def test_single_class_label_reports_none_and_bad_input_raises():
    x, _ = _clusters(20, 2, 3, seed=2)
    r = probes.probe_accuracy(x, np.zeros(20, int), jax.random.PRNGKey(0), num_classes=5)
    assert r["test_accuracy"] is None and r["classes_present"] == 1
    with pytest.raises(ValueError, match="labels must be in"):
        probes.probe_accuracy(x, np.full(20, 5), jax.random.PRNGKey(0), num_classes=5)
    with pytest.raises(ValueError, match="test_fraction"):
        probes.ProbeConfig(test_fraction=1.0)
    with pytest.raises(ValueError, match="max_iter"):
        probes.ProbeConfig(max_iter=0)
    with pytest.raises(ValueError, match="not one of"):
        probes.omega_class([4.0, 3.0])


def test_grouped_split_keeps_groups_whole():
    groups = np.repeat(np.arange(10), 7)
    train, test = probes.split_indices(jax.random.PRNGKey(3), 70, 0.3, groups)
    assert np.intersect1d(groups[train], groups[test]).size == 0
    assert np.unique(groups[test]).size == 3 and train.size + test.size == 70
    again = probes.split_indices(jax.random.PRNGKey(3), 70, 0.3, groups)
    other = probes.split_indices(jax.random.PRNGKey(4), 70, 0.3, groups)
    np.testing.assert_array_equal(again[1], test)  # one key, one split
    assert not np.array_equal(other[1], test)
    train, test = probes.split_indices(jax.random.PRNGKey(3), 10, 0.3)
    assert test.size == 3 and np.union1d(train, test).tolist() == list(range(10))


def test_window_labels_drop_rule():
    sub = np.array([[0, 0, 0], [0, 0, 2], [3, 3, -1], [-1, -1, -1], [1, 1, 1], [2, 2, 2]])
    om = np.array([[4, 4, 4], [4, 4, 4], [2, 2, 0], [0, 0, 0], [8, 8, 8], [6, 6, 2]], float)
    s, o, keep = probes.window_labels(sub, om)
    assert keep.tolist() == [True, False, False, False, True, False]
    assert s.tolist() == [0, -1, -1, -1, 1, -1] and o.tolist() == [2, -1, -1, -1, 4, -1]


def test_probe_embeddings_tells_which_latent_holds_which_label():
    rng = np.random.default_rng(4)
    n = 600
    sub = rng.integers(0, 4, n)
    om = rng.choice(probes.OMEGA_CLASSES, n)
    onehot = lambda y, c: np.eye(c)[y] * 4.0
    z_rho = (onehot(sub, 4) + rng.normal(size=(n, 4))).astype(np.float32)
    z_sigma = (onehot(probes.omega_class(om), 5) + rng.normal(size=(n, 5))).astype(np.float32)
    r = probes.probe_embeddings(z_rho, z_sigma, sub, om, jax.random.PRNGKey(0))
    assert r["subtask_from_z_rho"] > 0.9 and r["omega_from_z_sigma"] > 0.9
    assert r["subtask_from_z_sigma"] < 0.4 and r["omega_from_z_rho"] < 0.35
    assert r["windows"] == n and r["dropped"] == 0
    assert 0.15 < r["chance_subtask"] < 0.4 and 0.1 < r["chance_omega"] < 0.35


def test_tsne_and_pca_keep_clusters_apart():
    x, y = _clusters(120, 3, 10, seed=5, spread=4.0)
    for xy in (np.asarray(probes.tsne_2d(x, perplexity=15.0, max_iter=400)),
               np.asarray(probes.pca_2d(x))):
        assert xy.shape == (120, 2) and np.all(np.isfinite(xy))
        d = np.sum((xy[:, None] - xy[None]) ** 2, -1)
        np.fill_diagonal(d, np.inf)
        nearest = np.argsort(d, axis=1)[:, :5]
        assert np.mean(y[nearest] == y[:, None]) > 0.95
    with pytest.raises(ValueError, match="perplexity"):
        probes.tsne_2d(x, perplexity=50.0)
    with pytest.raises(ValueError, match="max_iter"):
        probes.tsne_2d(x, max_iter=100)


def _staged_dataset(n=8, stage_len=10, tail=4, seed=0, cfg=TINY):
    """Trajectories of 4 stages of stage_len steps each, then ``tail`` steps with no stage."""
    rng = np.random.default_rng(seed)
    t = 4 * stage_len + tail
    seqs = np.stack([rng.permutation(4) for _ in range(n)])
    oms = rng.choice(probes.OMEGA_CLASSES, size=(n, 4))
    stage = np.minimum(np.arange(t) // stage_len, 4)[None].repeat(n, 0)
    subtask = np.where(stage < 4, np.take_along_axis(seqs, np.minimum(stage, 3), 1), -1)
    omega = np.where(stage < 4, np.take_along_axis(oms, np.minimum(stage, 3), 1), 0.0)
    obs = rng.normal(size=(n, t + 1, cfg.obs_size)).astype(np.float32)
    obs[:, :-1, :4] += 3.0 * np.eye(4)[np.maximum(subtask, 0)]  # sub-task visible in s
    actions = np.tanh(rng.normal(size=(n, t, cfg.action_size)) + omega[..., None] / 4 - 1)
    return DeviceDataset(observations=jnp.asarray(obs), actions=jnp.asarray(actions, jnp.float32),
                         valid=jnp.ones((n, t), bool), omega=jnp.asarray(omega, jnp.float32),
                         subtask=jnp.asarray(subtask, jnp.int32),
                         stage=jnp.asarray(stage, jnp.int32),
                         lengths=jnp.full((n,), t, jnp.int32))


def test_sample_windows_are_distinct_and_inside_episodes():
    data = _staged_dataset()
    traj, start, obs, actions, omega, subtask = sample_windows(data, 4, 10_000,
                                                               jax.random.PRNGKey(0))
    assert traj.size == 8 * (44 - 4 + 1)  # all windows when more are asked for
    assert len(set(zip(traj.tolist(), start.tolist()))) == traj.size
    assert obs.shape == (traj.size, 4, 6) and np.all(start + 4 <= 44)
    np.testing.assert_array_equal(np.asarray(obs[5]), np.asarray(data.observations)[
        traj[5], start[5]:start[5] + 4])


def test_report_writes_its_files_and_refuses_to_overwrite(tmp_path):
    data = _staged_dataset()
    params = jax.jit(make_duskill(TINY).init)(jax.random.PRNGKey(0))
    out = str(tmp_path / "emb")
    rep = embedding_report(TINY, params, data, out, key=jax.random.PRNGKey(1), windows=200,
                           title="tiny random-init", projection="tsne")
    assert sorted(os.listdir(out)) == sorted(OUTPUT_FILES)
    with open(os.path.join(out, "embeddings.json")) as f:
        saved = json.load(f)
    assert saved["probes"]["subtask_from_z_rho"] == rep["probes"]["subtask_from_z_rho"]
    # 8 trajectories x 4 stage boundaries + the tail: some windows must be dropped.
    assert saved["windows_drawn"] == 200 and 0 < saved["dropped"] < 100
    assert saved["windows"] + saved["dropped"] == 200
    for name in ("subtask_from_z_rho", "subtask_from_z_sigma", "omega_from_z_rho",
                 "omega_from_z_sigma", "chance_subtask", "chance_omega"):
        assert 0.0 <= saved["probes"][name] <= 1.0
    # The sub-task is in the state, so even a random-init encoder carries it linearly.
    assert saved["probes"]["subtask_from_z_rho"] > saved["probes"]["chance_subtask"]
    md = open(os.path.join(out, "embeddings.md")).read()
    assert "| sub-task (4 classes) |" in md and "tiny random-init" in md
    from PIL import Image

    img = Image.open(os.path.join(out, "embeddings.png"))
    assert img.size[0] > 800 and img.size[1] > 400
    arr = np.asarray(img.convert("RGB")).reshape(-1, 3)
    assert len(np.unique(arr, axis=0)) > 8  # points of several colours were drawn
    assert open(os.path.join(out, "embeddings.pdf"), "rb").read(5) == b"%PDF-"
    # The record keeps the points, so the figure can be drawn again from the JSON alone.
    pts = saved["points"]
    assert len(pts["xy_rho"]) == len(pts["subtask"]) == saved["windows"]
    assert set(pts["omega"]) <= set(probes.OMEGA_CLASSES)
    assert [sum(s == i for s in pts["subtask"]) for i in range(4)] == list(
        saved["subtask_counts"].values())
    from train.plots import embedding_figure, figure_bytes

    assert figure_bytes(embedding_figure(saved)) == figure_bytes(embedding_figure(rep))

    before = os.path.getmtime(os.path.join(out, "embeddings.json"))
    with pytest.raises(FileExistsError, match="exists"):
        embedding_report(TINY, params, data, out, key=jax.random.PRNGKey(1), windows=50,
                         projection="pca")
    assert os.path.getmtime(os.path.join(out, "embeddings.json")) == before
    rep2 = embedding_report(TINY, params, data, out, key=jax.random.PRNGKey(1), windows=200,
                            projection="pca", overwrite=True, traj_domain=np.arange(8) % 2)
    assert 0.0 <= rep2["probes"]["domain_from_z_sigma"] <= 1.0
    assert "| domain type |" in open(os.path.join(out, "embeddings.md")).read()
    assert json.load(open(os.path.join(out, "embeddings.json")))["projection"] == "pca"
    # Same key: same windows and split, so the same probe numbers whatever the projection.
    assert rep2["probes"]["omega_from_z_sigma"] == rep["probes"]["omega_from_z_sigma"]
    seeded = jax.tree.map(lambda x: jnp.stack([x, x]), params)
    with pytest.raises(ValueError, match="one seed's params"):
        embedding_report(TINY, seeded, data, str(tmp_path / "x"), key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="projection"):
        embedding_report(TINY, params, data, str(tmp_path / "x"), key=jax.random.PRNGKey(0),
                         projection="umap")


def test_cli_restores_a_pretrain_checkpoint(tmp_path):
    """pretrain (2 seeds) -> on-disk dataset -> `embeddings` on seed index 1."""
    import envs
    from experts import dataset_format as df
    from experts import manifest as mf
    from experts.suite import TaskConfig
    from train.cli_tables import add_embeddings_parser
    from train.embeddings import load_pretrained
    from train.pretrain import PretrainConfig, pretrain

    cfg = DuSkillConfig(**{**TINY.__dict__, "obs_size": envs.OBS_SIZE,
                           "action_size": envs.ACTION_SIZE})
    dev = _staged_dataset(n=6, cfg=cfg)
    traj = df.Trajectories(
        observations=np.asarray(dev.observations), actions=np.asarray(dev.actions),
        rewards=np.zeros(dev.valid.shape, np.float32), valid=np.asarray(dev.valid),
        stage=np.asarray(dev.stage, np.int8), subtask=np.asarray(dev.subtask, np.int8),
        omega=np.asarray(dev.omega), lengths=np.asarray(dev.lengths),
        sequence=np.asarray(dev.subtask)[:, ::10][:, :4].astype(np.int8),  # stage starts
        config_omega=np.asarray(dev.omega)[:, ::10][:, :4], domain=np.zeros(6, np.int8),
        seeds=np.arange(6, dtype=np.uint32), stages_completed=np.full(6, 4, np.int8))
    root = str(tmp_path / "data")
    rel = mf.dataset_path("speed", "source", "train")
    digest = df.save_npz(os.path.join(root, rel), traj)
    src = sorted({TaskConfig("-".join(envs.SUBTASKS[i] for i in seq), tuple(map(float, om)))
                  for seq, om in zip(traj.sequence, traj.config_omega)}, key=str)
    mf.write_manifest(root, mf.new_manifest({"tool": "test"}, [mf.dataset_entry(
        rel, "speed", "source", "train", src, traj, digest, requested=6, attempts=6, failed=0,
        success_rate=1.0)]))

    run = str(tmp_path / "run")
    state, _ = pretrain(cfg, dev, PretrainConfig(steps=4, chunk=2, seeds=2,
                                                 checkpoint_dir=os.path.join(run, "checkpoints")),
                        log=lambda m: None)
    got_cfg, params, info = load_pretrained(run, seed_index=1)
    assert got_cfg == cfg and info["step"] == 4 and info["seed"] == 1
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(state.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[1])
    with pytest.raises(ValueError, match="seed_index"):
        load_pretrained(run, seed_index=2)

    parser = argparse.ArgumentParser()
    add_embeddings_parser(parser.add_subparsers(dest="command"))
    out = str(tmp_path / "emb")
    argv = ["embeddings", "--checkpoint", run, "--data", root, "--domain", "speed", "--level",
            "source", "--seed-index", "1", "--windows", "60", "--projection", "pca",
            "--out", out]
    args = parser.parse_args(argv)
    assert args.func(args) == 0
    saved = json.load(open(os.path.join(out, "embeddings.json")))
    assert saved["source"]["seed_index"] == 1 and saved["source"]["step"] == 4
    assert saved["probes"]["omega_from_z_rho"] is not None
    with pytest.raises(SystemExit, match="--overwrite"):
        args = parser.parse_args(argv)
        args.func(args)
