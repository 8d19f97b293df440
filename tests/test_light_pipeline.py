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
from paintlight.residual import PCAState
from paintlight.synth import dome_directions, make_dome
from workflow.executors import DaskExecutor, SerialExecutor
from workflow.lightstages import finalize_light, observe_tile, prepare_light, validation_table
from workflow.pipeline import run_home
from workflow.plan import CaptureInfo, Settings, make_plan, prepare_work
from workflow.progress import NullProgress
from workflow.stages import merge_partials


def _observed(info, settings, tmp_path):
    """The merged observe-stage partial of every tile of a capture (the choose stage's input)."""
    plan = make_plan(info, settings, tmp_path / "home")
    prepare_work(Path(plan.job.work_url))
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


class _InProcessCluster:
    """An executor named as the Dask one whose tasks run at once in this process."""

    name = "dask"

    def __init__(self, n_workers: int = 1):
        self.n_workers = n_workers
        self.tasks = 0

    def submit(self, fn, *args, **kwargs):
        from concurrent.futures import Future

        self.tasks += 1
        done = Future()
        done.set_result(fn(*args, **kwargs))
        return done


@pytest.mark.parametrize("workers, tasks", [(1, 1), (2, 2), (3, 3), (8, 5)])
def test_validation_shared_with_a_cluster_is_the_table_made_alone(workers, tasks):
    """Rows from the cluster's tasks (one worker: half of them, the rest here; more: one task a
    worker, at most one a candidate): the same table, in order."""
    L = dome_directions(9, 75.0, 2)  # 9 lights: a fold holds 7 in, too few for HSH order 3's 9 terms
    Y = np.random.default_rng(0).uniform(0, 1, (500, 9, 3)).astype(np.float32)
    mean, cov = lb.moments(PCAState.empty(27).update(Y.reshape(500, -1)))
    cands = [lb.Candidate("ptm"), lb.Candidate("hsh3"), lb.Candidate("hsh2"),
             lb.Candidate("lightpca", lb.LightBasis("hsh", order=3), 1e-3), lb.Candidate("rbf")]
    folds = lb.inner_folds(L)
    alone = lb.validation_table(cands, mean, cov, Y, L, 3, 8, folds=folds)
    cluster = _InProcessCluster(workers)
    shared = validation_table(cands, mean, cov, Y, L, 3, 8, folds, cluster)
    assert cluster.tasks == tasks
    # hsh3 has no row
    assert [r["candidate"] for r in shared] == [r["candidate"] for r in alone]
    assert [r["candidate"] for r in alone] == [cands[i] for i in (0, 2, 3, 4)]
    for a, b in zip(shared, alone, strict=True):
        assert a["planes"] == b["planes"] and a["typical"] == b["typical"]
        np.testing.assert_array_equal(a["mse"], b["mse"])


@pytest.mark.parametrize("dtype, saturation", [("uint8", 250.0), ("uint8", 255.0), ("uint16", 60000.0),
                                               ("float32", 0.9)])
def test_observe_and_encode_see_the_display_values_of_any_store(tmp_path, dtype, saturation):
    """8/16-bit tiles stay integers (clipped, with a scale) through observe and encode; the
    statistics, sample and planes are those of the display values ``clip(raw / saturation, 0, 1)``."""
    from bench.pipeline import write_capture_store
    from catalog.store import open_staging
    from paintlight.quantize import quantize
    from paintlight.residual import PCAState
    from workflow.lightstages import LightProjection, display_values, encode_tile, read_display_tile
    from workflow.stages import decode_raw

    rng = np.random.default_rng(8)
    top = {"uint8": 255, "uint16": 65535, "float32": 1.0}[dtype]
    K, H, W = 12, 20, 24
    raw = (rng.random((H, W, K, 3)) * 1.05 * top).clip(0, top).astype(dtype)  # some above the clip level
    dirs = np.array([[np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)]
                     for a, b in zip(np.linspace(0.2, 1.1, K), np.linspace(0, 6, K), strict=True)])

    path = write_capture_store(tmp_path / "home", "c", height=H, width=W, lights=dirs, tile=16,
                               fill=lambda r0, r1, c0, c1: raw[r0:r1, c0:c1], dtype=dtype,
                               colorspace="linear", saturation=saturation)
    info = CaptureInfo.open(path)
    settings = Settings(model="hsh2")
    plan = make_plan(info, settings, tmp_path / "home")
    tile = plan.tiles[0]
    rows, cols = tile.slices
    want = decode_raw(raw[rows, cols].reshape(-1, K, 3), saturation, "linear", mask=False)[0]
    got = read_display_tile(info, tile)
    assert (got.samples.dtype.kind == "u") == (dtype != "float32")
    np.testing.assert_allclose(got.scale * got.samples.astype(np.float64), want, rtol=2e-7, atol=1e-7)
    np.testing.assert_array_equal(display_values(got.samples, info.saturation), want)
    assert got.n_clipped() == np.count_nonzero(raw[rows, cols] >= saturation)
    # the observe stage: statistics and sample of the display values
    total = _observed(info, settings, tmp_path)
    every = decode_raw(raw.reshape(-1, K, 3), saturation, "linear", mask=False)[0].reshape(H * W, -1)
    ref = PCAState.empty(K * 3).update(every.astype(np.float64))
    np.testing.assert_allclose(total.pca.shift + total.pca.s1 / total.pca.n, ref.shift + ref.s1 / ref.n,
                               rtol=1e-6)
    picked = total.sample.index
    np.testing.assert_array_equal(display_values(total.sample.arrays["samples"], info.saturation),
                                  every.reshape(-1, K, 3)[picked])
    # the encode stage: the planes of the display values
    fin = finalize_light(total, info, settings)
    with Catalog(tmp_path / "home") as cat:
        staging = cat.create_staging("c", shape=(H, W), model="hsh2",
                                     param_shapes={"planes": (fin.n_planes,)}, channels=3, n_lights=K,
                                     n_components=0, coeff_bits=8, tile=16,
                                     param_dtypes={"planes": np.dtype(np.uint8)})
    proj = LightProjection(encoder=fin.encoder, bits=8, scale=fin.scale, bias=fin.bias,
                           staging_url=str(staging))
    encode_tile(plan.job, proj, tile)

    planes = np.asarray(open_staging(str(staging))["params/planes"][rows, cols]).reshape(-1, fin.n_planes)
    expect = quantize(fin.encoder.encode(want), 8, fin.scale, fin.bias).q
    assert np.abs(planes.astype(int) - expect.astype(int)).max() <= 1  # float rounding at a level boundary
    assert np.mean(planes == expect) > 0.99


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
