"""Pipeline benchmark: wall time with 1 and 2 workers, peak memory per worker, pixels/s vs the kernel.

A synthetic capture (43 lights on the paper's arc, sRGB 8-bit, rendered from the paper model with
smooth, known parameter fields) is written straight into a capture zarr store tile by tile
(bounded memory: no 4096^2 x 43 stack is ever held), then fitted by the real pipeline
(``workflow.pipeline.run_home``) on a ``distributed.LocalCluster`` of 1 and of 2 workers. A
sampler thread in every worker records its process's RSS (``/proc/self/statm``) every 50 ms.
The kernel's own rate is measured in the same run on one tile of the same capture, in this process,
single-threaded (``NUMBA_NUM_THREADS`` is honoured only at import, so it is timed in a subprocess
with one thread).

Usage: ``python -m bench.pipeline -o DIR [--quick]`` (``make bench`` runs it through ``bench.run``).
Writes ``DIR/pipeline.json`` and ``DIR/pipeline.png``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

N_LIGHTS = 43


# ------------------------------------------------------------------------------------------ data


def write_capture_store(
    home,
    capture_id: str,
    *,
    height: int,
    width: int,
    lights,
    tile: int,
    fill,
    light_kind: str = "directions",
    channels: int = 3,
    dtype: str = "uint8",
    colorspace: str = "srgb",
    saturation: float | None = None,
    width_mm: float | None = None,
    height_mm: float | None = None,
    camera_mm=None,
    metadata: dict | None = None,
    revision: str | None = None,
    checksums: bool = True,
) -> Path:
    """Write ``home/captures/<id>.zarr`` as ``workflow ingest`` does (docs/architecture.md), directly.

    ``fill(r0, r1, c0, c1) -> (h, w, K, C)`` gives the raw pixels of one tile, so any size is
    written with one tile in memory. The revision is a hash of ``revision`` (default: the id and
    the sizes), standing in for the input-file hashes. ``checksums=False`` writes a store as
    before checksums existed (no crc32c codec, no chunk list): what ``bench/integrity.py`` compares.
    """
    import zarr

    from catalog import integrity
    from workflow.capture import STORE_SCHEMA_VERSION, capture_store_path

    lights = np.asarray(lights, dtype=np.float64)
    K = lights.shape[0]
    dest = capture_store_path(home, capture_id)
    if dest.exists():
        shutil.rmtree(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    sat = float(saturation if saturation is not None else {"uint8": 255, "uint16": 65535}.get(dtype, 1.0))
    rev = hashlib.sha256(str(revision or (capture_id, height, width, K, tile)).encode()).hexdigest()
    attrs = {
        "schema_version": STORE_SCHEMA_VERSION, "id": capture_id, "revision": rev,
        "inputs": {f"{capture_id}_{k:03d}.png": rev for k in range(K)},
        "image_files": [f"{capture_id}_{k:03d}.png" for k in range(K)],
        "light_kind": light_kind, "lights": lights.tolist(), "width_mm": width_mm, "height_mm": height_mm,
        "camera_mm": None if camera_mm is None else [float(c) for c in camera_mm], "colorspace": colorspace,
        "saturation": sat, "dtype": dtype, "height": int(height), "width": int(width),
        "channels": int(channels), "tile": int(tile), "metadata": dict(metadata or {}), "complete": False,
    }
    group = zarr.create_group(store=str(dest), attributes=attrs)
    images = group.create_array(
        "images", shape=(height, width, K, channels), dtype=dtype,
        chunks=(min(tile, height), min(tile, width), K, channels), fill_value=0,
        compressors=integrity.with_checksum() if checksums else "auto",
    )
    for r0 in range(0, height, tile):
        for c0 in range(0, width, tile):
            r1, c1 = min(r0 + tile, height), min(c0 + tile, width)
            images[r0:r1, c0:c1] = fill(r0, r1, c0, c1)
    if checksums:
        group.attrs[integrity.INTEGRITY_ATTR] = integrity.build_manifest(dest)
    group.attrs["complete"] = True
    return dest


def store_from_synth(home, cap, tile: int, capture_id: str | None = None) -> Path:
    """A ``paintlight.synth.SynthCapture`` as an ingested 8-bit sRGB capture store."""
    from paintlight.color import encode, to_uint8

    raw = to_uint8(encode(cap.images, "srgb"))  # (K, H, W, 3), what its PNG files hold
    raw = np.ascontiguousarray(np.moveaxis(raw, 0, 2))  # (H, W, K, 3)
    H, W = raw.shape[:2]
    return write_capture_store(
        home, capture_id or cap.id, height=H, width=W, lights=cap.lights, tile=tile,
        fill=lambda r0, r1, c0, c1: raw[r0:r1, c0:c1], light_kind=cap.light_kind,
        width_mm=cap.width_mm, height_mm=cap.height_mm, camera_mm=cap.camera_mm, metadata=cap.metadata,
        revision=("synth", cap.id, H, W, float(raw.mean())),
    )


def arc_directions(n: int = N_LIGHTS, step_deg: float = 2.5) -> np.ndarray:
    """The paper's rig as distant lights: ``n`` directions in the x-z plane, ``step_deg`` apart."""
    a = np.deg2rad((np.arange(n) - (n - 1) / 2) * step_deg)
    return np.stack([np.sin(a), np.zeros(n), np.cos(a)], axis=1)


def painting_params(r0: int, r1: int, c0: int, c1: int, H: int, W: int, shift: float = 0.0) -> dict:
    """Smooth, known paper-model parameters of pixels ``[r0:r1, c0:c1]`` of an ``H x W`` painting.

    Fields are functions of the global pixel position only (plus ``shift`` along x), so any tiling
    gives the same pixels.
    """
    y = (np.arange(r0, r1, dtype=np.float64)[:, None] + 0.5) / H
    x = (np.arange(c0, c1, dtype=np.float64)[None, :] + 0.5) / W + shift
    y, x = np.broadcast_arrays(y, x)
    kd = np.stack([0.35 + 0.25 * np.sin(7 * x + 3 * y), 0.30 + 0.2 * np.cos(5 * y - 2 * x),
                   0.25 + 0.15 * np.sin(11 * x * y + 1.0)], axis=-1)
    ks = np.repeat((0.15 + 0.1 * np.sin(4 * x - 6 * y))[..., None], 3, axis=-1)
    xi = 0.35 * np.sin(40 * x + 9 * np.sin(13 * y))  # orientation in the arc plane (radians)
    normal = np.stack([np.sin(xi), np.zeros_like(xi), np.cos(xi)], axis=-1)
    shin = 30.0 + 60.0 * (0.5 + 0.5 * np.cos(3 * x + 5 * y))
    P = x.size
    return {
        "kd": kd.reshape(P, 3).astype(np.float32), "ks": ks.reshape(P, 3).astype(np.float32),
        "normal": normal.reshape(P, 3).astype(np.float32), "shininess": shin.reshape(P).astype(np.float32),
        "lobe": np.ones(P, np.uint8),
    }


def painting_fill(H: int, W: int, lights: np.ndarray, noise: float = 0.004, seed: int = 0,
                  variants: int | None = None):
    """``fill`` for :func:`write_capture_store`: render the paper model, add noise, 8-bit sRGB.

    With ``variants=V`` only V distinct tiles are rendered (each tile of the image is one of them,
    chosen by its position): the fitting cost is the same, and a 4096^2 capture is written in a
    minute instead of rendering 700 million samples.
    """
    from paintlight.color import encode, to_uint8
    from paintlight.models import get_model

    model = get_model("paper")
    L = np.asarray(lights, dtype=np.float32)
    cache: dict = {}

    def render(r0, r1, c0, c1, shift, rng_key):
        img = model.evaluate(painting_params(r0, r1, c0, c1, H, W, shift), L)  # (P, K, 3)
        rng = np.random.default_rng([seed, *rng_key])
        img = img + rng.normal(0.0, noise, img.shape).astype(np.float32)
        return to_uint8(encode(np.clip(img, 0, 1), "srgb")).reshape(r1 - r0, c1 - c0, L.shape[0], 3)

    def fill(r0, r1, c0, c1):
        if variants is None:
            return render(r0, r1, c0, c1, 0.0, (r0, c0))
        v = (r0 * 7919 + c0 * 104729) % variants
        key = (r1 - r0, c1 - c0, v)
        if key not in cache:
            cache[key] = render(0, r1 - r0, 0, c1 - c0, 0.37 * v, key)
        return cache[key]

    return fill


# ------------------------------------------------------------------------------------------ memory


def _rss_sampler_start(dask_worker=None, interval: float = 0.05) -> bool:
    """Run inside a worker (``client.run``): start a daemon thread that tracks this process's peak RSS."""
    import threading

    w = dask_worker
    if getattr(w, "_pl_rss", None) is not None:
        w._pl_rss["peak"] = 0
        return True
    page = os.sysconf("SC_PAGE_SIZE")
    state = {"peak": 0, "stop": False}

    def loop():
        while not state["stop"]:
            with open("/proc/self/statm") as f:
                rss = int(f.read().split()[1]) * page
            state["peak"] = max(state["peak"], rss)
            time.sleep(interval)

    threading.Thread(target=loop, daemon=True, name="pl-rss").start()
    w._pl_rss = state
    return True


def _rss_sampler_peak(dask_worker=None) -> int:
    return int(dask_worker._pl_rss["peak"])


# ------------------------------------------------------------------------------------------ runs


def _kernel_rate(store: Path, tile: int, model: str) -> dict:
    """Pixels/s of ``model.fit`` alone on one tile of the capture, one thread, in a fresh process."""
    code = f"""
import json, time, sys
from workflow.plan import CaptureInfo
from workflow.stages import get_model, read_tile, tile_geometry
from workflow.tiles import tile_grid
cap = CaptureInfo.open({str(store)!r})
t = tile_grid(cap.height, cap.width, {tile})[0]
stack, sat = read_tile(cap, t)
L, V = tile_geometry(cap, t)
m = get_model({model!r}, cap)
m.fit(stack[:64], L if L.ndim == 2 else L[:64], V=V, saturated=sat[:64])  # warm up (numba compile)
t0 = time.perf_counter(); m.fit(stack, L, V=V, saturated=sat); dt = time.perf_counter() - t0
print(json.dumps({{"pixels": int(stack.shape[0]), "seconds": dt, "pixels_per_s": stack.shape[0] / dt}}))
"""
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
               MKL_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def reset_catalog(home: Path) -> None:
    """Remove the catalog, its assets and the work area from ``home``; the capture stores stay."""
    for sub in ("assets", "work", "catalog.sqlite", "catalog.sqlite-wal", "catalog.sqlite-shm"):
        p = home / sub
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def _pipeline_run(home: Path, n_workers: int, settings) -> dict:
    from distributed import Client, LocalCluster

    from workflow.executors import DaskExecutor
    from workflow.pipeline import run_home

    # a fresh catalog and work area each time (the capture store is shared)
    reset_catalog(home)
    cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                           env={"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"})
    client = Client(cluster)
    try:
        client.run(_rss_sampler_start)
        base = {k: v for k, v in client.run(_rss_sampler_peak).items()}
        stages: dict = {}

        def progress(stage, done, total):
            now = time.perf_counter()
            stages.setdefault(stage.split(": ")[-1], [now, now])[1] = now

        load_before = os.getloadavg()[0]
        t0 = time.perf_counter()
        results = run_home(home, settings, DaskExecutor(client), progress)
        wall = time.perf_counter() - t0
        load_after = os.getloadavg()[0]
        peaks = client.run(_rss_sampler_peak)
    finally:
        client.close()
        cluster.close()
    r = results[0]
    return {
        "workers": n_workers,
        "wall_seconds": wall,
        "pipeline_seconds": r.seconds,
        "pixels": r.pixels,
        "pixels_per_s": r.pixels / wall,
        "kernel_seconds_sum": r.kernel_seconds,
        "tile_seconds_sum": r.tile_seconds,
        "stage_seconds": {k: b - a for k, (a, b) in stages.items()},
        "fit_rms": r.fit_rms,
        "components": r.components,
        "bytes_per_pixel": r.bytes_per_pixel,
        "worker_peak_rss_mb": sorted(v / 2**20 for v in peaks.values()),
        "worker_idle_rss_mb": sorted(v / 2**20 for v in base.values()),
        # the machine is shared: the 1-minute load average says how much of it the run had
        "load_average_before_after": [load_before, load_after],
    }


def run(out_dir, quick: bool = False, sizes=None, tile: int = 256, keep: bool = False) -> dict:
    """Run the benchmark; write ``pipeline.json`` and ``pipeline.png`` into ``out_dir``; return the dict."""
    from workflow.plan import Settings

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sizes = sizes or ([256, 512] if quick else [2048, 4096])
    if quick:
        tile = min(tile, 128)
    lights = arc_directions()
    settings = Settings(model="paper", components=8)
    report = {"lights": N_LIGHTS, "tile": tile, "model": settings.model, "components": settings.components,
              "quick": quick, "cpus": os.cpu_count(), "runs": []}
    root = Path(tempfile.mkdtemp(prefix="paintlight-bench-"))
    try:
        for n in sizes:
            home = root / f"home-{n}"
            t0 = time.perf_counter()
            store = write_capture_store(home, f"synthetic{n}", height=n, width=n, lights=lights, tile=tile,
                                        fill=painting_fill(n, n, lights, variants=None if n <= 512 else 8),
                                        metadata={"medium": "oil"})
            gen = time.perf_counter() - t0
            kernel = _kernel_rate(store, tile, settings.model)
            entry = {"size": n, "pixels": n * n, "generate_seconds": gen, "kernel": kernel}
            for w in (1, 2):
                entry[f"workers_{w}"] = _pipeline_run(home, w, settings)
            w1, w2 = entry["workers_1"], entry["workers_2"]
            entry["speedup_2_vs_1"] = w1["wall_seconds"] / w2["wall_seconds"]
            # per worker: the 1-worker pipeline against the 1-thread kernel
            entry["pipeline_vs_kernel_1_worker"] = w1["pixels_per_s"] / kernel["pixels_per_s"]
            entry["pipeline_vs_kernel_2_workers"] = w2["pixels_per_s"] / (2 * kernel["pixels_per_s"])
            report["runs"].append(entry)
            (out_dir / "pipeline.json").write_text(json.dumps(report, indent=2))
            if not keep:
                shutil.rmtree(home, ignore_errors=True)
    finally:
        if not keep:
            shutil.rmtree(root, ignore_errors=True)
    big = report["runs"][-1]
    # projection: end-to-end rate per worker (1-worker run), scaled by cores, for 100 MP x 50 lights
    per_worker = big["workers_1"]["pixels_per_s"] * N_LIGHTS / 50
    report["projection_100mp_50_lights"] = {
        "assumes": "rate per worker of the largest 1-worker run, cost proportional to lights, "
                   "linear in cores",
        "seconds_2_cores": 1e8 / (per_worker * min(2, big["speedup_2_vs_1"])),
        "seconds_64_cores": 1e8 / (per_worker * 64 * min(1.0, big["speedup_2_vs_1"] / 2)),
    }
    (out_dir / "pipeline.json").write_text(json.dumps(report, indent=2))
    _chart(report, out_dir / "pipeline.png")
    return report


def _chart(report: dict, path: Path) -> None:
    from bench.charts import save_figure, two_panels

    runs = report["runs"]
    labels = [f"{r['size']}$^2$" for r in runs]
    fig, (a, b) = two_panels((10, 4))
    x = np.arange(len(runs))
    a.bar(x - 0.25, [r["kernel"]["pixels_per_s"] for r in runs], 0.25, label="kernel, 1 thread")
    a.bar(x, [r["workers_1"]["pixels_per_s"] for r in runs], 0.25, label="pipeline, 1 worker")
    a.bar(x + 0.25, [r["workers_2"]["pixels_per_s"] for r in runs], 0.25, label="pipeline, 2 workers")
    a.set_xticks(x, labels)
    a.set_ylabel("pixels / s (end to end)")
    a.set_title(f"{report['lights']} lights, tile {report['tile']}")
    a.legend(fontsize=8)
    for w, m in ((1, "o"), (2, "s")):
        b.plot(labels, [max(r[f"workers_{w}"]["worker_peak_rss_mb"]) for r in runs], marker=m,
               label=f"{w} worker(s): max peak RSS")
    b.axhline(1536, color="grey", ls="--", lw=1, label="1.5 GB target")
    b.set_ylabel("MB per worker process")
    b.set_ylim(bottom=0)
    b.set_title("peak memory per worker vs image size")
    b.legend(fontsize=8)
    save_figure(fig, path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", default="bench-results")
    parser.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    parser.add_argument("--sizes", type=int, nargs="*", help="square image sizes (default 2048 4096)")
    parser.add_argument("--tile", type=int, default=256)
    args = parser.parse_args(argv)
    report = run(args.out, quick=args.quick, sizes=args.sizes, tile=args.tile)
    for r in report["runs"]:
        print(f"{r['size']}^2: kernel {r['kernel']['pixels_per_s']:.0f} px/s; pipeline 1 worker "
              f"{r['workers_1']['pixels_per_s']:.0f} px/s "
              f"({r['pipeline_vs_kernel_1_worker']:.0%} of kernel), "
              f"2 workers {r['workers_2']['pixels_per_s']:.0f} px/s (x{r['speedup_2_vs_1']:.2f}); peak RSS "
              f"{max(r['workers_2']['worker_peak_rss_mb']):.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
