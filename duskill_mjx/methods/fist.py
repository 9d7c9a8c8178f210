"""FIST* (Hakhamaneshi et al. 2022, as the DuSkill paper's appendix "FIST" describes it):
SPiRL-c's skill VAE with an inverse skill-dynamics prior q(z | s_t, s_{t+h}), a distance
model trained with InfoNCE, and retrieval of the future state s_{t+h} at decision time.

Model (params {"enc", "prior", "dec", "dist"}; MLPs of ``depth`` x ``hidden`` ReLU layers):

* ``enc``, ``dec``: SPiRL-c's encoder q(z | s, a) and closed-loop decoder a_t = dec(s_t, z)
  (:func:`duskill_mjx.methods.spirl.make_spirl` with ``closed_loop=True``; FIST's decoder
  is state-conditioned).
* ``prior``: the inverse skill dynamics p(z | s_t, s_{t+h}), a diagonal Gaussian over
  [s_t, s_{t+h}].
* ``dist``: an embedding phi(s) (``distance_dim``); the distance is
  d(s, s') = ||phi(s) - phi(s')||^2.

Pretraining loss (means over the batch): SPiRL's L_rec + beta KL(q || N(0, I)), plus
KL(sg(q) || p(. | s_t, s_{t+h})), plus InfoNCE with logits -d(s_t^i, s') / temperature:
window i's (s_t, s_{t+h}) is the positive pair, and ``negatives`` picks the negatives:
"batch" the other windows' s_{t+h}; "episode" (ours, the default) states of window i's own
episode more than h steps from t (``Window.episode_obs``; those within h steps are neither
positives nor negatives); "both". The distance used for training is the one used for
retrieval, so states h steps apart on a trajectory are near.

Why "episode": retrieval needs states of *other* episodes at the same point of the task
to be near, but with the batch's futures as negatives the loss is solved by telling
episodes apart, because every observation carries its episode's layout (goal and fixture
positions). Measured on env v5's speed source set after 20k pretraining steps (this
project's CPU; for each state of the three Source demos, every h steps, the retrieved
future against the demo's own s_{t+h}): with "batch", InfoNCE accuracy 0.98 but the
retrieved future's hand 8 to 11 cm from the demo's (nearest by raw L2 in observation
space: 2 to 5 cm), and its sub-task the demo's 47 to 57 % of the time; "both" 7 to 8 cm;
"episode" 3.6 to 3.9 cm, sub-task 60 to 85 %. The Source cell's score barely moved.

Retrieval bank (``init_policy``): stored states s_j with their futures s_{j+h} from the
pretraining set (what the DuSkill paper's FIST* does; the original FIST retrieves from the
few-shot demonstrations). The stored states are every ``bank_stride``-th step (default
h) of every trajectory with a valid future (j + h <= length), thinned evenly to at most
``bank_size`` entries (the bank always has ``bank_size`` rows, the unused ones masked, so
banks stack), because evaluation holds the policy per lane. The bank keeps phi(s_j)
(M, distance_dim), the futures (M, S) and a 0/1 validity mask (M,) (float, so the
few-shot gradient, taken with respect to the whole policy, is defined and zero for it).

Few-shot (FIST*): the prior and a copy of the decoder are fine-tuned with L_rec on the
demo windows, z ~ p(. | s_t, s_{t+h}) with the demos' own s_{t+h}. Acting: every h steps
the stored state nearest to s_t under d is looked up, its s_{j+h} taken as the future,
z ~ p(. | s_t, s_future); every step a_t = dec(s_t, z) (the mean, clipped to [-1, 1]).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, NamedTuple, Optional, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from duskill_mjx.config import is_number, is_positive_int
from duskill_mjx.method import Method
from duskill_mjx.methods.spirl import SPiRL, SPiRLConfig, make_spirl, merge_policy
from duskill_mjx.nets import MLP, Gaussian, GaussianMLP, gaussian_sample, kl_diag_gaussian

Params = Dict[str, Any]
NEGATIVES = ("batch", "episode", "both")


@dataclasses.dataclass(frozen=True)
class FISTConfig(SPiRLConfig):
    """FIST's hyperparameters: the appendix's FIST table is SPiRL's (lr 1e-3, batch 128, 1e5
    steps, 5 x 128 MLPs, h 10, latent 32, beta 5e-4: the inherited defaults), plus ours below.

    Raises (from ``__post_init__``): as SPiRLConfig, and ValueError naming the field for a
    non-positive distance_dim / bank_size / bank_stride or temperature, or an unknown
    negatives.
    """

    distance_dim: int = 32  # ours: size of the distance model's embedding phi(s)
    temperature: float = 1.0  # ours: InfoNCE temperature (phi's scale is learned anyway)
    bank_size: int = 20_000  # ours: retrieval bank cap (evaluation holds it per lane)
    bank_stride: Optional[int] = None  # ours: stored states every bank_stride steps; None = h
    # ours: InfoNCE's negatives (see the module docstring): "batch" the other windows'
    # futures, "episode" states of the anchor's own episode more than h steps away, "both"
    negatives: str = "episode"

    def __post_init__(self):
        super().__post_init__()

        def fail(field, why):
            raise ValueError(f"FISTConfig.{field} {why}, got {getattr(self, field)!r}")

        for field in ("distance_dim", "bank_size"):
            v = getattr(self, field)
            if not is_positive_int(v):
                fail(field, "must be an int >= 1")
        v = self.bank_stride
        if v is not None and not is_positive_int(v):
            fail("bank_stride", "must be None or an int >= 1")
        if not (is_number(self.temperature) and self.temperature > 0):
            fail("temperature", "must be a finite number > 0")
        if self.negatives not in NEGATIVES:
            fail("negatives", f"must be one of {NEGATIVES}")


class FIST(NamedTuple):
    """Pure functions of a FIST model (see :func:`make_fist`)."""

    config: FISTConfig
    skill: SPiRL
    init: Callable[..., Params]
    prior: Callable[..., Gaussian]
    embed: Callable[..., jax.Array]
    contrastive_loss: Callable[..., Tuple[jax.Array, jax.Array]]
    loss: Callable[..., Tuple[jax.Array, Dict[str, jax.Array]]]
    build_bank: Callable[..., Params]
    retrieve: Callable[..., Tuple[jax.Array, jax.Array]]


def make_fist(config: FISTConfig) -> FIST:
    """Builds FIST's model; pure, jittable functions (B... any leading dims, S obs size,
    L latent, E distance_dim, M bank entries).

      init(key) -> params {"enc", "prior", "dec", "dist"}.
      prior(params, s_t (B..., S), s_future (B..., S)) -> Gaussian of (B..., L).
      embed(params, s (B..., S)) -> phi(s) (B..., E).
      contrastive_loss(params, s_t (B, S), s_future (B, S), episode_obs (B, K, S) or None,
        episode_negative (B, K) bool or None, batch_negatives=True) -> (InfoNCE scalar,
        accuracy scalar: the fraction of anchors whose own future is nearer than every
        negative). Row i's negatives: the other rows' futures (if batch_negatives) and its
        episode states where episode_negative.
      loss(params, window, key) -> (scalar, metrics): the pretraining loss. Raises
        ValueError for negatives "episode" / "both" and a window without episode states.
      build_bank(params, dataset: data.DeviceDataset) -> bank {"keys" (M, E), "futures"
        (M, S), "valid" (M,) float 0/1}, M = bank_size; min(bank_size, N * ceil((T - h + 1) /
        stride)) rows at most are valid.
        Jittable (the dataset's shapes are static); entries are chosen evenly, in dataset
        order, among the valid (trajectory, step) pairs.
      retrieve(params, bank, s_t (B..., S)) -> (future (B..., S), index (B...) int32): the
        future of the stored state nearest to s_t under d, among the valid entries.

    Raises:
      ValueError: config not a FISTConfig.
    """
    if not isinstance(config, FISTConfig):
        raise ValueError(f"make_fist: config must be a FISTConfig, got {type(config).__name__}")
    cfg = config
    h, S = cfg.horizon, cfg.obs_size
    stride = cfg.bank_stride or h
    skill = make_spirl(cfg, closed_loop=True)
    prior_net = GaussianMLP(cfg.hidden, cfg.depth, cfg.latent, cfg.log_std_min, cfg.log_std_max)
    dist_net = MLP(cfg.hidden, cfg.depth, cfg.distance_dim, nn.relu)

    def init(key):
        k_skill, k_prior, k_dist = jax.random.split(key, 3)
        params = skill.init(k_skill)
        params["prior"] = prior_net.init(k_prior, jnp.zeros((1, 2 * S)))["params"]
        params["dist"] = dist_net.init(k_dist, jnp.zeros((1, S)))["params"]
        return params

    def prior(params, s_t, s_future):
        return prior_net.apply({"params": params["prior"]},
                               jnp.concatenate([s_t, s_future], axis=-1))

    def embed(params, s):
        return dist_net.apply({"params": params["dist"]}, s)

    def sq_dist(a, b):
        """(..., E), (M, E) -> (..., M) squared Euclidean distances."""
        return jnp.sum((a[..., None, :] - b) ** 2, axis=-1)

    def contrastive_loss(params, s_t, s_future, episode_obs=None, episode_negative=None,
                         batch_negatives=True):
        e_t = embed(params, s_t)  # (B, E)
        logits = -sq_dist(e_t, embed(params, s_future)) / cfg.temperature  # (B, B)
        idx = jnp.arange(logits.shape[0])
        if not batch_negatives:  # the positive alone of the batch's futures
            logits = jnp.where(jnp.eye(logits.shape[0], dtype=bool), logits, -jnp.inf)
        if episode_obs is not None:
            e_ep = embed(params, episode_obs)  # (B, K, E)
            own = -jnp.sum((e_t[:, None] - e_ep) ** 2, axis=-1) / cfg.temperature  # (B, K)
            logits = jnp.concatenate([logits, jnp.where(episode_negative, own, -jnp.inf)], -1)
        nce = jnp.mean(jax.nn.logsumexp(logits, axis=-1) - logits[idx, idx])
        acc = jnp.mean(jnp.argmax(logits, axis=-1) == idx)
        return nce, acc

    def loss(params, window, key):
        vae, metrics, q = skill.vae_loss(params, window, key)
        q = jax.tree.map(jax.lax.stop_gradient, q)
        s_t = window.obs[..., 0, :]
        p = prior(params, s_t, window.next_obs)
        prior_kl = jnp.mean(kl_diag_gaussian(q.mean, q.log_std, p.mean, p.log_std))
        if cfg.negatives == "batch":
            nce, acc = contrastive_loss(params, s_t, window.next_obs)
        else:  # states within h steps of t are neither positives nor negatives
            if window.episode_obs is None:
                raise ValueError(f"FIST with negatives={cfg.negatives!r} needs windows with "
                                 "episode states (data.make_window_sampler's)")
            far = jnp.abs(window.episode_step - window.start[:, None]) > h
            nce, acc = contrastive_loss(params, s_t, window.next_obs, window.episode_obs, far,
                                        batch_negatives=cfg.negatives == "both")
        total = vae + prior_kl + nce
        return total, {**metrics, "loss": total, "prior": prior_kl, "infonce": nce,
                       "infonce_acc": acc}

    def build_bank(params, dataset):
        obs = dataset.observations  # (N, T+1, S)
        n, t_max = dataset.actions.shape[:2]
        starts = np.arange(0, t_max - h + 1, stride, dtype=np.int32)  # (G,) static
        if starts.size == 0:
            raise ValueError(f"FIST bank: trajectories of {t_max} steps are shorter than the "
                             f"horizon h={h}")
        try:  # a concrete dataset is checked here; a traced one cannot be
            lengths_np = np.asarray(dataset.lengths)
        except jax.errors.TracerArrayConversionError:
            lengths_np = None
        if lengths_np is not None and not np.any(lengths_np >= h):
            raise ValueError(f"FIST bank: no trajectory has at least h={h} valid steps "
                             f"(longest {int(lengths_np.max(initial=0))})")
        g = starts.size
        total = n * g
        # Always bank_size rows (invalid ones masked): every policy's bank has one shape,
        # so policies built from datasets of different sizes stack into one program.
        m = cfg.bank_size
        valid = (jnp.asarray(starts)[None, :] <= dataset.lengths[:, None] - h).reshape(-1)
        n_valid = jnp.maximum(jnp.sum(valid), 1)
        rank = jnp.cumsum(valid) - 1
        # Evenly spaced slots in [0, m): every valid entry gets its own slot when there are
        # at most m of them, else the first of each run of ~n_valid / m entries is kept.
        slot = jnp.floor(rank.astype(jnp.float32) * (m / n_valid.astype(jnp.float32)))
        slot = jnp.where(valid, jnp.clip(slot.astype(jnp.int32), 0, m - 1), m)
        chosen = jnp.full((m,), total, jnp.int32).at[slot].min(
            jnp.arange(total, dtype=jnp.int32), mode="drop")
        ok = chosen < total
        flat = jnp.where(ok, chosen, 0)
        traj, step = flat // g, jnp.asarray(starts)[flat % g]
        return {"keys": embed(params, obs[traj, step]), "futures": obs[traj, step + h],
                "valid": ok.astype(jnp.float32)}

    def retrieve(params, bank, s_t):
        d = sq_dist(embed(params, s_t), bank["keys"])  # (B..., M)
        d = jnp.where(bank["valid"] > 0, d, jnp.inf)
        index = jnp.argmin(d, axis=-1).astype(jnp.int32)
        return bank["futures"][index], index

    return FIST(cfg, skill, init, prior, embed, contrastive_loss, loss, build_bank, retrieve)


def make_fist_method(config: FISTConfig = FISTConfig(), *, name: str = "FIST*",
                     fewshot_lr: Optional[float] = None) -> Method:
    """FIST* as a Method; its retrieval bank holds states of the pretraining set.

    Policy: {"pi": prior params, "dec": decoder params, "bank": build_bank's dict}.
    Carry: (z (L,),).

    Raises:
      ValueError: init_policy without the pretraining set.
    """
    model = make_fist(config)
    skill = model.skill
    h, L = config.horizon, config.latent

    def init_policy(params, demos=None, source=None):
        if source is None:
            raise ValueError("FIST* needs the source dataset for its retrieval bank, got None")
        return {"pi": params["prior"], "dec": params["dec"],
                "bank": model.build_bank(params, source)}

    def fewshot_loss(policy, params, window, key):
        merged = merge_policy(params, policy)
        pi = model.prior(merged, window.obs[..., 0, :], window.next_obs)
        rec = skill.rec_loss(merged, window, gaussian_sample(key, pi))
        return rec, {"rec": rec, "pi_std": jnp.mean(jnp.exp(pi.log_std))}

    def init_carry():
        return (jnp.zeros((L,), jnp.float32),)

    def act(params, policy, obs, t, carry, key):
        merged = merge_policy(params, policy)
        future, _ = model.retrieve(merged, policy["bank"], obs)
        new_z = gaussian_sample(key, model.prior(merged, obs, future))
        z = jnp.where((t % h) == 0, new_z, carry[0])
        return jnp.clip(skill.decode(merged, obs, z), -1.0, 1.0), (z,)

    return Method(name=name, config=config, horizon=h, init=model.init,
                  pretrain_loss=model.loss, init_policy=init_policy,
                  fewshot_loss=fewshot_loss, init_carry=init_carry, act=act,
                  fewshot_lr=fewshot_lr, pretrain_name="fist*")


__all__ = ["FIST", "FISTConfig", "NEGATIVES", "make_fist", "make_fist_method"]
