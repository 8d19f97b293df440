"""Shared builders for the catalog tests (no tests here): small assets with known values, and the
worker functions the concurrency and crash tests run in separate processes.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from paintlight.asset import Asset, QuantizedPlanes

REPO = Path(__file__).resolve().parents[1]


def unit_normals(rng, H, W) -> np.ndarray:
    n = rng.normal(size=(H, W, 3))
    n[..., 2] = np.abs(n[..., 2]) + 1.5  # facing the camera, like a painting
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def arc_dirs(K: int) -> np.ndarray:
    """K unit directions on an arc in the x-z plane, -60..60 degrees from the view axis."""
    t = np.deg2rad(np.linspace(-60, 60, K))
    return np.column_stack([np.sin(t), np.zeros(K), np.cos(t)]).astype(np.float32)


def make_asset(H=6, W=9, K=5, C=3, M=2, seed=0, model="paper", bits=8, metadata=None) -> Asset:
    """A paper-family asset with random but known maps, M residual components quantised to ``bits``."""
    rng = np.random.default_rng(seed)
    params = {
        "kd": rng.uniform(0.05, 0.9, (H, W, C)).astype(np.float32),
        "ks": (rng.uniform(0, 0.5, (H, W, C)) if model != "diffuse" else np.zeros((H, W, C))).astype(
            np.float32
        ),
        "normal": unit_normals(rng, H, W),
        "shininess": rng.uniform(5, 200, (H, W)).astype(np.float32),
        "lobe": (rng.random((H, W)) < 0.5).astype(np.uint8)
        if model != "diffuse"
        else np.zeros((H, W), np.uint8),
    }
    coeffs = None
    basis = None
    if M:
        dtype = np.uint8 if bits == 8 else np.uint16
        top = np.iinfo(dtype).max
        coeffs = QuantizedPlanes(
            q=rng.integers(0, top + 1, (H, W, M)).astype(dtype),
            scale=rng.uniform(0.001, 0.01, M).astype(np.float32),
            bias=rng.uniform(-0.5, 0.0, M).astype(np.float32),
        )
        basis = rng.normal(0, 0.1, (M, K, C)).astype(np.float32)
    return Asset(
        model=model,
        params=params,
        light_dirs=arc_dirs(K),
        light_kind="directions",
        rig="arc",
        width_mm=90.0,
        height_mm=60.0,
        colorspace="srgb",
        residual_mean=rng.normal(0, 0.01, (K, C)).astype(np.float32),
        residual_basis=basis,
        coeffs=coeffs,
        metadata=dict(metadata or {"title": "Test", "artist": "Nobody", "year": 1650, "medium": "oil"}),
    )


def record(seed=0, fit_rms=3.0, **extra) -> dict:
    rec = {
        "settings": {"model": "paper", "components": 2, "seed": seed},
        "capture_revision": f"rev{seed}",
        "metrics": {
            "fit_rms": fit_rms,
            "fit_seconds": 1.5,
            "heldout_rms": fit_rms + 1.0,
            "heldout_psnr": 35.0,
        },
        "provenance": {"inputs": {"img01.png": f"{seed:064x}"}},
    }
    rec.update(extra)
    return rec


# ------------------------------------------------------------------ process workers


def _writer(home: str, ident: int, rounds: int, out: str) -> None:
    """Publish ``rounds`` versions of 'shared' and of 'own-<ident>'; report what came back."""
    from catalog.api import Catalog

    got = {"shared": [], f"own-{ident}": []}
    cat = Catalog(home)
    for r in range(rounds):
        for asset_id in ("shared", f"own-{ident}"):
            seed = ident * 1000 + r
            v = cat.write_asset(
                asset_id, make_asset(H=8, W=8, K=4, M=1, seed=seed), record(seed=seed, fit_rms=float(seed))
            )
            got[asset_id].append([v, seed])
    cat.close()
    Path(out).write_text(json.dumps(got))


def _reader(home: str, stop: str, out: str) -> None:
    """Query and load while writers publish, until ``stop`` exists; count what was read."""
    from catalog.api import Catalog

    n = loads = 0
    deadline = time.time() + 120
    while not Path(stop).exists() and time.time() < deadline:
        cat = Catalog(home)
        for rec in cat.list():
            asset = cat.load_asset(rec.id, rec.version)  # uuid-checked: the registered data
            seed = int(rec.settings["seed"])
            expect = make_asset(H=8, W=8, K=4, M=1, seed=seed).params["lobe"]
            if not np.array_equal(asset.params["lobe"], expect):
                raise AssertionError(f"{rec.id} v{rec.version} holds another version's data")
            loads += 1
        cat.query([("fit_rms", ">=", "0"), ("medium", "=", "oil")], all_versions=True)
        cat.close()
        n += 1
    Path(out).write_text(json.dumps({"iterations": n, "loads": loads}))


def _open_at_once(home: str, ready: str, go: str) -> None:
    """Say we are ready, wait for ``go``, then open (and so create) the catalog with the others.

    ``go`` holds a start time a little in the future; every process spins until then, so the
    opens start within microseconds of each other rather than a polling interval apart.
    """
    from catalog.api import Catalog

    Path(ready).touch()
    while not Path(go).exists():
        time.sleep(0.001)
    start = float(Path(go).read_text() or 0)
    while time.time() < start:
        pass
    Catalog(home).close()


def _crash_publish(home: str, seed: int) -> None:
    """Publish, but die (as kill -9 would) after the rename into place and before the COMMIT."""
    from catalog.api import Catalog

    cat = Catalog(home)

    def die(*_args):
        sys.stdout.flush()
        os._exit(3)

    cat._before_commit = die
    cat.write_asset("oil", make_asset(seed=seed), record(seed=seed))


if __name__ == "__main__":
    kind = sys.argv[1]
    if kind == "writer":
        _writer(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5])
    elif kind == "reader":
        _reader(sys.argv[2], sys.argv[3], sys.argv[4])
    elif kind == "open":
        _open_at_once(sys.argv[2], sys.argv[3], sys.argv[4])
    elif kind == "crash":
        _crash_publish(sys.argv[2], int(sys.argv[3]))
