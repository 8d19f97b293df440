"""The light-basis family's choose stage as the pipeline runs it: prepared early, validated in groups.

``workflow run`` works out the candidates and folds (``prepare_light``) while the tiles are
observed, and validates the candidates in groups on its executor (``validate_candidates``); the
table, and so the asset, must be exactly what one ``validation_table`` call over all candidates
gives, whatever the grouping and whichever executor ran it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bench.pipeline import store_from_synth
from catalog.api import Catalog
from paintlight import lightbasis as lb
from paintlight.synth import dome_directions, make_dome
from workflow.executors import DaskExecutor, SerialExecutor
from workflow.lightstages import (
    ValidationJob,
    local_validation,
    merge_validation,
    prepare_light,
    validate_candidates,
)
from workflow.pipeline import _validation_on, run_home
from workflow.plan import CaptureInfo, Settings
from workflow.progress import NullProgress
from workflow.tiles import TreeAccumulator


def _statistics(n_pixels=600, K=30, seed=2):
    rng = np.random.default_rng(seed)
    L = dome_directions(K)
    N = rng.normal(size=(n_pixels, 3)) * [0.3, 0.3, 0] + [0, 0, 1]
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    alb = rng.uniform(0.2, 0.8, size=(n_pixels, 1, 3))
    Y = (alb * np.clip(N @ L.T, 0, None)[..., None]) ** (1 / 2.2)
    Y = np.clip(Y + rng.normal(0, 0.004, Y.shape), 0, 1).astype(np.float32)
    X = Y.reshape(n_pixels, -1).astype(np.float64)
    return L, Y, X.mean(axis=0), np.cov(X, rowvar=False, bias=True)


def _same_rows(a, b):
    assert [r["candidate"] for r in a] == [r["candidate"] for r in b]
    for ra, rb in zip(a, b, strict=True):
        assert ra["planes"] == rb["planes"]
        np.testing.assert_array_equal(ra["mse"], rb["mse"])


def test_candidates_validated_in_groups_give_the_one_table():
    L, Y, mean, cov = _statistics()
    cands = lb.candidates(L) + [lb.Candidate(f) for f in lb.CLASSIC + ("rbf",)]
    whole = lb.validation_table(cands, mean, cov, Y, L, 3, 12)
    # hsh8 needs 64 functions for 30 lights: left out by the candidates, so every row is a real one
    assert 10 < len(whole) <= len(cands)
    vjob = ValidationJob(mean=mean, cov=cov, sample=Y, L=L, channels=3, max_planes=12,
                         folds=tuple(lb.inner_folds(L)))
    indexed = list(enumerate(cands))
    for n in (1, 3, 5):
        acc = TreeAccumulator(merge_validation)
        for g in range(n):
            acc.push(validate_candidates(vjob, tuple(indexed[g::n])))
        rows = [row for _, row in sorted(acc.result(), key=lambda ir: ir[0])]
        _same_rows(rows, whole)
    _same_rows(local_validation(vjob, cands), whole)
    # through an executor, as the pipeline calls it
    _same_rows(_validation_on(SerialExecutor(), "x: validate")(vjob, cands), whole)


def test_a_candidate_that_cannot_be_built_is_left_out_of_its_group():
    L, Y, mean, cov = _statistics(K=12)
    cands = [lb.Candidate("hsh3"), lb.Candidate("ptm"), lb.Candidate("hsh2")]
    vjob = ValidationJob(mean=mean, cov=cov, sample=Y, L=L, channels=3, max_planes=16,
                         folds=tuple(lb.inner_folds(L)))
    # hsh3 has 9 functions: fitted on 8 held-in lights it cannot be built, ptm (6) and hsh2 (4) can
    few = ((np.arange(8), np.arange(8, 12)),)
    out = validate_candidates(replace(vjob, folds=few), tuple(enumerate(cands)))
    assert [i for i, _ in out] == [1, 2]
    assert len(validate_candidates(vjob, tuple(enumerate(cands)))) == 3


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
