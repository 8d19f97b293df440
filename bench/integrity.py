"""What chunk checksums cost, and how fast ``verify`` reads: ``integrity.json``.

Measurements on one synthetic capture (the paper's 43-light arc, 8-bit sRGB, tile 256):

- ``workflow run`` time with and without checksums (after one uncounted warm-up run). Both fit
  the same capture serially in this process, so that "without" applies to the capture store *and*
  the asset version: no crc32c codec, no chunk list, no content hash, no checked reads, as stores
  were written before. Runs alternate with/without, ``repeats`` times each, and the medians of
  wall time and of this process's CPU time are compared: the machine is shared, and CPU time is
  the steadier of the two when others load it.
- The same cost timed directly: each piece of work checksums add (crc32c of every chunk, the
  chunk lists, the content hash, the checks before reads), alone, as a fraction of the run.
- Store size with and without: the capture store and the published asset version, in bytes on
  disk (file sizes).
- ``verify`` throughput: :func:`catalog.integrity.verify_store` over the capture store and
  :func:`catalog.verify.verify_catalog` over the published versions, in MB of chunk files per
  second. The files were just written, so they are in the page cache: this is the cost of
  reading and checking them (crc32c), which a disk slower than that then bounds.

Usage: ``python -m bench.integrity -o bench-results [--quick]`` (also run by ``make bench``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from bench.pipeline import N_LIGHTS, arc_directions, painting_fill, reset_catalog, write_capture_store


@contextlib.contextmanager
def checksums(enabled: bool):
    """Within the block, stores are written (and read) with or without checksums."""
    from catalog import integrity

    saved = (integrity.with_checksum, integrity.build_manifest, integrity.content_hash)
    if not enabled:
        integrity.with_checksum = lambda compressors=None: list(compressors) if compressors else "auto"
        integrity.build_manifest = lambda root: None
        integrity.content_hash = lambda root: None
    try:
        yield
    finally:
        integrity.with_checksum, integrity.build_manifest, integrity.content_hash = saved


def tree_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def chunk_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file() and p.name != "zarr.json")


def _one_run(home: Path, settings) -> dict:
    from workflow.executors import SerialExecutor
    from workflow.pipeline import run_home

    reset_catalog(home)
    t0, c0 = time.perf_counter(), time.process_time()
    results = run_home(home, settings, SerialExecutor(), lambda stage, done, total: None)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    version = home / "assets" / results[0].id / "v1.zarr"
    return {
        "wall_seconds": wall,
        "cpu_seconds": cpu,
        "asset_bytes": tree_bytes(version),
        "asset_chunk_bytes": chunk_bytes(version),
    }


def _direct_costs(home: Path, capture_store: Path) -> dict:
    """Seconds of each piece of work checksums add to a run, timed alone on the run's own stores.

    The crc32c is paid once per chunk written (the capture at ingest, the version at publish)
    and once per chunk read (each capture tile is read once by the fit); the chunk lists, the
    content hash and the per-read size checks once per run. Steadier than the difference of two
    noisy run times.
    """
    from catalog import integrity
    from catalog.api import Catalog
    from workflow.capture import open_capture
    from workflow.tiles import tile_grid

    (version,) = (home / "assets").glob("*/v1.zarr")
    chunks = [
        p.read_bytes()
        for root in (capture_store, version)
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "zarr.json"
    ]
    out = {"chunk_mb": sum(len(c) for c in chunks) / 1e6}
    t0 = time.perf_counter()
    for data in chunks:
        integrity.crc32c(memoryview(data)[:-4])
    out["crc32c_seconds"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    integrity.build_manifest(capture_store)
    integrity.build_manifest(version)
    out["chunk_list_seconds"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    integrity.content_hash(version)
    out["content_hash_seconds"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cap = open_capture(capture_store)
    for t in tile_grid(cap.shape[0], cap.shape[1], cap.tile):
        cap.images.check(t.slices)
    with Catalog(home) as cat:
        cat.quick_check(cap.id, 1)
    out["read_checks_seconds"] = time.perf_counter() - t0
    out["total_seconds"] = sum(v for k, v in out.items() if k.endswith("_seconds"))
    return out


def run(
    out_dir, quick: bool = False, size: int | None = None, repeats: int | None = None, tile: int = 256
) -> dict:
    """Run the benchmark; write ``integrity.json`` into ``out_dir``; return the dict."""
    from catalog import integrity
    from catalog.verify import verify_catalog
    from workflow.plan import Settings

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n = size or (256 if quick else 768)
    repeats = repeats or (1 if quick else 3)
    tile = min(tile, n)
    lights = arc_directions()
    settings = Settings(model="paper", components=8)
    root = Path(tempfile.mkdtemp(prefix="paintlight-bench-integrity-"))
    report = {
        "size": n,
        "pixels": n * n,
        "lights": N_LIGHTS,
        "tile": tile,
        "model": settings.model,
        "components": settings.components,
        "repeats": repeats,
        "quick": quick,
        "cpus": os.cpu_count(),
    }
    try:
        homes = {}
        for on in (True, False):
            home = root / ("with" if on else "without")
            with checksums(on):
                store = write_capture_store(
                    home,
                    "synthetic",
                    height=n,
                    width=n,
                    lights=lights,
                    tile=tile,
                    fill=painting_fill(n, n, lights),
                    metadata={"medium": "oil"},
                    checksums=on,
                )
            homes[on] = (home, store)
        runs = {True: [], False: []}
        with checksums(False):
            _one_run(homes[False][0], settings)  # warm-up (imports, numba compilation): not counted
        load = [os.getloadavg()[0]]
        for _ in range(repeats):
            for on in (True, False):
                with checksums(on):
                    runs[on].append(_one_run(homes[on][0], settings))
        load.append(os.getloadavg()[0])
        t_on = statistics.median(r["wall_seconds"] for r in runs[True])
        t_off = statistics.median(r["wall_seconds"] for r in runs[False])
        c_on = statistics.median(r["cpu_seconds"] for r in runs[True])
        c_off = statistics.median(r["cpu_seconds"] for r in runs[False])
        direct = _direct_costs(*homes[True])
        direct["fraction_of_run"] = direct["total_seconds"] / t_off
        cap_on, cap_off = tree_bytes(homes[True][1]), tree_bytes(homes[False][1])
        asset_on, asset_off = runs[True][-1]["asset_bytes"], runs[False][-1]["asset_bytes"]
        report["workflow_run"] = {
            "seconds_with": [r["wall_seconds"] for r in runs[True]],
            "seconds_without": [r["wall_seconds"] for r in runs[False]],
            "median_with": t_on,
            "median_without": t_off,
            "overhead_fraction": t_on / t_off - 1.0,
            # this process's CPU time: what the checks cost, less disturbed by other users' load
            "cpu_seconds_with": [r["cpu_seconds"] for r in runs[True]],
            "cpu_seconds_without": [r["cpu_seconds"] for r in runs[False]],
            "cpu_overhead_fraction": c_on / c_off - 1.0,
            "target_fraction": 0.03,
            "load_average_before_after": load,
            "direct_cost": direct,
        }
        report["store_bytes"] = {
            "capture_with": cap_on,
            "capture_without": cap_off,
            "capture_overhead_fraction": cap_on / cap_off - 1.0,
            "asset_version_with": asset_on,
            "asset_version_without": asset_off,
            "asset_overhead_fraction": asset_on / asset_off - 1.0,
            "target_fraction": 0.02,
        }
        # verify throughput: the capture store (one big array) and the published asset version
        store = homes[True][1]
        rates = []
        for _ in range(max(3, repeats)):
            t0 = time.perf_counter()
            rep = integrity.verify_store(store)
            dt = time.perf_counter() - t0
            assert rep.ok and rep.checksummed, rep.problems
            rates.append(rep.bytes_read / 1e6 / dt)
        cat_rates = []
        for _ in range(max(3, repeats)):
            doc = verify_catalog(homes[True][0])
            assert doc["ok"], doc
            cat_rates.append(doc["summary"]["mb_per_s"])
        report["verify"] = {
            "capture_store_mb": rep.bytes_read / 1e6,
            "capture_store_chunks": rep.chunks,
            "capture_store_mb_per_s": rates,
            "capture_store_mb_per_s_median": statistics.median(rates),
            "catalog_mb": doc["summary"]["bytes"] / 1e6,
            "catalog_chunks": doc["summary"]["chunks"],
            "catalog_mb_per_s": cat_rates,
            "catalog_mb_per_s_median": statistics.median(cat_rates),
            "target_mb_per_s": 200,
            "page_cache": "warm (files just written)",
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)
    (out_dir / "integrity.json").write_text(json.dumps(report, indent=2))
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", default="bench-results")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--size", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=None)
    args = parser.parse_args(argv)
    rep = run(args.out, quick=args.quick, size=args.size, repeats=args.repeats)
    print(json.dumps({k: rep[k] for k in ("workflow_run", "store_bytes", "verify")}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
