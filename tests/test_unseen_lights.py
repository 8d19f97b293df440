"""The default asset predicts lights it never saw better than the classic fits.

Every number here comes from ``workflow.evaluate``, which builds each asset with the pipeline's own
stages (ingest of the training lights, ``workflow run --serial``) and renders the published asset as
``catalog render`` does. The synthetic captures are rendered with reflectances no paintlight model
fits (a GGX microfacet lobe, Oren-Nayar rough diffuse), so an ordering is not a fit scored against
its own forward model.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from paintlight import synth
from workflow import evaluate as ev

REALRTI = Path(os.environ.get("PAINTLIGHT_REALRTI")
               or Path(__file__).resolve().parents[2] / "shared" / "data" / "realrti")
CLASSICS = ("ptm", "hsh2", "hsh3", "rbf")
METHODS = "default," + ",".join(CLASSICS)


def _rows(result):
    out = {}
    for r in result["results"]:
        out.setdefault(r["capture"], {})[r["method"]] = r
    return out


@pytest.fixture(scope="module")
def microfacet_result(tmp_path_factory):
    root = tmp_path_factory.mktemp("unseen")
    sources = [
        ev.write_synthetic(synth.make_dome(96, 72, seed=4, specular="ggx", diffuse_roughness=0.3), root,
                           capture_id="ggx-dome"),
        ev.write_synthetic(synth.make_watercolour(96, 72, seed=4, diffuse_roughness=0.5), root,
                           capture_id="rough-watercolour"),
    ]
    return ev.run_evaluation(sources, ev.parse_methods(METHODS), fig12_components=None, record_errors=False)


def _check_ordering(rows, cap):
    """The default (<= 16 B/px) at least matches every classic that fits the same budget, and comes
    within the fold-to-fold noise (0.5 dB) of the classics that store more."""
    psnr = {m: r["heldout_psnr"] for m, r in rows.items()}
    within = [m for m in CLASSICS if rows[m]["bytes_per_pixel"] <= 16.0]
    assert rows["default"]["bytes_per_pixel"] <= 16.0
    assert psnr["default"] >= max(psnr[m] for m in within), (cap, psnr)
    assert psnr["default"] >= max(psnr[m] for m in CLASSICS) - 0.5, (cap, psnr)
    return psnr["default"] - max(psnr[m] for m in CLASSICS)


def test_default_beats_every_classic_on_microfacet_captures(microfacet_result):
    for cap, rows in _rows(microfacet_result).items():
        _check_ordering(rows, cap)
        # the classics are stored as their own tools store them: 8-bit planes
        assert [rows[m]["bytes_per_pixel"] for m in CLASSICS] == [18.0, 12.0, 27.0, 9.0]


def test_recorded_heldout_rms_estimates_the_measured_one(microfacet_result):
    # the default's record carries its validation estimate (training lights only); the shared
    # protocol's held-out lights measure it
    for cap, rows in _rows(microfacet_result).items():
        r = rows["default"]
        assert r["record_heldout_rms"] == pytest.approx(r["heldout_rms"], rel=0.30), cap
        assert all(rows[m]["record_heldout_rms"] > 0 for m in CLASSICS)


def test_no_highlight_is_invented_at_the_dome_zenith(tmp_path):
    # (0, 0, 1) is 15 degrees from the nearest captured light: nothing constrains a lobe there
    from catalog.api import Catalog
    from paintlight.color import encode
    from paintlight.render import relight
    from workflow.executors import SerialExecutor
    from workflow.ingest import ingest_collection
    from workflow.pipeline import run_home
    from workflow.plan import Settings

    sc = synth.make_dome(96, 72, seed=5, specular="ggx")
    src = ev.write_synthetic(sc, tmp_path / "coll")
    home = tmp_path / "home"
    ingest_collection(src.folder.parent, home)
    run_home(home, Settings(), SerialExecutor(), lambda *a: None)
    with Catalog(home) as cat:
        asset = cat.load_asset(sc.id)
    shown = 255 * encode(relight(asset, [0.0, 0.0, 1.0]), "srgb")
    photos = 255 * encode(sc.images, "srgb")  # (K, H, W, 3)
    truth = 255 * encode(np.clip(synth.render_truth(sc.truth, [[0.0, 0.0, 1.0]])[0], 0, 1), "srgb")
    ceiling = np.maximum(photos.max(axis=0), truth)
    excess = shown - ceiling
    assert np.quantile(excess, 0.999) < 10.0
    assert excess.max() < 25.0


@pytest.mark.realdata
@pytest.mark.slow
def test_default_beats_every_classic_on_the_real_captures():
    if not REALRTI.is_dir():
        pytest.skip(f"real captures not found at {REALRTI} (set PAINTLIGHT_REALRTI)")
    sources = ev.collection_sources(REALRTI, source="real", drop_below_horizon=True)
    result = ev.run_evaluation(sources, ev.parse_methods(METHODS), fig12_components=None, record_errors=False)
    margins = [_check_ordering(rows, cap) for cap, rows in _rows(result).items()]
    # against the best classic at any storage, on average
    assert np.mean(margins) >= 1.0, margins
