"""workflow calibrate and ingest without a .lp: synthetic captures with calibration spheres."""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from paintlight import synth
from tests.test_ingest import listing
from workflow.capture import capture_store_path, open_capture, parse_lp_text
from workflow.cli import main
from workflow.cmd_synth import encode_images, write_capture
from workflow.imageio import read_image, write_image


def _angle_deg(a, b):
    a = np.asarray(a, float) / np.linalg.norm(a, axis=-1, keepdims=True)
    b = np.asarray(b, float) / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1, 1)))


def cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _error_lines(r):
    return [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]


def _write_without_lp(cap, folder: Path) -> Path:
    write_capture(cap, folder)
    (folder / f"{cap.id}.lp").unlink()
    return folder


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """One capture (a 150 px sphere, 24 lights, noise, JPEG) written without its .lp."""
    cap = synth.make_sphere_capture(400, 300, seed=3, n_lights=24, noise=0.005)
    base = tmp_path_factory.mktemp("spheres")
    _write_without_lp(cap, base / "template" / "panel")
    return cap, base / "template" / "panel"


@pytest.fixture
def capture(tmp_path, made):
    cap, template = made
    folder = tmp_path / "coll" / "panel"
    shutil.copytree(template, folder)
    return cap, folder


def _lp(path: Path):
    return parse_lp_text(path.read_text())


def test_calibrate_meets_the_accuracy_target_and_records_it(capture):
    cap, folder = capture
    r = cli("calibrate", folder)
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("spheres_")]
    assert len(lines) == cap.n_lights and all("confidence" in ln and "direction" in ln for ln in lines)
    entries = _lp(folder / "panel.lp")
    assert [e.name for e in entries] == [f"spheres_{k:02d}.jpg" for k in range(cap.n_lights)]
    err = _angle_deg([e.xyz for e in entries], cap.lights)
    assert np.median(err) <= 0.5 and np.max(err) <= 2.0
    x, y, radius = cap.truth["spheres"][0]
    rec = tomllib.loads((folder / "capture.toml").read_text())["calibration"]
    assert rec["source"] == "sphere" and rec["lp"] == "panel.lp" and rec["image_size"] == [400, 300]
    ((sx, sy, sr),) = rec["spheres"]
    assert abs(sx - x) < 0.3 and abs(sy - y) < 0.3 and abs(sr - radius) < 0.3
    # the record keeps the rest of capture.toml, and calibrating again replaces it (one table)
    assert tomllib.loads((folder / "capture.toml").read_text())["medium"] == "tempera"
    r = cli("calibrate", folder, "--exclude", "spheres_05.jpg")
    assert r.exit_code == 0, r.output
    text = (folder / "capture.toml").read_text()
    assert text.count("[calibration]") == 1
    assert tomllib.loads(text)["calibration"]["excluded"] == ["spheres_05.jpg"]
    assert "spheres_05.jpg" not in [e.name for e in _lp(folder / "panel.lp")]
    assert len(_lp(folder / "panel.lp")) == cap.n_lights - 1


def test_ingest_after_calibrate_uses_the_lp_says_so_and_masks_the_sphere(capture, tmp_path):
    cap, folder = capture
    assert cli("calibrate", folder).exit_code == 0
    home = tmp_path / "home"
    r = cli("ingest", folder.parent, "--home", home)
    assert r.exit_code == 0, r.output
    assert "lights from panel.lp (sphere calibration)" in r.stdout
    a = open_capture(capture_store_path(home, "panel")).attrs
    assert a["lights_source"] == "sphere-lp" and a["calibration"]["source"] == "sphere"
    ((mx, my, mr),) = a["mask"]["circles"]
    x, y, radius = cap.truth["spheres"][0]
    assert abs(mx - x) < 0.3 and radius + 2 < mr < radius * 1.1 + 2


@pytest.mark.parametrize("how", ["flag", "toml"])
def test_ingest_without_lp_calibrates_first(capture, tmp_path, how):
    cap, folder = capture
    home = tmp_path / "home"
    if how == "toml":
        with open(folder / "capture.toml", "a") as f:
            f.write('calibrate = "sphere"\n')
        r = cli("ingest", folder.parent, "--home", home)
    else:
        r = cli("ingest", folder.parent, "--home", home, "--calibrate")
    assert r.exit_code == 0, r.output
    assert "lights calibrated from the sphere" in r.stdout
    a = open_capture(capture_store_path(home, "panel")).attrs
    assert a["lights_source"] == "sphere" and len(a["calibration"]["photographs"]) == cap.n_lights
    err = _angle_deg(a["lights"], cap.lights)
    assert np.median(err) <= 0.5 and np.max(err) <= 2.0
    assert len(a["mask"]["circles"]) == 1
    assert not list(folder.glob("*.lp"))  # ingest writes nothing into the collection


def test_ingest_refuses_calibrate_sphere_beside_a_foreign_lp(capture, tmp_path):
    cap, folder = capture
    (folder / "dome.lp").write_text("6\n" + "".join(f"spheres_{k:02d}.jpg 0 0 1\n" for k in range(6)))
    with open(folder / "capture.toml", "a") as f:
        f.write('calibrate = "sphere"\n')
    r = cli("ingest", folder.parent, "--home", tmp_path / "home")
    assert r.exit_code == 2 and "dome.lp" in r.stderr and "remove one" in r.stderr


def _paste_second_highlight(folder: Path, cap, k: int, other: int):
    """Photograph k gets photograph other's highlight too (two flashes fired)."""
    path = folder / f"spheres_{k:02d}.jpg"
    img = np.maximum(cap.images[k], cap.images[other])
    pixels, _ = encode_images(img[None], "jpeg")
    x, y, r = cap.truth["spheres"][0]
    a, _ = read_image(path)
    win = (slice(int(y - r), int(y + r)), slice(int(x - r), int(x + r)))
    a[win] = pixels[0][win]
    write_image(path, a, quality=95)
    return path


def test_a_doubled_highlight_is_named_and_exclude_drops_it(capture):
    cap, folder = capture
    _paste_second_highlight(folder, cap, 7, 15)
    before = listing(folder)
    r = cli("calibrate", folder)
    assert r.exit_code == 2
    (line,) = _error_lines(r)
    assert "spheres_07.jpg" in line and "doubled" in line and "--exclude" in line
    assert "[DOUBLED" in r.stdout  # the report still names it
    assert listing(folder) == before  # nothing written
    r = cli("calibrate", folder, "--exclude", "spheres_07.jpg")
    assert r.exit_code == 0, r.output
    assert len(_lp(folder / "panel.lp")) == cap.n_lights - 1


def test_reuse_a_calibration_checks_count_and_size(capture, tmp_path):
    cap, folder = capture
    assert cli("calibrate", folder).exit_code == 0
    other = tmp_path / "coll" / "panel2"
    other.mkdir()
    for p in sorted(folder.glob("*.jpg")):
        shutil.copy(p, other / p.name.replace("spheres_", "shot_"))
    r = cli("calibrate", other, "--from", folder / "panel.lp")
    assert r.exit_code == 0, r.output
    got, want = _lp(other / "panel2.lp"), _lp(folder / "panel.lp")
    assert [e.xyz for e in got] == [e.xyz for e in want] and got[0].name == "shot_00.jpg"
    rec = tomllib.loads((other / "capture.toml").read_text())["calibration"]
    assert rec["source"] == "reused" and rec["from"] == str((folder / "panel.lp").resolve())

    (other / "panel2.lp").unlink()
    (other / "capture.toml").unlink()
    r = cli("calibrate", other, "--from", folder / "panel.lp", "--exclude", "shot_03.jpg")
    assert r.exit_code == 2 and "24 lights but the capture has 23" in r.stderr
    small = tmp_path / "coll" / "small"
    small.mkdir()
    for p in sorted(other.glob("*.jpg")):
        a, _ = read_image(p)
        write_image(small / p.name, np.ascontiguousarray(a[:200, :300]), quality=95)
    r = cli("calibrate", small, "--from", folder / "panel.lp")
    assert r.exit_code == 2 and "400 x 300" in r.stderr and "300 x 200" in r.stderr
    assert not list(small.glob("*.lp")) and not (small / "capture.toml").exists()


def _bad_case(case, cap, folder):
    if case == "no sphere":
        for p in folder.glob("*.jpg"):
            p.unlink()
        plain = synth.make_dome(200, 150, seed=1, n_lights=8)
        pixels, _ = encode_images(plain.images, "jpeg")
        for k in range(8):
            write_image(folder / f"spheres_{k:02d}.jpg", pixels[k])
        return "no sphere found", str(folder)
    if case == "edge":
        for p in folder.glob("*.jpg"):
            a, _ = read_image(p)
            write_image(p, np.ascontiguousarray(a[:, 40:]), quality=95)
        return "touches the frame edge", str(folder)
    if case == "few":
        for k in range(6, cap.n_lights):
            (folder / f"spheres_{k:02d}.jpg").unlink()
        _paste_second_highlight(folder, cap, 2, 9)
        return None, None  # checked below with --exclude
    if case == "size":
        p = folder / "spheres_04.jpg"
        a, _ = read_image(p)
        write_image(p, np.ascontiguousarray(a[:-2]), quality=95)
        return "same size", str(p)
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["no sphere", "edge", "few", "size"])
@pytest.mark.parametrize("command", ["calibrate", "ingest"])
def test_bad_input_exits_2_names_the_file_and_writes_nothing(capture, tmp_path, case, command):
    cap, folder = capture
    what, where = _bad_case(case, cap, folder)
    if case == "few":
        what, where = "only 5 photograph", str(folder)
        extra_cal = ["--exclude", "spheres_02.jpg"]
        with open(folder / "capture.toml", "a") as f:
            f.write('exclude = ["spheres_02.jpg"]\n')
    else:
        extra_cal = []
    before = listing(folder)
    home = tmp_path / "home"
    if command == "calibrate":
        r = cli("calibrate", folder, *extra_cal)
    else:
        r = cli("ingest", folder.parent, "--home", home, "--calibrate")
    assert r.exit_code == 2, r.output
    (line,) = _error_lines(r)
    assert what in line and where in line, line
    assert listing(folder) == before
    assert not home.exists()


def test_sphere_option_uses_the_given_circle(capture):
    cap, folder = capture
    x, y, radius = cap.truth["spheres"][0]
    r = cli("calibrate", folder, "--sphere", f"{x + 2:.1f},{y - 2:.1f},{radius + 3:.1f}", "--json")
    assert r.exit_code == 0, r.output
    import json

    doc = json.loads(r.stdout)
    ((sx, sy, sr),) = doc["spheres"]
    assert abs(sx - x) < 0.3 and abs(sy - y) < 0.3 and abs(sr - radius) < 0.3  # refined
    assert len(doc["photographs"]) == cap.n_lights and doc["photographs"][0]["status"] == "ok"
    r = cli("calibrate", folder, "--sphere", "10,10,75")
    assert r.exit_code == 2 and "frame edge" in r.stderr
    r = cli("calibrate", folder, "--sphere", "10,10")
    assert r.exit_code == 2 and "X,Y,R" in r.stderr


def test_two_spheres_place_near_lights(tmp_path):
    cap = synth.make_sphere_capture(400, 300, seed=4, n_lights=16, light_kind="positions", matte=False)
    folder = _write_without_lp(cap, tmp_path / "near")
    r = cli("calibrate", folder)
    assert r.exit_code == 0, r.output
    assert "rays meet within" in r.stdout
    got = np.array([e.xyz for e in _lp(folder / "near.lp")])
    dist = np.linalg.norm(got - cap.lights, axis=1)
    # lights 900 mm away, spheres 0.27 m apart: a few mm (under 1 % of the distance)
    assert np.median(dist) < 9.0 and np.max(dist) < 30.0
    assert np.max(_angle_deg(got, cap.lights)) < 0.5


def test_large_spheres_in_jpeg_work_at_reduced_scale(capture, monkeypatch):
    """A sphere twice the working radius is decoded at half size: the same answer, mapped back."""
    import workflow.calibrate as wc

    cap, folder = capture
    monkeypatch.setattr(wc, "WORK_RADIUS", 30)  # the 75 px radius now counts as large
    cal = wc.calibrate_capture(folder)
    (c,) = cal.spheres
    x, y, radius = cap.truth["spheres"][0]
    assert abs(c.x - x) < 0.5 and abs(c.y - y) < 0.5 and abs(c.r - radius) < 0.5
    err = _angle_deg(cal.lights(), cap.lights)
    assert np.median(err) <= 0.5 and np.max(err) <= 2.0
    # highlight positions are full-resolution pixels: on the sphere, where the normal says
    h = cal.photos[0].highlights[0]
    assert abs(h.x - (c.x + c.r * h.normal[0])) < 0.6 and abs(h.y - (c.y - c.r * h.normal[1])) < 0.6


def test_relighting_with_calibrated_lights_matches_the_true_lights(made):
    """End to end: held-out PSNR of the paper model within 0.3 dB of the same fit with true lights."""
    from bench.calibrate import heldout_psnr
    from paintlight.color import decode
    from workflow.calibrate import calibrate_capture

    cap, folder = made
    cal = calibrate_capture(folder)
    obs = np.stack(
        [decode(read_image(folder / n)[0] / np.float32(255), "srgb") for n in cal.image_files]
    )
    keep = ~cap.truth["sphere_mask"]
    keep[::2] = False  # every other row: a quarter of the painting is plenty, and quick
    keep[:, ::2] = False
    p_true = heldout_psnr(obs, cap.lights, keep)
    p_cal = heldout_psnr(obs, cal.lights(), keep)
    assert p_true > 25.0  # a real fit, not two equally broken ones
    assert abs(p_true - p_cal) <= 0.3


def test_calibrate_will_not_add_a_second_lp_and_toml_keys_are_checked(capture, tmp_path):
    cap, folder = capture
    (folder / "dome.lp").write_text("1\nspheres_00.jpg 0 0 1\n")
    before = listing(folder)
    r = cli("calibrate", folder)
    assert r.exit_code == 2 and "already has a light file dome.lp" in r.stderr
    assert listing(folder) == before
    r = cli("calibrate", folder, "-o", folder / "dome.lp")  # named: replaced
    assert r.exit_code == 0, r.output
    assert len(_lp(folder / "dome.lp")) == cap.n_lights
    assert tomllib.loads((folder / "capture.toml").read_text())["calibration"]["lp"] == "dome.lp"

    with open(folder / "capture.toml", "a") as f:
        f.write("colour = 1\n")  # lands in the [calibration] table: not a key it has
    r = cli("ingest", folder.parent, "--home", tmp_path / "home")
    assert r.exit_code == 2 and "capture.toml" in r.stderr and "calibration must be" in r.stderr
    text = (folder / "capture.toml").read_text().replace("colour = 1\n", "")
    (folder / "capture.toml").write_text(text.replace("[calibration]", 'spheres = "big"\n[calibration]'))
    r = cli("ingest", folder.parent, "--home", tmp_path / "home")
    assert r.exit_code == 2 and "spheres must be a list of [x, y, r]" in r.stderr


def test_pipeline_reads_the_mask_and_leaves_the_sphere_out(capture, tmp_path):
    from workflow.plan import CaptureInfo
    from workflow.stages import tile_unmasked
    from workflow.tiles import Tile

    cap, folder = capture
    home = tmp_path / "home"
    assert cli("ingest", folder.parent, "--home", home, "--calibrate", "--tile", "64").exit_code == 0
    info = CaptureInfo.open(capture_store_path(home, "panel"))
    assert info.lights_source == "sphere"
    ((mx, my, mr),) = info.mask
    masked = 0
    for r0 in range(0, 300, 64):
        for c0 in range(0, 400, 64):
            t = Tile(0, r0 // 64, c0 // 64, r0, min(r0 + 64, 300), c0, min(c0 + 64, 400))
            keep = tile_unmasked(info, t)
            assert keep.shape == ((t.r1 - t.r0) * (t.c1 - t.c0),)
            masked += int(np.count_nonzero(~keep))
    assert abs(masked - np.pi * mr**2) < 2 * np.pi * mr  # the disc's area, to a pixel ring
    # every pixel the sphere touches is inside the mask
    yy, xx = np.nonzero(cap.truth["sphere_mask"])
    near = np.hypot(xx - cap.truth["spheres"][0][0], yy - cap.truth["spheres"][0][1]) < 90
    assert np.all(np.hypot(xx[near] - mx, yy[near] - my) <= mr + 1.5)


def test_tiff_photographs_are_read_only_around_the_sphere(made, tmp_path, monkeypatch):
    """16-bit TIFF: the windows come from region reads, never from a whole decoded image."""
    import workflow.calibrate as wc

    cap, _ = made
    folder = tmp_path / "tiff" / "panel"
    write_capture(cap, folder, "tiff16")
    (folder / f"{cap.id}.lp").unlink()
    whole = []
    real = wc.read_image
    monkeypatch.setattr(wc, "read_image", lambda p, m=None: whole.append(p) or real(p, m))
    cal = wc.calibrate_capture(folder)
    wc.check_calibration(cal)
    # detection reads (whole, reduced) at most DETECT_IMAGES photographs; the rest are windows
    assert len(whole) <= wc.DETECT_IMAGES
    err = _angle_deg(cal.lights(), cap.lights)
    assert np.median(err) <= 0.5 and np.max(err) <= 2.0
