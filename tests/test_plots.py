"""The figures of train.plots, each drawn from a tiny record (and from the published
records in docs/results): the PNG decodes, the vector file beside it is there, and the
axes hold the record's numbers."""

import io
import json
import os

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from PIL import Image

from train import plots

DOCS = os.path.join(os.path.dirname(__file__), "..", "docs", "results")


def _curve(means, std=0.2):
    return [{"mean": m, "std": std, "per_seed": [m - std, m + std]} for m in means]


def _table2_record():
    """A run's table2.json in miniature: two methods, two levels, three evaluations."""
    steps = [0, 5000, 10000]
    return {"format": "duskill-mjx-table2-v1", "methods": {
        "bc": {"column": "BC+SAC", "env_steps": steps, "levels": {
            "source": {"row": "Source", "curve": _curve([3.0, 3.5, 4.0])},
            "level3": {"row": "Target", "curve": _curve([0.5, 1.0, 1.5])}}},
        "duskill": {"column": "DuSkill", "env_steps": steps, "levels": {
            "source": {"row": "Source", "curve": _curve([2.0, 2.5, 3.0])},
            "level3": {"row": "Target", "curve": _curve([1.0, 2.0, 2.9], std=0.5)}}}}}


def _fewshot_record():
    """What reproduce passes to the figure: int keys, (mean, std) tuples."""
    return [{"method": "DuSkill", "domain": "speed", "level": "level3", "seeds": 3,
             "curve": {1: (2.8, 0.1), 5: (3.4, 0.2), 20: (3.7, 0.05)}},
            {"method": "FIST*", "domain": "speed", "level": "level3", "seeds": 3,
             "curve": {1: (1.2, 0.3), 5: (1.4, 0.2), 20: (1.6, 0.1)}}]


def _embedding_report(domain=False, n=120):
    rng = np.random.default_rng(0)
    sub = rng.integers(0, 4, n)
    om = rng.integers(0, 5, n)
    xy_rho = np.eye(4)[sub][:, :2] * 10 + rng.normal(size=(n, 2))
    xy_sigma = np.stack([om * 5.0, rng.normal(size=n)], 1)
    pts = plots.embedding_points(xy_rho, xy_sigma, sub, om,
                                 rng.integers(0, 2, n) if domain else None)
    return {"title": "tiny", "projection": "tsne", "points": pts,
            "probes": {"subtask_from_z_rho": 0.9, "omega_from_z_rho": 0.4,
                       "subtask_from_z_sigma": 0.3, "omega_from_z_sigma": 0.95,
                       "domain_from_z_sigma": 0.8 if domain else None}}


def _matrix_record():
    m = np.clip(4 - 2 * np.abs(np.subtract.outer(np.arange(5), np.arange(5))), 0, 4)
    return {"device": "cpu", "omegas": [0.0, 2.0, 4.0, 6.0, 8.0],
            "matrices": {"speed": {"stages_completed": m.tolist(),
                                   "stages_reached": m.tolist()},
                         "wind": {"stages_completed": (m * 0.5).tolist(),
                                  "stages_reached": m.tolist()}}}


def _check_files(tmp_path, fig, name, vector="pdf"):
    """Saves ``fig``; the PNG decodes to an image with more than a few colours and the
    vector file is a non-empty file of its format. Returns the RGB pixels."""
    png, vec = plots.save_figure(fig, str(tmp_path / f"{name}.png"), vector=vector)
    assert vec == str(tmp_path / f"{name}.{vector}")
    img = Image.open(png)
    img.load()
    assert img.format == "PNG" and img.size[0] > 300 and img.size[1] > 200
    rgb = np.asarray(img.convert("RGB"))
    assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 8
    head = open(vec, "rb").read(200)
    assert os.path.getsize(vec) > 1000
    assert head.startswith(b"%PDF-") if vector == "pdf" else b"<svg" in head
    return rgb


def _has_colour(rgb, colour, tol=12):
    target = np.asarray(to_rgb(colour)) * 255
    return bool(np.any(np.all(np.abs(rgb.astype(float) - target) <= tol, axis=-1)))


def test_learning_curves_draw_each_methods_mean_and_spread(tmp_path):
    fig = plots.learning_curves_figure(_table2_record())
    axes = fig.get_axes()
    assert [a.get_title() for a in axes] == ["Source (source)", "Target (level3)"]
    for ax in axes:
        assert ax.get_xlabel() == "environment steps"
        assert len(ax.collections) == 2  # one shaded band per method
    assert axes[0].get_ylabel() == plots.STAGES_LABEL
    lines = {ln.get_label(): ln for ln in axes[1].get_lines()}
    np.testing.assert_allclose(lines["DuSkill"].get_ydata(), [1.0, 2.0, 2.9])
    np.testing.assert_allclose(lines["DuSkill"].get_xdata(), [0, 5000, 10000])
    # the band is mean +- std, clipped to the 4 stages
    band = axes[0].collections[0].get_paths()[0].vertices[:, 1]
    assert band.max() == pytest.approx(4.0) and band.min() == pytest.approx(2.8)
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert legend[:2] == ["BC+SAC", "DuSkill"] and "std" in legend[2]
    rgb = _check_files(tmp_path, fig, "curves")
    assert _has_colour(rgb, plots.METHOD_COLORS["DuSkill"])
    assert _has_colour(rgb, plots.METHOD_COLORS["BC+SAC"])
    one = plots.learning_curves_figure(list(_table2_record()["methods"].values()),
                                       levels=["level3"], methods=["DuSkill"])
    assert [a.get_title() for a in one.get_axes()] == ["Target (level3)"]
    assert [ln.get_label() for ln in one.get_axes()[0].get_lines()] == ["DuSkill"]
    with pytest.raises(ValueError, match="no curve"):
        plots.learning_curves_figure(_table2_record(), methods=["SPiRL-c"])


def test_learning_curves_redraw_from_the_saved_json():
    """The figure of a record and of its JSON read back are the same bytes."""
    rec = _table2_record()
    again = json.loads(json.dumps(rec))
    assert plots.figure_bytes(plots.learning_curves_figure(rec)) == plots.figure_bytes(
        plots.learning_curves_figure(again))
    other = json.loads(json.dumps(rec))
    other["methods"]["bc"]["levels"]["level3"]["curve"][1]["mean"] = 3.0
    assert plots.figure_bytes(plots.learning_curves_figure(rec)) != plots.figure_bytes(
        plots.learning_curves_figure(other))


def test_curve_cells_read_the_results_page_form():
    cells = [dict(method="DuSkill", level="level3", row="Target", setting=s, env_steps=[0, 10],
                  curve=_curve([1.0, v])) for s, v in (("sparse", 2.0), ("paper", 0.1))]
    with pytest.raises(ValueError, match="setting"):
        plots.curve_cells({"cells": cells})
    got = plots.curve_cells({"cells": cells}, setting="paper")
    assert len(got) == 1 and got[0]["curve"][1]["mean"] == 0.1
    with pytest.raises(ValueError, match="no setting"):
        plots.curve_cells({"cells": cells}, setting="other")
    with pytest.raises(ValueError, match="table2.json"):
        plots.curve_cells({"rows": []})


def test_fewshot_curve_draws_points_at_the_shots(tmp_path):
    fig = plots.fewshot_curve_figure(_fewshot_record())
    ax = fig.get_axes()[0]
    assert list(ax.get_xticks()) == [1, 5, 20]
    assert ax.get_xlabel() == "few-shot trajectories per target"
    assert ax.get_ylabel() == plots.STAGES_LABEL
    assert "speed level3" in ax.get_title()
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    np.testing.assert_allclose(lines["FIST*"].get_ydata(), [1.2, 1.4, 1.6])
    assert [t.get_text() for t in ax.get_legend().get_texts()][:2] == ["DuSkill", "FIST*"]
    rgb = _check_files(tmp_path, fig, "fewshot", vector="svg")
    assert _has_colour(rgb, plots.METHOD_COLORS["FIST*"])
    # its JSON as written (str keys, lists) draws the same figure
    saved = json.loads(json.dumps(_fewshot_record()))
    assert plots.figure_bytes(plots.fewshot_curve_figure(saved)) == plots.figure_bytes(fig)
    with pytest.raises(ValueError, match="fewshot_curve.json"):
        plots.fewshot_curve_figure({"curve": {}})


def test_embedding_figure_colours_each_panel_by_its_label(tmp_path):
    rep = _embedding_report()
    fig = plots.embedding_figure(rep)
    axes = fig.get_axes()
    assert len(axes) == 2
    assert axes[0].get_title().startswith("z_rho") and "sub-task 0.90" in axes[0].get_title()
    assert axes[1].get_title().startswith("z_sigma") and "omega 0.95" in axes[1].get_title()
    assert axes[0].get_xlabel().startswith("t-SNE 1")
    offsets = axes[1].collections[0].get_offsets()
    assert offsets.shape == (120, 2)
    assert sorted(map(tuple, np.asarray(offsets))) == sorted(map(tuple, rep["points"]["xy_sigma"]))
    counts = [sum(s == i for s in rep["points"]["subtask"]) for i in range(4)]
    legend = [t.get_text() for t in axes[0].get_legend().get_texts()]
    assert legend == [f"{n} ({c})" for n, c in zip(("puck", "drawer", "button", "door"), counts)
                      if c]
    rgb = _check_files(tmp_path, fig, "embeddings")
    for colour in plots.SUBTASK_COLORS:
        assert _has_colour(rgb, colour, tol=40)  # points drawn at alpha 0.7
    three = plots.embedding_figure(_embedding_report(domain=True))
    assert len(three.get_axes()) == 3 and "domain" in three.get_axes()[2].get_title()
    pca = plots.embedding_figure({**rep, "projection": "pca"}, title="other")
    assert pca.get_axes()[0].get_xlabel().startswith("PC 1")
    assert pca.get_suptitle() == "other"
    with pytest.raises(ValueError, match="points"):
        plots.embedding_figure({"title": "old record", "probes": {}})
    with pytest.raises(ValueError, match=r"\(M, 2\)"):
        plots.embedding_points(np.zeros((3, 2)), np.zeros((4, 2)), [0] * 3, [0] * 3)


def test_domain_matrix_heat_map_writes_every_cell(tmp_path):
    rec = _matrix_record()
    fig = plots.domain_matrix_figure(rec)
    axes = [a for a in fig.get_axes() if a.get_title()]
    assert [a.get_title() for a in axes] == ["speed", "wind"]
    texts = [t.get_text() for t in axes[0].texts]
    assert len(texts) == 25 and texts[0] == "4.00" and texts[2] == "0.00"
    assert [t.get_text() for t in axes[1].texts][1] == "1.00"
    assert axes[0].get_xlabel().startswith("domain's omega")
    assert [t.get_text() for t in axes[0].get_yticklabels()] == ["0", "2", "4", "6", "8"]
    np.testing.assert_allclose(axes[1].images[0].get_array(),
                               np.asarray(rec["matrices"]["wind"]["stages_completed"]))
    colorbar = [a for a in fig.get_axes() if not a.get_title()]
    assert colorbar and "stages completed" in colorbar[0].get_ylabel()
    _check_files(tmp_path, fig, "domain_matrix")
    only = plots.domain_matrix_figure(rec, domains=["wind"], key="stages_reached")
    assert [a.get_title() for a in only.get_axes() if a.get_title()] == ["wind"]
    with pytest.raises(ValueError, match="not in the record"):
        plots.domain_matrix_figure(rec, domains=["energy"])
    with pytest.raises(ValueError, match="no 'cost'"):
        plots.domain_matrix_figure(rec, key="cost")


def test_figure_bytes_are_deterministic_and_save_checks_its_path(tmp_path):
    for fmt in ("png", "pdf", "svg"):  # one record, one file: no dates in it
        assert plots.figure_bytes(plots.domain_matrix_figure(_matrix_record()), fmt) == \
            plots.figure_bytes(plots.domain_matrix_figure(_matrix_record()), fmt)
    fig = plots.domain_matrix_figure(_matrix_record())
    Image.open(io.BytesIO(plots.figure_bytes(fig))).verify()
    with pytest.raises(ValueError, match="fmt"):
        plots.figure_bytes(fig, "jpg")
    with pytest.raises(ValueError, match=".png"):
        plots.save_figure(fig, str(tmp_path / "x.pdf"))
    with pytest.raises(ValueError, match="vector"):
        plots.save_figure(fig, str(tmp_path / "x.png"), vector="eps")


def test_the_published_records_draw(tmp_path):
    """docs/results' JSON, as published: Table 2 (a run's table2.json), the few-shot curve
    and the domain-shift matrix."""
    with open(os.path.join(DOCS, "table2.json")) as f:
        t2 = json.load(f)
    fig = plots.learning_curves_figure(t2)
    assert [a.get_title() for a in fig.get_axes()] == ["Source (source)", "Target (level3)"]
    duskill = {ln.get_label(): ln for ln in fig.get_axes()[1].get_lines()}["DuSkill"]
    curve = t2["methods"]["duskill"]["levels"]["level3"]["curve"]
    np.testing.assert_allclose(duskill.get_ydata(), [p["mean"] for p in curve])
    _check_files(tmp_path, fig, "table2")
    with open(os.path.join(DOCS, "fewshot_curve.json")) as f:
        fs = json.load(f)
    fig = plots.fewshot_curve_figure(fs)
    assert len(fig.get_axes()[0].get_lines()) == len({p["method"] for p in fs["points"]})
    _check_files(tmp_path, fig, "fewshot_curve")
    with open(os.path.join(DOCS, "domain_matrix.json")) as f:
        dm = json.load(f)
    fig = plots.domain_matrix_figure(dm, domains=["speed", "wind"])
    assert "NVIDIA" in fig.get_axes()[0].get_title()  # each panel names its card
    _check_files(tmp_path, fig, "domain_matrix")
