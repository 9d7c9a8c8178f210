"""``duskill-mjx reproduce``'s few-shot curve (train.reproduce): its files, its cache, the
check of its few-shot data before any table runs, and its figure (no MJX)."""

import json
import os

import pytest
from table_helpers import empty_root, make_cell, shots_manifest

from duskill_base.files import write_json
from train import reproduce
from train.cells import cell_path
from train.presets import curve_shots
from train.table_config import TableConfig


@pytest.fixture
def root(tmp_path):
    return empty_root(tmp_path / "data"), str(tmp_path / "out")


def test_write_curve_writes_every_point_of_every_method(tmp_path):
    curves = [dict(method=m, domain="speed", level="level3", seeds=3, device="cpu",
                   curve={1: (1.5 + i, 0.25), 3: (2.0 + i, 0.5), 20: (3.5, 0.0)})
              for i, m in enumerate(("DuSkill", "SPiRL-c"))]
    reproduce.write_curve(str(tmp_path), curves, (1, 3, 20))
    rows = (tmp_path / "fewshot_curve.csv").read_text().splitlines()
    assert rows[0] == "method,domain,level,trajectories,mean,std,seeds,device"
    assert rows[1:] == [f"{m},speed,level3,{k},{mean:.4f},{std:.4f},3,cpu"
                        for c in curves for m in [c["method"]]
                        for k, (mean, std) in c["curve"].items()]
    back = json.loads((tmp_path / "fewshot_curve.json").read_text())
    assert [c["method"] for c in back] == ["DuSkill", "SPiRL-c"]
    assert (tmp_path / "fewshot_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_curve_cache_computes_each_method_once_and_refuses_other_settings(root, monkeypatch):
    data, out = root
    shots = empty_root(os.path.join(os.path.dirname(data), "shots"))
    computed = []

    def fake_run_method(cfg, name, cells, log=print):  # the Level-3 cell the curve needs
        rec = make_cell(name, "speed", "level3", 3.0)
        rec["pretrain_identity"] = {"pretrain": name, "steps": cfg.pretrain_steps}
        write_json(cell_path(cfg.out, name, "speed", "level3"), rec)

    def fake_curve(cfg, name, domain, level, shots_data, ks, log=print):
        computed.append(name)
        return dict(method=name, domain=domain, level=level, seeds=3, device="test",
                    curve={k: (1.0 + k / 10, 0.1) for k in ks})

    monkeypatch.setattr(reproduce, "run_method", fake_run_method)
    monkeypatch.setattr(reproduce, "fewshot_curve", fake_curve)
    cfg = TableConfig(data=data, out=out, methods=("duskill", "spirl-c"), levels=("level3",))
    first = reproduce.cached_curve(cfg, "duskill", shots, (1, 5), log=lambda m: None)
    again = reproduce.cached_curve(cfg, "duskill", shots, (1, 5), log=lambda m: None)
    assert computed == ["duskill"] and again["curve"] == first["curve"] == {1: (1.1, 0.1),
                                                                            5: (1.5, 0.1)}
    reproduce.cached_curve(cfg, "spirl-c", shots, (1, 5), log=lambda m: None)
    assert computed == ["duskill", "spirl-c"]  # a method added later computes alone
    with pytest.raises(ValueError, match=r"other settings \(shots\)"):
        reproduce.cached_curve(cfg, "duskill", shots, (1, 3, 5), log=lambda m: None)
    other = TableConfig(data=data, out=out, methods=("duskill",), levels=("level3",),
                        episodes=5)
    with pytest.raises(ValueError, match=r"other settings \(episodes\)"):
        reproduce.cached_curve(other, "duskill", shots, (1, 5), log=lambda m: None)
    assert computed == ["duskill", "spirl-c"]


def test_reproduce_refuses_short_shots_data_before_any_table_runs(root, tmp_path, monkeypatch):
    """The curve's few-shot folder is checked against max(shots) up front, so a folder made
    with the default 3 few-shot trajectories fails at once, not after Tables 1 to 3."""
    data, out = root
    ran = []
    monkeypatch.setattr(reproduce, "run_table", lambda *a, **k: ran.append("table"))
    short = shots_manifest(str(tmp_path / "short"), 3)
    with pytest.raises(ValueError, match=r"short/manifest.json: speed/level3/fewshot/.*\.npz "
                                         r"has 3 trajectories, the curve needs 20"):
        reproduce.reproduce(data, out, shots_data=short, parts=("table1", "curve"))
    gap = shots_manifest(str(tmp_path / "gap"), 20, skip_last=True)
    with pytest.raises(ValueError, match=r"gap/manifest.json: speed/level3/fewshot has no config"):
        reproduce.reproduce(data, out, shots_data=gap, parts=("table1", "curve"))
    with pytest.raises(ValueError, match="unknown preset 'gpu'"):
        reproduce.reproduce(data, out, preset="gpu", parts=("table2",))
    assert ran == [] and not os.path.exists(out)
    reproduce.check_shots_data(short, curve_shots("cpu", reproduce.CURVE_SHOTS))  # <= 2
    reproduce.check_shots_data(shots_manifest(str(tmp_path / "full"), 20), (1, 20))
    with pytest.raises(ValueError, match="at least 1"):
        reproduce.check_shots_data(short, (0, 2))


def test_curves_draw_every_band_under_every_line():
    """A later method's std band must not hide an earlier method's line: DuSkill's line at
    2.0 lies inside SPiRL-c's band (2.5 +- 1) and keeps its own colour."""
    import io

    import numpy as np
    from matplotlib.colors import to_rgb
    from PIL import Image

    from train.plots import METHOD_COLORS, figure_bytes, learning_curves_figure

    pts = lambda m, s: [{"mean": m, "std": s} for _ in range(3)]  # noqa: E731
    records = [{"column": col, "env_steps": [0, 10, 20],
                "levels": {"level3": {"row": "t", "curve": pts(m, s)}}}
               for col, m, s in (("DuSkill", 2.0, 0.0), ("SPiRL-c", 2.5, 1.0))]
    fig = learning_curves_figure(records)
    img = Image.open(io.BytesIO(figure_bytes(fig))).convert("RGB")
    # the pixel of DuSkill's line at x = 15, in the PNG's pixels (top-left origin)
    x, y = fig.get_axes()[0].transData.transform((15, 2.0)) * img.size[0] / fig.bbox.width
    got = np.asarray(img.getpixel((int(x), int(img.size[1] - y))))
    np.testing.assert_allclose(got, np.asarray(to_rgb(METHOD_COLORS["DuSkill"])) * 255, atol=3)
