"""Sphere calibration benchmark: accuracy, end-to-end relighting, and speed at 24 megapixels.

* **Accuracy.** ``paintlight.synth.make_sphere_capture`` (a glossy black sphere 150 px across and a
  matte white one, 36 dome lights, sensor noise 0.005) written as JPEG (quality 90), calibrated by
  ``workflow.calibrate.calibrate_capture``; the angle between every calibrated direction and the
  true one, per seed. Also the two-sphere near-light case: position error in mm.
* **End to end.** The paper's model fitted on the training lights and scored on the held-out
  lights (``paintlight.metrics.holdout_split``: every 6th from the 3rd), over the painting's pixels
  (the spheres' mask left out), once with the true lights and once with the calibrated ones: the
  held-out PSNR of both and their difference.
* **Speed.** 50 JPEG photographs of 6000 x 4000 (a painting upsampled from a synthetic panel, a
  sphere 400 px across composited at full resolution, grain over the frame): wall-clock and CPU
  seconds, once as it runs (the sphere is large enough to work at half size) and once decoding
  every photograph at full resolution (what a sphere under 300 px across costs), on this
  machine, with the load average at the start (machines are shared).

Usage: ``python -m bench.calibrate -o DIR [--quick]`` (writes ``DIR/calibrate.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def _angle_deg(a, b):
    a = np.asarray(a, float) / np.linalg.norm(a, axis=-1, keepdims=True)
    b = np.asarray(b, float) / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1, 1)))


def _write_jpeg_capture(cap, folder: Path, quality: int) -> list[str]:
    from workflow.cmd_synth import encode_images
    from workflow.imageio import write_image

    folder.mkdir(parents=True)
    pixels, _ = encode_images(cap.images, "jpeg")
    names = []
    for k in range(cap.n_lights):
        names.append(f"img{k:03d}.jpg")
        write_image(folder / names[-1], pixels[k], quality=quality)
    meta = f'width_mm = {cap.width_mm}\nlights = "{cap.light_kind}"\n'
    (folder / "capture.toml").write_text(meta)
    return names


def heldout_psnr(images, lights, keep, colorspace="srgb", model="paper") -> float:
    """Held-out PSNR (dB) of ``model`` fitted on the training lights, over the ``keep`` pixels.

    ``images`` ``(K, H, W, C)`` linear in [0, 1] (1 = clipped), ``lights`` ``(K, 3)`` unit
    directions, ``keep`` ``(H, W)`` bool.
    """
    from paintlight.geometry import rig_kind
    from paintlight.metrics import holdout_split, psnr
    from paintlight.models import get_model

    stack = np.ascontiguousarray(np.moveaxis(images[:, keep], 0, 1))  # (P, K, C)
    sat = stack >= 1.0
    L = (lights / np.linalg.norm(lights, axis=1, keepdims=True)).astype(np.float32)
    train, test = holdout_split(len(L))
    m = get_model(model, rig=rig_kind(L))
    fit = m.fit(
        np.ascontiguousarray(stack[:, train]), L[train], saturated=np.ascontiguousarray(sat[:, train])
    )
    pred = m.evaluate(fit.params, L[test])
    return float(psnr(pred, stack[:, test], colorspace))


def accuracy(seeds, tmp: Path, quality: int = 90) -> dict:
    from paintlight import synth
    from workflow.calibrate import calibrate_capture, check_calibration
    from workflow.imageio import read_image

    rows = []
    for seed in seeds:
        cap = synth.make_sphere_capture(480, 360, seed=seed, n_lights=36, noise=0.005)
        folder = tmp / f"acc{seed}"
        names = _write_jpeg_capture(cap, folder, quality)
        t0 = time.perf_counter()
        cal = calibrate_capture(folder)
        seconds = time.perf_counter() - t0
        check_calibration(cal)
        err = _angle_deg(cal.lights(), cap.lights)
        # the images as the files hold them (JPEG), linear, for both fits
        from paintlight.color import decode

        obs = np.stack([decode(read_image(folder / n)[0] / np.float32(255), "srgb") for n in names])
        keep = ~cap.truth["sphere_mask"]
        p_true = heldout_psnr(obs, cap.lights, keep)
        p_cal = heldout_psnr(obs, cal.lights(), keep)
        x, y, r = cap.truth["spheres"][0]
        c = cal.spheres[0]
        rows.append(
            {
                "seed": seed,
                "median_error_deg": float(np.median(err)),
                "max_error_deg": float(np.max(err)),
                "centre_error_px": float(np.hypot(c.x - x, c.y - y)),
                "radius_error_px": float(c.r - r),
                "heldout_psnr_true_lights_db": p_true,
                "heldout_psnr_calibrated_db": p_cal,
                "psnr_difference_db": p_true - p_cal,
                "calibrate_seconds": seconds,
            }
        )
        shutil.rmtree(folder)
    near = synth.make_sphere_capture(480, 360, seed=11, n_lights=36, light_kind="positions", noise=0.005)
    folder = tmp / "near"
    _write_jpeg_capture(near, folder, quality)
    cal = calibrate_capture(folder)
    check_calibration(cal)
    dist = np.linalg.norm(cal.lights() - near.lights, axis=1)
    shutil.rmtree(folder)
    all_med = [r["median_error_deg"] for r in rows]
    return {
        "setup": "480 x 360, sphere 150 px across, 36 dome lights, noise 0.005, JPEG quality "
        f"{quality}; paper model, held-out every 6th light",
        "per_seed": rows,
        "median_error_deg_worst_seed": float(max(all_med)),
        "max_error_deg": float(max(r["max_error_deg"] for r in rows)),
        "max_abs_psnr_difference_db": float(max(abs(r["psnr_difference_db"]) for r in rows)),
        "near_lights": {
            "setup": "two glossy spheres 150 px across, 36 lights on a 900 mm dome",
            "median_position_error_mm": float(np.median(dist)),
            "max_position_error_mm": float(np.max(dist)),
            "max_rays_miss_mm": float(max(p.miss_mm for p in cal.used)),
        },
    }


def _big_capture(folder: Path, n: int, W: int, H: int, diameter: float) -> np.ndarray:
    """``n`` JPEGs of ``W x H``: an upsampled synthetic panel with a sphere composited sharp."""
    from paintlight import synth
    from paintlight.color import decode, encode
    from workflow.imageio import write_image

    folder.mkdir(parents=True)
    f = 10
    # no gold leaf: its dark patches would sit behind the sphere (a real one stands on a contrasting
    # ground beside the painting)
    base = synth.make_dome(W // f, H // f, seed=0, n_lights=n, noise=0.0, metallic=0.0)
    r = diameter / 2
    circle = (1.3 * r + 40.3, 1.3 * r + 30.7, r)
    shading, cover, (r0, c0) = synth.render_sphere(
        base.lights, "directions", circle, (H, W), kd=0.015, ks=4.0, shininess=600.0, supersample=2
    )
    h, w = cover.shape
    rng = np.random.default_rng(0)
    for k in range(n):
        small = np.clip(np.rint(encode(base.images[k], "srgb") * 255), 0, 255).astype(np.uint8)
        img = np.repeat(np.repeat(small, f, axis=0), f, axis=1)
        win = decode(img[r0 : r0 + h, c0 : c0 + w] / np.float32(255), "srgb")
        win = win * (1 - cover)[..., None] + (cover * shading[k])[..., None]
        win = win + rng.normal(0, 0.005, win.shape).astype(np.float32)
        img[r0 : r0 + h, c0 : c0 + w] = np.clip(np.rint(encode(np.clip(win, 0, 1), "srgb") * 255), 0, 255)
        # grain over the whole frame: an upsampled picture alone compresses (and decodes) far
        # faster than a photograph; with it the files are about a photograph's size
        img = np.clip(img + rng.integers(-3, 4, img.shape, dtype=np.int16), 0, 255).astype(np.uint8)
        write_image(folder / f"img{k:03d}.jpg", img, quality=90)
    return base.lights


def speed(tmp: Path, n: int, W: int, H: int, diameter: float) -> dict:
    from workflow.calibrate import calibrate_capture, check_calibration

    folder = tmp / "big"
    t0 = time.perf_counter()
    lights = _big_capture(folder, n, W, H, diameter)
    make_s = time.perf_counter() - t0
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    w0, c0 = time.perf_counter(), time.process_time()
    cal = calibrate_capture(folder)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    check_calibration(cal)
    err = _angle_deg(cal.lights(), lights)
    # the same files decoded at full resolution, as for a sphere under 300 px across
    import workflow.calibrate as wc

    saved = wc.WORK_RADIUS
    wc.WORK_RADIUS = 10**9
    try:
        w1, c1 = time.perf_counter(), time.process_time()
        calibrate_capture(folder)
        full_wall, full_cpu = time.perf_counter() - w1, time.process_time() - c1
    finally:
        wc.WORK_RADIUS = saved
    size = sum(p.stat().st_size for p in folder.iterdir())
    shutil.rmtree(folder)
    return {
        "photographs": n,
        "size": [W, H],
        "megapixels": W * H / 1e6,
        "sphere_diameter_px": diameter,
        "jpeg_megabytes_total": size / 1e6,
        "calibrate_wall_s": wall,
        "calibrate_cpu_s": cpu,
        "seconds_per_photograph": wall / n,
        "target_wall_s": 30.0,
        "load_average_at_start": load,
        "cpus": os.cpu_count(),
        "median_error_deg": float(np.median(err)),
        "max_error_deg": float(np.max(err)),
        "full_resolution_decode_wall_s": full_wall,
        "full_resolution_decode_cpu_s": full_cpu,
        "making_the_files_s": make_s,
    }


def run(out: Path, quick: bool = False) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="bench-calibrate-") as d:
        tmp = Path(d)
        result = {
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "quick": quick,
            "accuracy": accuracy([0, 1] if quick else [0, 1, 2, 3, 4], tmp),
            "speed": speed(tmp, 10, 3000, 2000, 200.0) if quick else speed(tmp, 50, 6000, 4000, 400.0),
        }
    (out / "calibrate.json").write_text(json.dumps(result, indent=2, default=float))
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", default="bench-results", help="output folder")
    parser.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    args = parser.parse_args(argv)
    r = run(Path(args.out), quick=args.quick)
    s, a = r["speed"], r["accuracy"]
    print(
        f"calibrate: {s['photographs']} x {s['megapixels']:.0f} MP in {s['calibrate_wall_s']:.1f} s wall; "
        f"direction error median <= {a['median_error_deg_worst_seed']:.3f} deg, "
        f"max {a['max_error_deg']:.3f}; "
        f"held-out PSNR within {a['max_abs_psnr_difference_db']:.3f} dB of the true lights"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
