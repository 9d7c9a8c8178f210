"""The paper's whole dataset suite, generated on the device and written to disk.

:func:`generate_suite` plans every requested dataset (domain x level x split, with the
configurations of :mod:`experts.suite`), runs all their episodes as lanes of one jitted
call (:func:`experts.generate.make_collector`), keeps the episodes in which the matched
expert completed all four stages, replaces the failed ones with fresh episodes in further
rounds until every count is met, and writes one ``.npz`` per dataset
(:mod:`experts.dataset_format`) plus the manifest (:mod:`experts.manifest`).

Every episode has its own reset key, :func:`episode_keys`: ``fold_in`` of the request's
seed by dataset (the crc32 of its file) and by the episode's number within the dataset
(:mod:`experts.manifest`, "Episode keys"), so no two seeds share an episode and a
dataset's keys do not depend on the other datasets of the request.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import os
import shutil
import tempfile
import time
import zlib
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import envs
from duskill_base import distributed
from duskill_base.lanes import lane_mesh
from duskill_base.progress import bar
from envs import domains as dom
from envs.tasks import DOMAINS, parse_domain, parse_omega, parse_sequence
from experts import dataset_format as fmt
from experts import manifest as mf
from experts import suite
from experts.generate import CollectorConfig, fetch_rollout, make_collector

SCHEDULES = ("lockstep", "queue")
"""Round 1's schedules (:attr:`SuiteRequest.schedule`, which also takes "auto")."""


def resolve_schedule(schedule: str) -> str:
    """``schedule``, or for "auto" this backend's faster one: lockstep on a CPU (which runs
    one lane at a time, so the queue's vmapped slots are slow), the queue elsewhere."""
    if schedule != "auto":
        return schedule
    return "lockstep" if jax.default_backend() == "cpu" else "queue"


@dataclasses.dataclass(frozen=True)
class SuiteRequest:
    """What to generate. Counts default to the paper's 20 (train) and 3 (few-shot)."""

    domains: tuple[str, ...] = DOMAINS
    levels: tuple[str, ...] = suite.LEVELS
    splits: tuple[str, ...] = suite.SPLITS
    train_per_config: int = suite.TRAJECTORIES_PER_CONFIG["train"]
    fewshot_per_config: int = suite.TRAJECTORIES_PER_CONFIG["fewshot"]
    seed: int = 0
    max_rounds: int = 20  # rounds (the first included) before giving up on a configuration
    max_steps: Optional[int] = None  # None: the env's episode length
    # Round 1 runs spare_per_config extra episodes per configuration, so that a rare failure
    # needs no replacement round; replacement rounds all run replacement_lanes lanes (the
    # missing episodes, cycled), one compiled shape: a new lane count costs a compile (about
    # 70 s on an H200), ten times the round itself. (No wider than round 1.)
    spare_per_config: int = 1
    replacement_lanes: int = 64
    # Round 1's schedule: "lockstep", every lane at once until the slowest is done; or
    # "queue", the lanes longest first (by their stages' time budgets) through fewer slots
    # (experts.generate.make_collector's ``slots``; see _queue_plan). Same episodes either way.
    # "auto" (resolve_schedule): lockstep on a CPU, the queue on a GPU (on an H200 the full
    # suite took 9.6 to 9.7 s once compiled against lockstep's 10.7 to 11.2 s, and 50 to
    # 52 s with the compile against 57.8 s).
    schedule: str = "auto"
    # Queue slots = slack * (estimated total steps / estimated longest episode). 1: the
    # budget-based estimate already overstates that ratio (full suite: 1,447 estimated
    # against 1,177 measured on an H100: 2,288,584 steps, longest episode 1,944).
    queue_slack: float = 1.0
    # The few-shot sets' targets per level, ((level, (TaskConfig, ...)), ...), instead of
    # the suite's: held-out targets (experts.heldout) made as the suite's few-shot sets are.
    # Empty: the suite's; given: exactly these (a level not listed gets no few-shot set).
    fewshot_targets: tuple = ()

    def __post_init__(self):
        for d in self.domains:
            parse_domain(d)
        for lv in self.levels:
            suite.parse_level(lv)
        for item in self.fewshot_targets:
            if not (isinstance(item, tuple) and len(item) == 2 and item[0] in self.levels
                    and isinstance(item[1], tuple) and item[1]):
                raise ValueError(f"fewshot_targets item {item!r} is not (level of levels, "
                                 "(TaskConfig, ...))")
            for c in item[1]:
                if not isinstance(c, suite.TaskConfig):
                    raise TypeError(f"fewshot_targets: {c!r} is not a TaskConfig")
                parse_sequence(c.sequence)
                parse_omega(list(c.omega))
            if len({c.name for c in item[1]}) != len(item[1]):
                raise ValueError(f"fewshot_targets: level {item[0]} lists a target twice")
        if len({lv for lv, _ in self.fewshot_targets}) != len(self.fewshot_targets):
            raise ValueError("fewshot_targets lists a level twice")
        for sp in self.splits:
            suite.parse_split(sp)
        if not (self.domains and self.levels and self.splits):
            raise ValueError("SuiteRequest needs at least one domain, level and split")
        if self.train_per_config < 1 or self.fewshot_per_config < 1:
            raise ValueError("per-config counts must be >= 1, got "
                             f"{self.train_per_config} and {self.fewshot_per_config}")
        if self.max_rounds < 1:
            raise ValueError(f"max_rounds must be >= 1, got {self.max_rounds}")
        if self.spare_per_config < 0 or self.replacement_lanes < 1:
            raise ValueError(f"spare_per_config must be >= 0 and replacement_lanes >= 1, got "
                             f"{self.spare_per_config} and {self.replacement_lanes}")
        known = ("auto",) + SCHEDULES
        if self.schedule not in known:
            raise ValueError(f"unknown schedule {self.schedule!r}; known: {', '.join(known)}")
        if not self.queue_slack >= 1.0:
            raise ValueError(f"queue_slack must be >= 1, got {self.queue_slack}")
        if not 0 <= self.seed < 2**31:
            raise ValueError(f"seed must be in [0, 2**31), got {self.seed}")
        # Episode numbers (attempt * configs + config) must fit the uint32 ``seeds``.
        per_config = max(self.train_per_config if "train" in self.splits else 0,
                         self.fewshot_per_config if "fewshot" in self.splits else 0)
        attempts = (per_config + self.spare_per_config
                    + (self.max_rounds - 1) * self.replacement_lanes)
        configs = max(len(suite.configs(lv, "train")) if "train" in self.splits else 1
                      for lv in self.levels)
        if attempts * configs >= 2**32:
            raise ValueError(f"counts too large: up to {attempts} episodes per configuration "
                             f"of {configs} would number episodes beyond 2**32")


@dataclasses.dataclass(frozen=True)
class Job:
    """One dataset: its file and the configurations (with counts) it holds."""

    domain: str
    level: str
    split: str
    configs: tuple[suite.TaskConfig, ...]
    per_config: int

    @property
    def file(self) -> str:
        config = self.configs[0] if self.split == "fewshot" else None
        return mf.dataset_path(self.domain, self.level, self.split, config)


def plan(request: SuiteRequest) -> list[Job]:
    """The datasets of a request: one train set per level, one few-shot set per target (the
    suite's, or the request's ``fewshot_targets``)."""
    jobs = []
    targets = dict(request.fewshot_targets)
    for domain in request.domains:
        for level in request.levels:
            for split in request.splits:
                configs = suite.configs(level, split)
                if split == "fewshot" and request.fewshot_targets:
                    configs = targets.get(level, ())
                if split == "train":
                    jobs.append(Job(domain, level, split, configs, request.train_per_config))
                else:
                    jobs += [Job(domain, level, split, (c,), request.fewshot_per_config)
                             for c in configs]
    return jobs


EPISODE_KEYS = "fold_in(fold_in(PRNGKey(seed), crc32(file)), seeds[i])"
"""How :func:`episode_keys` makes a reset key, as the manifest's generator records it."""


def dataset_code(file: str) -> int:
    """The 32-bit number a dataset's keys are folded with: crc32 of its file's path."""
    return zlib.crc32(file.encode("utf-8"))


def episode_keys(seed: int, files: Sequence[str], episodes: Sequence[int]) -> jax.Array:
    """(n, 2) uint32 reset keys of episodes ``episodes[k]`` of the datasets ``files[k]``:
    ``fold_in(fold_in(PRNGKey(seed), crc32(file)), episode)``.

    An episode of a suite is reproduced with its manifest's ``generator.request.seed``,
    an entry's ``file`` and one of its ``seeds``.
    """
    eps = np.asarray(episodes, np.int64)
    if len(files) != len(eps) or np.any(eps < 0) or np.any(eps >= 2**32):
        raise ValueError("episode_keys needs one episode number in [0, 2**32) per file")
    codes = jnp.asarray(np.array([dataset_code(f) for f in files], np.uint32))
    base = jax.random.PRNGKey(seed)
    fold = lambda d, e: jax.random.fold_in(jax.random.fold_in(base, d), e)  # noqa: E731
    return jax.vmap(fold)(codes, jnp.asarray(eps.astype(np.uint32)))


@dataclasses.dataclass
class _Slot:
    """Progress of one (job, config): kept trajectories, episodes run and failed so far
    (attempts - failed - len(kept) succeeded beyond the count and were not kept).

    The config is the job's ``index``-th of ``stride``: its ``a``-th episode (from 0) is
    the dataset's episode number ``a * stride + index``.
    """

    job: int
    config: suite.TaskConfig
    needed: int
    index: int
    stride: int
    kept: list = dataclasses.field(default_factory=list)
    attempts: int = 0
    failed: int = 0

    def next_episode(self) -> int:
        """Counts an episode started; returns its number within the dataset."""
        self.attempts += 1
        return (self.attempts - 1) * self.stride + self.index


def _trajectories(rows: list[dict], domain_id: int) -> fmt.Trajectories:
    """Stacks kept lanes (host numpy, each with only its own steps: see
    :meth:`experts.generate.HostRollout.lane`) into Trajectories padded to their longest
    episode with :data:`experts.dataset_format.PAD_VALUES`."""
    lengths = np.array([r["lengths"] for r in rows], np.int32)
    t = int(lengths.max())

    def stack(name, end, dtype):
        first = np.asarray(rows[0][name])
        x = np.full((len(rows), end) + first.shape[1:], fmt.PAD_VALUES[name], dtype)
        for i, r in enumerate(rows):
            x[i, :len(r[name])] = r[name]
        return x

    return fmt.Trajectories(
        observations=stack("observations", t + 1, np.float32),
        actions=stack("actions", t, np.float32),
        rewards=stack("rewards", t, np.float32),
        valid=np.arange(t)[None] < lengths[:, None],
        stage=stack("stage", t, np.int8), subtask=stack("subtask", t, np.int8),
        omega=stack("omega", t, np.float32),
        lengths=lengths,
        sequence=np.array([r["sequence"] for r in rows], np.int8),
        config_omega=np.array([r["config_omega"] for r in rows], np.float32),
        domain=np.full(len(rows), domain_id, np.int8),
        seeds=np.array([r["seed"] for r in rows], np.uint32),
        stages_completed=np.array([r["stages_completed"] for r in rows], np.int8),
    )


def write_datasets(folder: str, jobs: list[Job], slots: list[_Slot],
                   threads: Optional[int] = None) -> tuple[list[dict], list[str]]:
    """Writes the dataset of every job whose slots are all full under ``folder`` (at its
    file's relative path); returns (manifest entries in plan order, descriptions of the
    configurations short of their count).

    Writing is host work (stacking, npz, fsync, sha256), 0.8 GB for the full suite;
    ``threads`` (default: up to 16, one per core) overlap it, since numpy copies, file I/O
    and hashlib release the GIL.
    """
    missing, complete = [], []
    for j, job in enumerate(jobs):
        js = [s for s in slots if s.job == j]
        if any(len(s.kept) < s.needed for s in js):
            missing += [f"{job.domain}/{job.level}/{s.config.name}: {len(s.kept)}/{s.needed} "
                        f"after {s.attempts} episodes" for s in js if len(s.kept) < s.needed]
        else:
            complete.append((job, js))

    def write(item) -> dict:
        job, js = item
        traj = _trajectories([r for s in js for r in s.kept], parse_domain(job.domain))
        sha = fmt.save_npz(os.path.join(folder, *job.file.split("/")), traj)
        attempts, failed = sum(s.attempts for s in js), sum(s.failed for s in js)
        return mf.dataset_entry(
            job.file, job.domain, job.level, job.split, job.configs, traj, sha,
            requested=job.per_config * len(job.configs), attempts=attempts, failed=failed,
            success_rate=(attempts - failed) / max(attempts, 1))

    threads = threads or min(16, os.cpu_count() or 1)
    with concurrent.futures.ThreadPoolExecutor(threads) as pool:
        return list(pool.map(write, complete)), missing


def check_output_root(root: str, overwrite: bool,
                      request: Optional[SuiteRequest] = None) -> Optional[dict]:
    """Checks the output folder before any work: refuses a non-empty one unless
    ``overwrite``, and then one whose datasets the write could not keep beside its own
    (:func:`experts.manifest.keepable_manifest`; without ``request``, as if it replaced
    none). Returns the manifest whose datasets the write keeps, or None.

    Raises:
      FileExistsError: naming the folder or its manifest.
    """
    if os.path.isfile(root):
        raise FileExistsError(f"output {root} is a file, not a folder")
    if not (os.path.isdir(root) and os.listdir(root)):
        return None
    if not overwrite:
        raise FileExistsError(f"output folder {root} is not empty; pass overwrite=True "
                              "(CLI: --overwrite) to write into it")
    return mf.keepable_manifest(root, [job.file for job in plan(request)] if request else [])


ESTIMATE_PATH_M = 0.25
"""Path length (m) assumed for every stage when estimating an episode's length."""


def _queue_plan(env: envs.MultiStageEnv, domain: np.ndarray, omega: np.ndarray,
                slack: float, n_dev: int) -> tuple[np.ndarray, int]:
    """The queue schedule of a round: (lane order, slots per device).

    Each lane's length is estimated as the sum of its four stages' time budgets for a
    typical path (:func:`envs.domains.time_budget`; exact lengths are unknown before the
    run, but the budgets order them: omega-0 speed and energy stages are the long ones).
    The lanes are sorted longest first and dealt round-robin to the devices' contiguous
    blocks (``shard_map_local`` splits the lane axis into blocks of ceil(n / n_dev)), and
    each device gets ``slack * sum / max`` slots of its block's estimates: enough that the
    longest episodes set the loop's length rather than the queue's total work.

    Args:
      domain: (n,) domain ids; omega: (n, 4) per-stage omegas.
    Returns:
      order: (n,) int, lane indices in the order to pass to ``collect``; slots: int.
    """
    budgets = dom.time_budget(env.config.domain, jnp.asarray(domain)[:, None],
                              jnp.asarray(omega), ESTIMATE_PATH_M, env.config.dt)
    est = np.asarray(budgets).sum(axis=1).astype(np.float64)
    n = len(est)
    longest_first = np.argsort(-est, kind="stable")
    m = -(-n // n_dev)
    sizes = [max(0, min(m, n - d * m)) for d in range(n_dev)]
    blocks, d = [[] for _ in range(n_dev)], 0
    for lane in longest_first:
        while len(blocks[d]) >= sizes[d]:
            d = (d + 1) % n_dev
        blocks[d].append(int(lane))
        d = (d + 1) % n_dev
    slots = max(int(np.ceil(slack * est[b].sum() / est[b].max())) for b in blocks if b)
    return np.concatenate([np.asarray(b, np.int64) for b in blocks if b]), min(slots, m)


def _collect_round(collect, env: envs.MultiStageEnv, keys: jax.Array, params: envs.EnvParams,
                   queue_slack: Optional[float] = None):
    """One round's episodes on the device and back: (HostRollout, at, slots, device s, host s).

    ``queue_slack`` None: lockstep; else the queue schedule of :func:`_queue_plan` (or
    lockstep where the plan gives every lane a slot). Lane k
    of ``keys``/``params`` is ``host.lane(at[k])``: the device sees the lanes in the
    queue's order, but each keeps its own key, so its episode is the same either way.
    (``slots`` is the collector's queue width, unrelated to the suite's _Slot records.)
    """
    n = keys.shape[0]
    order, slots, run = np.arange(n), None, (keys, params)
    if queue_slack is not None:
        n_dev = lane_mesh().devices.size
        order, slots = _queue_plan(env, np.asarray(params.domain), np.asarray(params.omega),
                                   queue_slack, n_dev)
        if slots >= -(-n // n_dev):  # a slot per lane: lockstep, without a program of its own
            order, slots = np.arange(n), None
        run = jax.tree.map(lambda x: x[jnp.asarray(order)], run)
    t0 = time.perf_counter()
    out = jax.block_until_ready(collect(run[0], run[1], run[1].omega, slots=slots))
    t1 = time.perf_counter()
    host = fetch_rollout(out)  # each lane's own steps only: about half the padded bytes
    at = np.empty(n, np.int64)
    at[order] = np.arange(n)
    return host, at, slots, t1 - t0, time.perf_counter() - t1


@functools.lru_cache(maxsize=8)
def cached_collector(env: envs.MultiStageEnv, cfg: CollectorConfig):
    """The collector :func:`generate_suite` uses for (env object, config), made once:
    a second suite with the same env reuses the compiled programs instead of tracing and
    compiling again, and a caller holding this function runs the suite's very program
    (the tests share one compile this way). Same signature as
    :func:`experts.generate.make_collector`'s result."""
    return make_collector(env, cfg)


def generate_suite(root: str, request: SuiteRequest = SuiteRequest(), *,
                   overwrite: bool = False, env: Optional[envs.MultiStageEnv] = None,
                   collector_config: CollectorConfig = CollectorConfig(),
                   log: Callable[[str], None] = print) -> dict:
    """Generates, writes and returns the manifest of the requested datasets.

    With ``overwrite``, ``root`` may hold datasets already: each dataset this call writes
    replaces the one of the same file, and the manifest goes on listing, unchanged, every
    dataset it does not write (its generator's ``previous`` says which, and what made
    them). Nothing else in ``root`` is touched. The new files are written into a
    temporary folder inside ``root`` first and then moved into place by
    :func:`experts.manifest.commit_staged`, so that every dataset the manifest lists
    loads at every moment, a killed run included (which may leave its ``.staging-*``
    folder behind, to be deleted).

    In a run of several processes (:mod:`duskill_base.distributed`) every process makes
    this call with the same arguments: the episodes run over every process's devices,
    process 0 alone logs and writes the files and the manifest, and every process returns
    that manifest (and raises as process 0 does).

    Raises:
      FileExistsError: ``root`` is not empty and ``overwrite`` is False, or it holds
        datasets that cannot be kept (:func:`check_output_root`); before any work.
      RuntimeError: some configuration did not reach its count within ``max_rounds``
        (the datasets that did are written first, and the manifest lists them).
    """
    check_output_root(root, overwrite, request)
    if not distributed.is_main():
        log = lambda _: None  # noqa: E731
    env = env or envs.MultiStageEnv()
    cfg = dataclasses.replace(collector_config, max_steps=request.max_steps
                              or collector_config.max_steps)
    collect = cached_collector(env, cfg)
    jobs = plan(request)
    slots = [_Slot(j, c, job.per_config, index=i, stride=len(job.configs))
             for j, job in enumerate(jobs) for i, c in enumerate(job.configs)]
    timings = {"rounds": []}
    schedule = resolve_schedule(request.schedule)
    first = [i for i, s in enumerate(slots) for _ in range(s.needed + request.spare_per_config)]
    width = min(request.replacement_lanes, len(first))
    t_start = time.perf_counter()
    # a progress bar with its ETA on stderr, drawn where that is a terminal (disable=None):
    # the episodes kept of those needed, after each round (one device call)
    progress = bar(total=sum(s.needed for s in slots), unit="episode",
                   desc="expert episodes kept")
    for rnd in range(request.max_rounds):
        missing = [i for i, s in enumerate(slots) for _ in range(s.needed - len(s.kept))]
        if not missing:
            break
        # Later rounds: the missing episodes, cycled to the fixed width (extra tries of the
        # hard ones).
        lane_slots = first if rnd == 0 else [missing[k % len(missing)] for k in range(width)]
        n = len(lane_slots)
        episodes = np.array([slots[i].next_episode() for i in lane_slots], np.int64)
        params = envs.EnvParams(
            sequence=jnp.asarray([parse_sequence(slots[i].config.sequence) for i in lane_slots],
                                 jnp.int32),
            domain=jnp.asarray([parse_domain(jobs[slots[i].job].domain) for i in lane_slots],
                               jnp.int32),
            omega=jnp.asarray([slots[i].config.omega for i in lane_slots], jnp.float32))
        keys = episode_keys(request.seed, [jobs[slots[i].job].file for i in lane_slots],
                            episodes)
        queue = request.queue_slack if rnd == 0 and schedule == "queue" else None
        progress.set_postfix_str(f"round {rnd + 1}: {n} episodes on the device")
        host, at, n_slots, wall, host_s = _collect_round(collect, env, keys, params, queue)
        t_max = int(host.lengths.max())
        ok = (host.stages_completed == 4) & ~host.nonfinite
        used = 0
        for k in range(n):
            slot, j = slots[lane_slots[k]], int(at[k])
            slot.failed += int(not ok[j])
            if ok[j] and len(slot.kept) < slot.needed:
                used += 1
                slot.kept.append(dict(
                    **host.lane(j), lengths=host.lengths[j],
                    sequence=parse_sequence(slot.config.sequence), config_omega=slot.config.omega,
                    seed=int(episodes[k]), stages_completed=host.stages_completed[j]))
        steps = int(np.sum(host.lengths))
        failed = int(n - ok.sum())
        timings["rounds"].append(dict(lanes=n, slots=n_slots, wall_s=wall,
                                      longest_episode=t_max,
                                      valid_env_steps=steps, kept=used, failed=failed,
                                      host_s=host_s))
        progress.set_postfix_str(f"after round {rnd + 1}", refresh=False)
        progress.update(used)
        through = f" through {n_slots} slots" if n_slots else ""
        log(f"round {rnd + 1}: {n} episodes{through} in {wall:.1f} s, {used} kept, "
            f"{failed} failed, "
            f"{len(missing) - used} still missing; longest episode {t_max} steps")
    progress.close()
    timings["generation_s"] = time.perf_counter() - t_start

    def write() -> dict:
        t_write = time.perf_counter()
        os.makedirs(root, exist_ok=True)
        staging = tempfile.mkdtemp(prefix=".staging-", dir=root)
        try:
            entries, missing = write_datasets(staging, jobs, slots)
            timings["write_s"] = time.perf_counter() - t_write
            generator = dict(request=dataclasses.asdict(request), episode_keys=EPISODE_KEYS,
                             schedule=schedule, device=jax.devices()[0].device_kind,
                             devices=jax.device_count(), processes=jax.process_count(),
                             timings=timings, incomplete=missing)
            previous = mf.keepable_manifest(root, [job.file for job in jobs])
            return mf.commit_staged(root, staging, entries, previous, generator)
        finally:
            shutil.rmtree(staging, ignore_errors=True)  # this call's own folder

    manifest = distributed.on_main("generate_suite", write)
    missing = manifest["generator"]["incomplete"]
    if missing:
        raise RuntimeError("these configurations did not reach their counts (their datasets "
                           "were not written): " + "; ".join(missing))
    return manifest
