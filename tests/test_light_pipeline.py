"""The light-basis family's choose stage as the pipeline runs it, and the default model on Dask.

``workflow run`` works out the candidates and validation folds (``prepare_light``) in a thread
while the tiles are observed; the choice must be the one ``finalize_light`` makes on its own, and
a Dask run of the default model must publish the serial run's asset.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench.pipeline import store_from_synth
from catalog.api import Catalog
from paintlight import lightbasis as lb
from paintlight.synth import make_dome
from workflow.executors import DaskExecutor, SerialExecutor
from workflow.lightstages import finalize_light, observe_tile, prepare_light
from workflow.pipeline import run_home
from workflow.plan import CaptureInfo, Settings, make_plan, prepare_work
from workflow.progress import NullProgress
from workflow.stages import merge_partials


def _observed(info, settings, tmp_path):
    """The merged observe-stage partial of every tile of a capture (the choose stage's input)."""
    plan = make_plan(info, settings, tmp_path / "home")
    prepare_work({"capture": info, "settings": settings, "tile_size": plan.job.tile_size, "param_shapes": {},
                  "param_dtypes": {}}, Path(plan.job.work_url))
    return SerialExecutor().map_reduce("x: fit", observe_tile, (plan.job,), list(plan.tiles), merge_partials,
                                       lambda *_: None)


def test_prepare_light_lists_the_candidates_and_folds_of_the_family(tmp_path):
    cap = make_dome(24, 20, seed=1)
    info = CaptureInfo.open(store_from_synth(tmp_path, cap, 16))
    L = info.nominal_dirs()
    auto = prepare_light(info, Settings())
    assert list(auto.candidates) == lb.candidates(L) + [lb.Candidate(f) for f in lb.CLASSIC + ("rbf",)]
    folds = lb.inner_folds(L)
    assert len(auto.folds) == len(folds)
    for (a_in, a_out), (b_in, b_out) in zip(auto.folds, folds, strict=True):
        np.testing.assert_array_equal(a_in, b_in)
        np.testing.assert_array_equal(a_out, b_out)
    assert list(prepare_light(info, Settings(model="lightpca")).candidates) == lb.candidates(L)
    assert prepare_light(info, Settings(model="hsh2")).candidates == (lb.Candidate("hsh2"),)


@pytest.mark.parametrize("model", ["auto", "rbf"])
def test_choose_stage_with_the_prepared_folds_equals_the_one_that_makes_them(model, tmp_path):
    info = CaptureInfo.open(store_from_synth(tmp_path / "home", make_dome(40, 30, seed=2), 16))
    settings = Settings(model=model)
    total = _observed(info, settings, tmp_path)
    made = finalize_light(total, info, settings)
    given = finalize_light(total, info, settings, prep=prepare_light(info, settings))
    assert given.choice == made.choice and given.heldout_rms == made.heldout_rms
    np.testing.assert_array_equal(given.encoder.projection, made.encoder.projection)
    np.testing.assert_array_equal(given.scale, made.scale)
    # the folds decide the validation: other folds, another estimate
    other = prepare_light(info, settings)
    other = type(other)(candidates=other.candidates, folds=other.folds[:2])
    assert finalize_light(total, info, settings, prep=other).heldout_rms != made.heldout_rms


@pytest.mark.slow
def test_default_model_on_dask_equals_serial(tmp_path):
    from distributed import Client, LocalCluster

    cap = make_dome(70, 52, seed=6)
    homes = {name: tmp_path / name for name in ("serial", "dask")}
    for home in homes.values():
        store_from_synth(home, cap, 32)
    run_home(homes["serial"], Settings(), SerialExecutor(), NullProgress())
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        (res,) = run_home(homes["dask"], Settings(), DaskExecutor(client), NullProgress())
    assert res.status == "published"
    got = {}
    for name, home in homes.items():
        with Catalog(home) as cat:
            got[name] = (cat.load_asset(cap.id), cat.get(cap.id))
    (a, ra), (b, rb) = got["dask"], got["serial"]
    assert ra.metrics.extra["representation"] == rb.metrics.extra["representation"]
    assert ra.metrics.heldout_rms == rb.metrics.heldout_rms
    np.testing.assert_array_equal(a.params["planes"], b.params["planes"])
    np.testing.assert_array_equal(a.light_components, b.light_components)
    assert ra.provenance["executor"] == "dask"
