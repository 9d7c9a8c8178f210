"""Baselines and ablations (SPiRL, SPiRL*, SPiRL-c, SPiRL-c*, FIST*, DU, HDU) as Methods, and
DuSkill's few-shot: tiny models on a synthetic dataset, CPU only."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import DeviceDataset, make_window_sampler
from duskill_mjx.methods import make_method
from duskill_mjx.methods.fist import FISTConfig, make_fist
from duskill_mjx.methods.spirl import SPiRLConfig, make_spirl, merge_policy

S, A, H = 6, 2, 4
SPIRL_CFG = SPiRLConfig(hidden=16, depth=2, horizon=H, latent=4, obs_size=S, action_size=A,
                        batch_size=32, lr=3e-3)
FIST_CFG = FISTConfig(**{f.name: getattr(SPIRL_CFG, f.name)
                         for f in dataclasses.fields(SPiRLConfig)}, distance_dim=4)
DU_CFG = DuSkillConfig(hidden=16, depth=2, horizon=H, latent_rho=4, latent_sigma=4,
                       obs_size=S, action_size=A, diffusion_steps=5, time_embed_dim=8,
                       batch_size=32, lr=3e-3)
NAMES = ("spirl", "spirl*", "spirl-c", "spirl-c*", "fist*", "du", "hdu")
TABLE_NAMES = {"spirl": "SPiRL", "spirl*": "SPiRL*", "spirl-c": "SPiRL-c",
               "spirl-c*": "SPiRL-c*", "fist*": "FIST*", "du": "DU", "hdu": "HDU"}


def config_of(name):
    return {"fist*": FIST_CFG, "du": DU_CFG, "hdu": DU_CFG, "duskill": DU_CFG}.get(
        name, SPIRL_CFG)


def synthetic_dataset(seed, n=6, t_max=24, shift=0.0):
    """Padded trajectories s_{t+1} = s_t + 0.1 tanh(s_t V), a_t = tanh(s_t W + shift); episodes
    of different lengths, zeros after obs_length (so a bank entry from padding is visible)."""
    rng = np.random.default_rng(seed)
    V = np.random.default_rng(0).normal(size=(S, S)) / np.sqrt(S)
    W = np.random.default_rng(1).normal(size=(S, A)) / np.sqrt(S)
    lengths = t_max - 3 * (np.arange(n) % 3)
    obs = np.zeros((n, t_max + 1, S), np.float32)
    obs[:, 0] = rng.uniform(-1, 1, (n, S))
    for t in range(t_max):
        obs[:, t + 1] = obs[:, t] + 0.1 * np.tanh(obs[:, t] @ V)
    steps = np.arange(t_max)
    valid = steps[None] < lengths[:, None]
    actions = np.where(valid[..., None], np.tanh(obs[:, :-1] @ W + shift), 0.0)
    obs[np.arange(t_max + 1)[None] > lengths[:, None]] = 0.0
    omega = np.repeat((2.0 * (np.arange(n) % 5))[:, None], t_max, 1)
    return DeviceDataset(observations=jnp.asarray(obs), actions=jnp.asarray(actions, jnp.float32),
                         valid=jnp.asarray(valid), omega=jnp.asarray(omega, jnp.float32),
                         subtask=jnp.zeros((n, t_max), jnp.int32),
                         stage=jnp.zeros((n, t_max), jnp.int32),
                         lengths=jnp.asarray(lengths, jnp.int32))


SOURCE = synthetic_dataset(10)
DEMOS = synthetic_dataset(11, n=3, shift=0.4)  # a shifted "target domain"


def adam_loop(loss_fn, lr, sample, steps):
    """jit(scan) of ``steps`` Adam steps on loss_fn(train, window, key) -> (loss, metrics);
    returns (train, metrics stacked over the steps)."""
    tx = optax.adam(lr)

    @jax.jit
    def run(train, key):
        def body(carry, k):
            train, opt = carry
            k_w, k_l = jax.random.split(k)
            (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                train, sample(k_w), k_l)
            updates, opt = tx.update(grads, opt, train)
            return (optax.apply_updates(train, updates), opt), metrics

        (train, _), metrics = jax.lax.scan(body, (train, tx.init(train)),
                                           jax.random.split(key, steps))
        return train, metrics

    return run


@functools.lru_cache(maxsize=None)
def pretrained(name):
    """(method, params at init, params after 300 pretraining steps on SOURCE, metrics of
    every step as numpy arrays)."""
    method = make_method(name, config_of(name))
    cfg = method.config
    sample = make_window_sampler(SOURCE, method.horizon, cfg.batch_size)
    params0 = jax.jit(method.init)(jax.random.PRNGKey(0))
    params, metrics = adam_loop(method.pretrain_loss, cfg.lr, sample, 300)(
        params0, jax.random.PRNGKey(1))
    return method, params0, params, jax.tree.map(np.asarray, metrics)


@functools.lru_cache(maxsize=None)
def finetuned(name):
    """(policy at the start, policy after 150 few-shot steps on DEMOS, rec losses (150,))."""
    method, _, params, _ = pretrained(name)
    policy0 = method.init_policy(params, DEMOS, SOURCE)
    sample = make_window_sampler(DEMOS, method.horizon, 16)
    loss = lambda policy, window, key: method.fewshot_loss(policy, params, window, key)
    policy, metrics = adam_loop(loss, method.fewshot_lr or method.config.lr, sample, 150)(
        policy0, jax.random.PRNGKey(2))
    return policy0, policy, np.asarray(metrics["rec"])


def _differ(a, b):
    return any(not np.allclose(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


# --------------------------------------------------------------------------- pretraining


PRIORS = {"du": ("prior_rho",), "hdu": ("prior_rho", "prior_sigma")}


@pytest.mark.parametrize("name", NAMES)
def test_pretraining_loss_falls(name):
    method, params0, params, m = pretrained(name)
    assert method.name == TABLE_NAMES[name]
    cfg = method.config
    assert method.horizon == cfg.horizon == H
    assert (cfg.batch_size, cfg.lr, cfg.num_steps) == (32, 3e-3, config_of(name).num_steps)
    assert all(np.all(np.isfinite(v)) for v in m.values())
    late = slice(-30, None)
    assert m["loss"][late].mean() < 0.6 * m["loss"][:5].mean(), name
    # The reconstruction falls steadily; the prior's KL chases a posterior that sharpens,
    # so it is checked against the final encoder: the trained prior beats the initial one.
    assert m["rec"][late].mean() < 0.5 * m["rec"][:30].mean(), name
    window = make_window_sampler(SOURCE, H, 256)(jax.random.PRNGKey(3))
    untrained_prior = {**params, **{k: params0[k] for k in PRIORS.get(name, ("prior",))}}
    key = jax.random.PRNGKey(4)
    prior_kl = lambda p: float(method.pretrain_loss(p, window, key)[1]["prior"])
    assert prior_kl(params) < 0.5 * prior_kl(untrained_prior), name
    if name == "fist*":
        assert m["infonce"][late].mean() < 0.6 * m["infonce"][:5].mean()


def test_paper_defaults():
    c = SPiRLConfig()
    assert (c.lr, c.batch_size, c.num_steps, c.hidden, c.depth, c.horizon, c.latent, c.beta) \
        == (1e-3, 128, 100_000, 128, 5, 10, 32, 5e-4)
    f = FISTConfig()
    assert (f.lr, f.batch_size, f.num_steps, f.horizon, f.latent, f.beta, f.bank_size) \
        == (1e-3, 128, 100_000, 10, 32, 5e-4, 20_000)
    for name in ("du", "hdu"):
        assert make_method(name).config == DuSkillConfig()


@pytest.mark.parametrize("cls,field,value", [
    (SPiRLConfig, "latent", 0), (SPiRLConfig, "horizon", 2.5), (SPiRLConfig, "lr", 0.0),
    (SPiRLConfig, "beta", -1.0), (SPiRLConfig, "batch_size", True),
    (SPiRLConfig, "encoder_input", "states"), (SPiRLConfig, "log_std_min", 5.0),
    (FISTConfig, "bank_size", 0), (FISTConfig, "bank_stride", 0),
    (FISTConfig, "temperature", 0.0), (FISTConfig, "distance_dim", -1),
    (FISTConfig, "depth", 0), (FISTConfig, "negatives", "others"),
])
def test_config_rejects_bad_values(cls, field, value):
    with pytest.raises(ValueError, match=field):
        cls(**{field: value})


def test_bad_factory_arguments():
    with pytest.raises(ValueError, match="closed_loop"):
        make_method("spirl", SPIRL_CFG, closed_loop=1)
    with pytest.raises(ValueError, match="SPiRLConfig"):
        make_method("spirl-c", DU_CFG)
    with pytest.raises(ValueError, match="DuSkillConfig"):
        make_method("hdu", SPIRL_CFG)


def test_actions_only_encoder_ignores_states():
    cfg = dataclasses.replace(SPIRL_CFG, encoder_input="actions")
    obs = jax.random.normal(jax.random.PRNGKey(1), (3, H, S))
    act = jax.random.normal(jax.random.PRNGKey(2), (3, H, A))

    @functools.partial(jax.jit, static_argnums=0)
    def posterior_means(cfg):
        model = make_spirl(cfg, closed_loop=True)
        params = model.init(jax.random.PRNGKey(0))
        q = lambda o: model.encode(params, o, act, jax.random.PRNGKey(3))[1].mean
        return q(obs), q(obs + 1.0)

    q1, q2 = posterior_means(cfg)
    np.testing.assert_array_equal(q1, q2)
    q1, q2 = posterior_means(SPIRL_CFG)  # the default encoder reads the states too
    assert not np.allclose(q1, q2)


# --------------------------------------------------------------------------- decoders


@pytest.mark.parametrize("closed_loop", [False, True])
def test_open_loop_decoder_ignores_state_closed_loop_uses_it(closed_loop):
    name = "spirl-c" if closed_loop else "spirl"
    method, _, params, _ = pretrained(name)
    model = make_spirl(SPIRL_CFG, closed_loop)
    obs = jax.random.normal(jax.random.PRNGKey(3), (5, H, S))
    z = jax.random.normal(jax.random.PRNGKey(4), (5, SPIRL_CFG.latent))
    a = model.decode_window(params, obs, z)
    a_perturbed = model.decode_window(params, obs + 0.5, z)
    assert a.shape == (5, H, A)
    if closed_loop:
        assert float(jnp.max(jnp.abs(a - a_perturbed))) > 1e-3
    else:
        np.testing.assert_array_equal(a, a_perturbed)

    # The same through act: mid-skill (t = 1), the carry's z (and plan) is kept, so only a
    # closed-loop action depends on s_t.
    policy = method.init_policy(params, None, None)
    s = jax.random.normal(jax.random.PRNGKey(5), (S,))
    act = jax.jit(method.act)
    a0, carry = act(params, policy, s, jnp.int32(0), method.init_carry(), jax.random.PRNGKey(6))
    a1, _ = act(params, policy, s, jnp.int32(1), carry, jax.random.PRNGKey(7))
    a1_perturbed, _ = act(params, policy, s + 0.5, jnp.int32(1), carry, jax.random.PRNGKey(7))
    if closed_loop:
        assert float(jnp.max(jnp.abs(a1 - a1_perturbed))) > 1e-4
    else:
        np.testing.assert_array_equal(a1, a1_perturbed)
        # Open loop plays row t % h of the window decoded from z at t = 0.
        plan = np.clip(np.asarray(model.decode(params, None, carry[0])), -1, 1)
        np.testing.assert_allclose(a0, plan[0], atol=1e-6)
        np.testing.assert_allclose(a1, plan[1], atol=1e-6)


# The "*" variants act with the same function, through merge_policy (tested below).
@pytest.mark.parametrize("name", ("spirl", "spirl-c", "fist*", "du", "hdu"))
def test_act_keeps_the_skill_for_h_steps(name):
    method, _, params, _ = pretrained(name)
    policy = method.init_policy(params, DEMOS, SOURCE)
    steps = 2 * H + 1

    @jax.jit
    def rollout(key):
        def body(carry, inp):
            t, k = inp
            s = jnp.sin(0.3 * t + jnp.arange(S, dtype=jnp.float32))  # a moving state
            a, carry = method.act(params, policy, s, t, carry, k)
            return carry, (a, carry[0])

        ts = jnp.arange(steps, dtype=jnp.int32)
        return jax.lax.scan(body, method.init_carry(), (ts, jax.random.split(key, steps)))[1]

    actions, zs = rollout(jax.random.PRNGKey(8))
    actions, zs = np.asarray(actions), np.asarray(zs)
    assert actions.shape == (steps, A) and np.all(np.isfinite(actions))
    assert np.all(np.abs(actions) <= 1.0)
    for t in range(1, steps):  # a new latent exactly at t % h == 0
        same = np.array_equal(zs[t], zs[t - 1])
        assert same == (t % H != 0), (name, t)


# --------------------------------------------------------------------------- FIST retrieval


def _stored_pairs(dataset, stride):
    """Every valid (trajectory i, step j in 0, stride, ..) pair with j + h <= length_i, in
    dataset order, as (states (P, S), futures (P, S)) numpy arrays."""
    obs, lengths = np.asarray(dataset.observations), np.asarray(dataset.lengths)
    pairs = [(i, j) for i in range(obs.shape[0]) for j in range(0, obs.shape[1] - H, stride)
             if j + H <= lengths[i]]
    return (np.stack([obs[i, j] for i, j in pairs]),
            np.stack([obs[i, j + H] for i, j in pairs]))


def _brute_force_future(fist, params, dataset, queries):
    """Future of the stored state nearest to each query under FIST's distance (numpy)."""
    states, futures = _stored_pairs(dataset, H)
    embed = jax.jit(fist.embed)
    e_states, e_q = np.asarray(embed(params, states)), np.asarray(embed(params, queries))
    return futures[np.argmin(((e_q[:, None] - e_states[None]) ** 2).sum(-1), axis=1)]


def test_fist_retrieval_returns_the_future_of_the_nearest_stored_state():
    method, _, params, _ = pretrained("fist*")
    fist = make_fist(FIST_CFG)
    bank = jax.jit(method.init_policy)(params, DEMOS, SOURCE)["bank"]  # from the source
    stored, _ = _stored_pairs(SOURCE, H)
    assert int(bank["valid"].sum()) == len(stored)  # all fit under the cap: none thinned
    assert np.all(np.abs(np.asarray(bank["futures"])).sum(-1) > 0)  # none from padding
    queries = np.concatenate([
        np.asarray(jax.random.normal(jax.random.PRNGKey(9), (8, S))),
        stored[::5] + 1e-3,  # next to stored states: their own futures must come back
    ]).astype(np.float32)
    retrieve = jax.jit(fist.retrieve)
    got, index = retrieve(params, bank, queries)
    np.testing.assert_allclose(got, _brute_force_future(fist, params, SOURCE, queries),
                               atol=1e-6)
    assert np.all(np.asarray(bank["valid"])[np.asarray(index)] == 1.0)
    np.testing.assert_allclose(got[8:], _stored_pairs(SOURCE, H)[1][::5], atol=1e-6)

    # a bank of another dataset (the few-shot set) holds that set's states
    demo_bank = jax.jit(fist.build_bank)(params, DEMOS)
    assert int(demo_bank["valid"].sum()) == len(_stored_pairs(DEMOS, H)[0])
    np.testing.assert_allclose(retrieve(params, demo_bank, queries)[0],
                               _brute_force_future(fist, params, DEMOS, queries), atol=1e-6)
    with pytest.raises(ValueError, match="source"):
        method.init_policy(params, DEMOS, None)
    assert (method.name, method.pretrain_name) == ("FIST*", "fist*")


def test_fist_infonce_takes_same_episode_states_as_negatives():
    _, _, params, _ = pretrained("fist*")
    fist = make_fist(FIST_CFG)
    w = make_window_sampler(SOURCE, H, 16)(jax.random.PRNGKey(5))
    s_t = w.obs[:, 0]
    phi = lambda x: np.asarray(fist.embed(params, x), np.float64)
    e_t, e_f, e_ep = phi(s_t), phi(w.next_obs), phi(w.episode_obs)  # (B, E), (B, E), (B, K, E)
    far = np.asarray(jnp.abs(w.episode_step - w.start[:, None]) > H)
    batch = -((e_t[:, None] - e_f[None]) ** 2).sum(-1) / FIST_CFG.temperature  # (B, B)
    own = -((e_t[:, None] - e_ep) ** 2).sum(-1) / FIST_CFG.temperature  # (B, K)
    logits = np.concatenate([batch, np.where(far, own, -np.inf)], -1)
    pos = np.diag(batch)
    want = np.mean(np.log(np.exp(logits - pos[:, None]).sum(-1)))
    got, _ = fist.contrastive_loss(params, s_t, w.next_obs, w.episode_obs, jnp.asarray(far))
    np.testing.assert_allclose(float(got), want, rtol=1e-4)
    # no negatives from the episode: the batch-only loss
    none = fist.contrastive_loss(params, s_t, w.next_obs, w.episode_obs, jnp.zeros_like(far))[0]
    batch_only = float(fist.contrastive_loss(params, s_t, w.next_obs)[0])
    np.testing.assert_allclose(float(none), batch_only, rtol=1e-6)
    # no negatives from the batch: the episode-only loss
    got, _ = fist.contrastive_loss(params, s_t, w.next_obs, w.episode_obs, jnp.asarray(far),
                                   batch_negatives=False)
    logits = np.concatenate([pos[:, None], np.where(far, own, -np.inf)], -1)
    np.testing.assert_allclose(float(got), np.mean(np.log(np.exp(logits - pos[:, None]).sum(-1))),
                               rtol=1e-4)

    # The pretraining loss masks the states within h steps of t: an exact copy of the
    # future placed there changes nothing; placed further away it is a negative.
    k = w.episode_obs.shape[1]
    w_near = w.replace(episode_obs=jnp.repeat(w.next_obs[:, None], k, 1),
                       episode_step=jnp.broadcast_to(w.start[:, None] + H, w.episode_step.shape))
    w_far = w_near.replace(episode_step=w_near.episode_step + H + 1)
    key = jax.random.PRNGKey(6)
    spread = np.exp(batch - pos[:, None]).sum(-1)  # (B,) the batch's share, 1 = the positive
    for negatives, base, far_copies in (
            ("both", batch_only, np.mean(np.log(spread + k))),
            ("episode", 0.0, np.log(1.0 + k))):
        loss = make_fist(dataclasses.replace(FIST_CFG, negatives=negatives)).loss
        nce = lambda x: float(loss(params, x, key)[1]["infonce"])
        np.testing.assert_allclose(nce(w_near), base, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(nce(w_far), far_copies, rtol=1e-4, err_msg=negatives)
    # "batch" ignores the episode states (and takes hand-built windows without them);
    # the others need them.
    batch_loss = make_fist(dataclasses.replace(FIST_CFG, negatives="batch")).loss
    for x in (w_far, w.replace(episode_obs=None, episode_step=None)):
        np.testing.assert_allclose(float(batch_loss(params, x, key)[1]["infonce"]), batch_only,
                                   rtol=1e-5)
    with pytest.raises(ValueError, match="episode states"):
        fist.loss(params, w.replace(episode_obs=None, episode_step=None), key)


def test_fist_bank_is_capped_evenly_and_strided():
    _, _, params, _ = pretrained("fist*")
    m = 7
    bank = jax.jit(make_fist(dataclasses.replace(FIST_CFG, bank_size=m)).build_bank)(
        params, SOURCE)
    assert bank["keys"].shape == (m, FIST_CFG.distance_dim) and bank["futures"].shape == (m, S)
    assert float(bank["valid"].sum()) == m
    _, futures = _stored_pairs(SOURCE, H)
    p = len(futures)
    ranks = [int(np.ceil(k * p / m)) for k in range(m)]  # evenly spread, first of each run
    np.testing.assert_array_equal(bank["futures"], futures[ranks])
    # Stride 1 stores every step with a valid future.
    dense = jax.jit(make_fist(dataclasses.replace(FIST_CFG, bank_stride=1)).build_bank)(
        params, SOURCE)
    assert float(dense["valid"].sum()) == float(np.sum(np.asarray(SOURCE.lengths) - H + 1))
    # A cap above the entries available keeps the shape (unused rows masked), so banks of
    # datasets of different sizes stack.
    big = 10 * int(dense["valid"].sum())
    wide = jax.jit(make_fist(dataclasses.replace(FIST_CFG, bank_stride=1, bank_size=big)
                             ).build_bank)(params, SOURCE)
    assert wide["keys"].shape[0] == big
    assert float(wide["valid"].sum()) == float(dense["valid"].sum())


# --------------------------------------------------------------------------- few-shot


@pytest.mark.parametrize("name", NAMES)
def test_fewshot_moves_the_decoder_only_in_star_variants(name):
    method, _, params, _ = pretrained(name)
    policy0, policy, losses = finetuned(name)
    assert np.all(np.isfinite(losses))
    assert losses[-20:].mean() < losses[:20].mean(), name
    prior_key = "pi" if name.startswith(("spirl", "fist")) else "pi_rho"
    assert _differ(policy[prior_key], policy0[prior_key])  # the policy learned
    star = name.endswith("*")
    if name.startswith(("spirl", "fist")):
        assert ("dec" in policy) == star
        # The decoder that act uses: moved by few-shot training in "*" variants only.
        model = make_spirl(method.config, name.startswith("spirl-c") or name == "fist*")
        obs = jax.random.normal(jax.random.PRNGKey(10), (4, H, S))
        z = jax.random.normal(jax.random.PRNGKey(11), (4, method.config.latent))
        before = model.decode_window(params, obs, z)
        after = model.decode_window(merge_policy(params, policy), obs, z)
        if star:
            assert float(jnp.max(jnp.abs(after - before))) > 1e-4
        else:
            np.testing.assert_array_equal(after, before)
    else:  # DU / HDU: the policy is the priors only; the decoder stays frozen
        assert set(policy) == ({"pi_rho", "pi_sigma"} if name == "hdu" else {"pi_rho"})
    if name == "fist*":  # the bank gets zero updates
        for a, b in zip(jax.tree.leaves(policy["bank"]), jax.tree.leaves(policy0["bank"])):
            np.testing.assert_array_equal(a, b)


def test_duskill_fewshot_moves_the_policy_and_leaves_the_decoder():
    method, _, params, _ = pretrained("duskill")
    assert (method.name, method.pretrain_name) == ("DuSkill", None)
    policy0, policy, losses = finetuned("duskill")
    assert np.all(np.isfinite(losses))
    assert losses[-20:].mean() < losses[:20].mean()
    assert _differ(policy["pi_rho"], policy0["pi_rho"])  # the policy learned
    assert set(policy) == {"pi_rho", "pi_sigma"}
    # The decoder that act uses: off a skill boundary (t % h != 0) act decodes the carried
    # latents, so only the decoder can tell the fine-tuned policy from the initial one.
    act = jax.jit(jax.vmap(method.act, in_axes=(None, None, 0, None, 0, 0)))
    n = 8
    obs = jax.random.normal(jax.random.PRNGKey(10), (n, S))
    carry = (jax.random.normal(jax.random.PRNGKey(11), (n, DU_CFG.latent_rho)),
             jax.random.normal(jax.random.PRNGKey(12), (n, DU_CFG.latent_sigma)))
    keys = jax.random.split(jax.random.PRNGKey(13), n)
    t = jnp.int32(1)
    before, carry0 = act(params, policy0, obs, t, carry, keys)
    after, carry1 = act(params, policy, obs, t, carry, keys)
    for a, b, c in zip(carry0, carry1, carry):  # the carried latents, kept
        np.testing.assert_array_equal(a, c)
        np.testing.assert_array_equal(b, c)
    np.testing.assert_array_equal(after, before)
    # The pretrained params are read, never changed: the few-shot loss has no gradient
    # with respect to them.
    window = make_window_sampler(DEMOS, H, 16)(jax.random.PRNGKey(14))
    grads = jax.grad(lambda p: method.fewshot_loss(policy, p, window,
                                                   jax.random.PRNGKey(15))[0])(params)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads))
