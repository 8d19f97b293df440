"""``workflow synth DIR``: write the sample collection (oil, watercolour, dome) and its ground truth.

Each capture becomes ``DIR/<id>/`` with its images, ``<id>.lp`` (directions, or positions in mm as
``capture.toml`` says) and ``capture.toml``. The ground truth goes to ``DIR.truth/<id>.npz``
(outside the collection, so ``workflow ingest DIR`` sees only captures).
"""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from paintlight.errors import InputError
from workflow.capture import toml_value

FORMATS = {"png8": ".png", "png16": ".png", "tiff16": ".tif", "jpeg": ".jpg", "exr": ".exr"}


def encode_images(images_linear: np.ndarray, file_format: str) -> tuple[np.ndarray, str]:
    """Linear float images -> the pixel values stored in the files, and the colour space.

    8/16-bit formats are sRGB-encoded (as camera files are) and rounded; EXR stays linear float32.
    Linear 1.0 (saturated) maps to the dtype's maximum, so ``saturation`` is the default level.
    """
    from paintlight.color import encode

    if file_format == "exr":
        return np.asarray(images_linear, np.float32), "linear"
    srgb = encode(images_linear, "srgb")
    if file_format in ("png16", "tiff16"):
        return np.clip(np.rint(srgb * 65535.0), 0, 65535).astype(np.uint16), "srgb"
    return np.clip(np.rint(srgb * 255.0), 0, 255).astype(np.uint8), "srgb"


def write_capture(cap, folder: Path, file_format: str | None = None) -> Path:
    """Write one :class:`paintlight.synth.SynthCapture` as a capture folder; returns the folder."""
    from workflow.imageio import write_image

    fmt = file_format or cap.file_format
    if fmt not in FORMATS:
        raise InputError(f"unknown file format {fmt!r} (one of {', '.join(FORMATS)})")
    folder.mkdir(parents=True, exist_ok=False)
    pixels, colorspace = encode_images(cap.images, fmt)
    names = []
    for k in range(cap.n_lights):
        name = f"{cap.id}_{k:02d}{FORMATS[fmt]}"
        write_image(folder / name, pixels[k], quality=95)
        names.append(name)
    lines = [str(cap.n_lights)]
    lines += [f"{n} {x:.6f} {y:.6f} {z:.6f}" for n, (x, y, z) in zip(names, cap.lights, strict=True)]
    (folder / f"{cap.id}.lp").write_text("\n".join(lines) + "\n", encoding="utf-8")
    meta = dict(cap.metadata)
    meta.update(
        width_mm=round(cap.width_mm, 6),
        height_mm=round(cap.height_mm, 6),
        lights=cap.light_kind,
        colorspace=colorspace,
    )
    if cap.camera_mm is not None:
        meta["camera_mm"] = [float(c) for c in cap.camera_mm]
    (folder / "capture.toml").write_text(
        "".join(f"{k} = {toml_value(v)}\n" for k, v in meta.items()), "utf-8"
    )
    return folder


def write_truth(cap, path: Path, file_format: str | None = None) -> Path:
    """Ground truth of one capture as ``.npz``: the truth maps plus the capture geometry."""
    fmt = file_format or cap.file_format
    extra = {
        "lights": cap.lights,
        "light_kind": np.array(cap.light_kind),
        "width_mm": np.float64(cap.width_mm),
        "height_mm": np.float64(cap.height_mm),
        "file_format": np.array(fmt),
        "colorspace": np.array("linear" if fmt == "exr" else "srgb"),
    }
    np.savez_compressed(path, **cap.truth, **extra)
    return path


#: rows of the large capture generated at once, as pixels (bounded memory: K x this x 12 bytes)
LARGE_BAND_PIXELS = 1 << 17
LARGE_ROWS_PER_STRIP = 64


def write_large_capture(folder: Path, width: int, height: int, n_lights: int, seed: int, truth_path: Path,
                        *, progress=None) -> Path:
    """Write a capture of any size band by band: ``K`` uncompressed 8-bit sRGB TIFF files.

    Each file is created empty (a sparse file with its strip table, ``LARGE_ROWS_PER_STRIP`` rows
    a strip, so ``workflow ingest`` reads it band by band too); then, for every band of rows, the
    truth maps (``paintlight.synth.large_params``) are computed once, rendered under all K lights
    (``render_window``) and each light's rows are written at their offset in its file. Memory is
    one band of K images, whatever the size.
    """
    import json
    import os

    import tifffile

    from paintlight.color import encode, to_uint8
    from paintlight.synth import dome_directions, large_params, render_window

    folder.mkdir(parents=True, exist_ok=False)
    lights = dome_directions(n_lights, spread_deg=70.0, n_rings=max(2, min(5, n_lights // 8)))
    names = [f"painting_{k:03d}.tif" for k in range(n_lights)]
    fds, offsets = [], []
    try:
        for name in names:
            offset, _ = tifffile.imwrite(folder / name, shape=(height, width, 3), dtype="uint8",
                                         photometric="rgb", rowsperstrip=LARGE_ROWS_PER_STRIP,
                                         returnoffset=True)
            fds.append(os.open(folder / name, os.O_WRONLY))
            offsets.append(offset)
        rows = max(1, LARGE_BAND_PIXELS // width)
        for r0 in range(0, height, rows):
            r1 = min(height, r0 + rows)
            img = to_uint8(encode(render_window(large_params(r0, r1, 0, width, seed), lights), "srgb"))
            for k, fd in enumerate(fds):
                os.pwrite(fd, np.ascontiguousarray(img[k]).tobytes(), offsets[k] + r0 * width * 3)
            if progress is not None:
                progress("synth", r1, height)
    finally:
        for fd in fds:
            os.close(fd)
    lines = [str(n_lights)]
    lines += [f"{n} {x:.6f} {y:.6f} {z:.6f}" for n, (x, y, z) in zip(names, lights, strict=True)]
    (folder / "painting.lp").write_text("\n".join(lines) + "\n", encoding="utf-8")
    meta = {"title": f"Synthetic painting {width} x {height}", "medium": "oil", "lights": "directions",
            "colorspace": "srgb", "width_mm": round(width * 0.05, 6), "height_mm": round(height * 0.05, 6)}
    toml = "".join(f"{k} = {toml_value(v)}\n" for k, v in meta.items())
    (folder / "capture.toml").write_text(toml, "utf-8")
    truth_path.write_text(json.dumps({
        "generator": "paintlight.synth.large_params", "renderer": "paintlight.synth.render_window",
        "seed": seed, "width": width, "height": height, "lights": lights.tolist(), "colorspace": "srgb",
    }, indent=2))
    return folder


def _empty_or_new(p: Path, what: str) -> None:
    if p.exists() and (not p.is_dir() or any(p.iterdir())):
        raise InputError(f"{what} already exists and is not empty; remove it or choose another", path=str(p))


@click.command("synth")
@click.argument("directory", type=click.Path(path_type=Path))
@click.option(
    "--size",
    nargs=2,
    type=int,
    default=(384, 288),
    show_default=True,
    metavar="W H",
    help="Image size in pixels.",
)
@click.option(
    "--seed", type=int, default=0, show_default=True, help="Random seed (same seed, same collection)."
)
@click.option(
    "--truth",
    "truth_dir",
    type=click.Path(path_type=Path),
    default=None,
    help="Ground-truth folder (default DIR.truth).",
)
@click.option(
    "--format",
    "file_format",
    type=click.Choice(sorted(FORMATS)),
    default=None,
    help="Write every capture in this format (default: oil png8, watercolour jpeg, dome tiff16).",
)
@click.option(
    "--lights",
    "n_lights",
    type=int,
    default=None,
    metavar="K",
    help="Write one large capture 'painting' of K dome lights, band by band (any size, e.g. "
    "--size 12248 8165 for 100 MP), instead of the sample collection.",
)
@click.option("--silent", is_flag=True, help="Report no progress on standard error.")
def synth(directory, size, seed, truth_dir, file_format, n_lights, silent):
    """Write the sample collection (oil, watercolour, dome) to DIRECTORY, ground truth beside it.

    \b
    With --lights K: one capture DIRECTORY/painting/ of K lights on a dome, 8-bit sRGB TIFF
    files written band by band (memory does not grow with --size), and its truth recipe in
    TRUTH/painting.json (paintlight.synth.large_params recomputes any window of it).
    """
    from paintlight.synth import make_collection

    width, height = size
    if width < 8 or height < 8:
        raise InputError(f"--size must be at least 8 x 8 pixels, got {width} x {height}")
    if n_lights is not None and not 6 <= n_lights <= 1000:
        raise InputError(f"--lights must be between 6 and 1000, got {n_lights}")
    if n_lights is not None and file_format is not None:
        raise InputError("--lights writes 8-bit TIFF files; leave out --format")
    truth_dir = truth_dir or directory.with_name(directory.name + ".truth")
    _empty_or_new(directory, "collection folder")
    _empty_or_new(truth_dir, "truth folder")
    directory.mkdir(parents=True, exist_ok=True)
    truth_dir.mkdir(parents=True, exist_ok=True)
    if n_lights is not None:
        from workflow.progress import make_progress

        with make_progress(silent) as progress:
            folder = write_large_capture(directory / "painting", width, height, n_lights, seed,
                                         truth_dir / "painting.json", progress=progress)
        click.echo(f"painting: {n_lights} lights (directions), {width} x {height}, tiff8 -> {folder}")
        click.echo(f"ground truth recipe -> {truth_dir / 'painting.json'}")
        return
    for cap in make_collection(width, height, seed):
        folder = write_capture(cap, directory / cap.id, file_format)
        write_truth(cap, truth_dir / f"{cap.id}.npz", file_format)
        sat = float(cap.truth["saturated"].mean())
        click.echo(
            f"{cap.id}: {cap.n_lights} lights ({cap.light_kind}), {width} x {height}, "
            f"{file_format or cap.file_format}, {100 * sat:.1f}% samples saturated -> {folder}"
        )
    click.echo(f"ground truth -> {truth_dir}")
