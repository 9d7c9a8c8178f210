"""Records and dataset roots shared by the tests of the few-shot tables (no MJX)."""

from duskill_base.files import write_json
from duskill_mjx.methods import make_method
from experts import manifest as mf
from experts import suite
from train.cells import CELL_FORMAT, cell_config, cell_path


def make_cell(method, domain, level, mean):
    """A cell record with the fields the table files read, as ``run_method`` writes one
    (its method's default config; no protocol fields, no per-stage counts)."""
    return dict(format=CELL_FORMAT, method=method, key=method.lower(), domain=domain,
                level=level, mean=mean, std=0.1, per_seed=[mean] * 3, per_target={"t": mean},
                seeds=3, episodes_per_target_and_seed=10, device="test", commit="x",
                config=cell_config(make_method(method)), pretrained_by=method.lower(),
                outcomes=dict(reached=mean, over_constraint=0.0, timed_out=4.0 - mean,
                              cut_off=0.0),
                wall_s=dict(pretrain=1.0, fewshot=1.0, evaluate=1.0))


def write_cell(out, method, domain, level, mean, **fields):
    """Writes :func:`make_cell`'s record (``fields`` added) as ``out``'s cell; returns it."""
    rec = dict(make_cell(method, domain, level, mean), **fields)
    write_json(cell_path(out, method, domain, level), rec)
    return rec


def empty_root(path):
    """A dataset root whose manifest lists no datasets."""
    mf.write_manifest(str(path), mf.new_manifest({"tool": "test"}, []))
    return str(path)


def manifest_with_speed_source(root, traj, fewshot_sha="b" * 64):
    """A manifest (no files) of speed/source's train set and its 3 few-shot targets, every
    few-shot entry with the sha256 ``fewshot_sha``: what cell_protocol reads."""
    rel = mf.dataset_path("speed", "source", "train")
    entry = lambda rel, split, configs, sha: mf.dataset_entry(
        rel, "speed", "source", split, configs, traj, sha, requested=5, attempts=5, failed=0,
        success_rate=1.0)
    entries = [entry(rel, "train", list(suite.configs("source", "train")), "a" * 64)]
    for t in suite.configs("source", "fewshot"):
        entries.append(entry(mf.dataset_path("speed", "source", "fewshot", t), "fewshot", [t],
                             fewshot_sha))
    mf.write_manifest(root, mf.new_manifest({"tool": "test"}, entries), overwrite=True)


def shots_manifest(root, trajectories, skip_last=False):
    """A manifest listing a few-shot set of ``trajectories`` per speed Level-3 target."""
    targets = suite.configs("level3", "fewshot")
    entries = [dict(file=mf.dataset_path("speed", "level3", "fewshot", t), domain="speed",
                    level="level3", split="fewshot", configs=[mf.config_to_json(t)],
                    trajectories=trajectories, requested=trajectories, attempts=trajectories,
                    failed=0, success_rate=1.0, seeds=list(range(trajectories)),
                    sha256="0" * 64, shape={"T": 10})
               for t in targets[:len(targets) - skip_last]]
    mf.write_manifest(root, mf.new_manifest({"tool": "test"}, entries))
    return root

