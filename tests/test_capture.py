"""The .lp and capture.toml parsers, path safety, discovery and validation of one capture."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from paintlight.errors import InputError
from workflow.capture import (
    MIN_LIGHTS,
    check_lights,
    discover_collection,
    nominal_directions,
    parse_capture_toml,
    parse_lp_text,
    resolve_image_path,
    validate_capture,
)
from workflow.imageio import write_image

# ------------------------------------------------------------------------------- .lp (properties)

names = (
    st.text(
        alphabet=st.characters(whitelist_categories=("L", "N"), whitelist_characters="_-. "),
        min_size=1,
        max_size=20,
    )
    .map(str.strip)
    .filter(lambda s: s and not s.startswith("#"))
)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
entry = st.tuples(names, finite, finite, finite)


def _lp(entries, count=None, sep=" "):
    lines = [str(len(entries) if count is None else count)]
    lines += [sep.join([n, repr(x), repr(y), repr(z)]) for n, x, y, z in entries]
    return "\n".join(lines) + "\n"


@given(st.lists(entry, max_size=30), st.sampled_from([" ", "\t", "   "]), st.booleans())
@settings(max_examples=150, deadline=None)
def test_lp_round_trip(entries, sep, crlf):
    text = _lp(entries, sep=sep)
    if crlf:
        text = text.replace("\n", "\r\n")
    parsed = parse_lp_text(text, "x.lp")
    assert [e.name for e in parsed] == [n for n, *_ in entries]
    assert [e.xyz for e in parsed] == [(x, y, z) for _, x, y, z in entries]
    assert [e.line for e in parsed] == list(range(2, len(entries) + 2))


@given(st.lists(entry, min_size=1, max_size=20), st.integers(-3, 3).filter(lambda d: d != 0))
@settings(max_examples=100, deadline=None)
def test_lp_count_mismatch_names_line_one(entries, delta):
    count = len(entries) + delta
    if count < 0:
        count = len(entries) + 1
    with pytest.raises(InputError) as e:
        parse_lp_text(_lp(entries, count=count), "x.lp")
    assert e.value.line == 1 and e.value.path == "x.lp"
    assert f"says {count} lights" in e.value.message and f"lists {len(entries)}" in e.value.message


@given(st.lists(entry, min_size=1, max_size=10), st.data())
@settings(max_examples=100, deadline=None)
def test_lp_non_numeric_value_names_its_line_and_axis(entries, data):
    i = data.draw(st.integers(0, len(entries) - 1))
    axis = data.draw(st.integers(0, 2))
    bad = data.draw(st.sampled_from(["abc", "1,5", "0x1g", "--1"]))
    rows = [list(map(str, (n, repr(x), repr(y), repr(z)))) for n, x, y, z in entries]
    rows[i][1 + axis] = bad
    text = "\n".join([str(len(rows))] + [" ".join(r) for r in rows])
    with pytest.raises(InputError) as e:
        parse_lp_text(text)
    assert e.value.line == i + 2 and f"light {'xyz'[axis]} = {bad!r}" in e.value.message


def test_lp_names_with_spaces_blank_lines_and_bom():
    text = "\ufeff3\n\nimg 01.jpg 0 0 1\n  b.jpg 0.1 0.2 0.9  \n\nc.jpg -1e-1 2E-1 5\n\n"
    parsed = parse_lp_text(text)
    assert [(e.name, e.line) for e in parsed] == [("img 01.jpg", 3), ("b.jpg", 4), ("c.jpg", 6)]
    assert parsed[2].xyz == (-0.1, 0.2, 5.0)


@pytest.mark.parametrize(
    "xyz, fragment",
    [
        ((0.0, 0.0, 0.0), "is zero"),
        ((math.nan, 0.0, 1.0), "not finite"),
        ((0.0, math.inf, 1.0), "not finite"),
        ((0.5, 0.5, 0.0), "below the horizon"),
        ((0.5, 0.5, -0.2), "below the horizon"),
    ],
)
def test_bad_lights(xyz, fragment):
    text = _lp([("a.jpg", 0.0, 0.0, 1.0), ("b.jpg", *xyz)])
    with pytest.raises(InputError) as e:
        check_lights(parse_lp_text(text, "x.lp"), "directions", "x.lp")
    assert e.value.line == 3 and fragment in e.value.message


def test_nominal_directions_of_positions_are_from_the_centre():
    d = nominal_directions([[300.0, 0.0, 400.0], [0.0, 0.0, 2.0]], "positions")
    np.testing.assert_allclose(d, [[0.6, 0.0, 0.8], [0.0, 0.0, 1.0]], atol=1e-7)
    assert d.dtype == np.float32


# ----------------------------------------------------------------------------------- capture.toml


def test_toml_all_keys_parse():
    meta = parse_capture_toml(
        'title = "Marina"\nartist = "anon"\nyear = 1850\nmedium = "oil"\nwidth_mm = 400\n'
        'height_mm = 300.5\nlights = "positions"\ncamera_mm = [0, 0, 2500.0]\n'
        'colorspace = "linear"\nsaturation = 250\n'
    )
    assert meta["year"] == 1850 and meta["camera_mm"] == [0, 0, 2500.0] and meta["lights"] == "positions"
    assert parse_capture_toml('year = "c. 1650"\n')["year"] == "c. 1650"
    assert parse_capture_toml("") == {}


#: the parser of each file the syntax-error cases name
PARSERS = {"x.lp": parse_lp_text, "capture.toml": parse_capture_toml}


@pytest.mark.parametrize(
    "path, text, line, fragment",
    [
        ("x.lp", "", 1, "empty light file"),
        ("x.lp", "forty\na.jpg 0 0 1\n", 1, "number of lights"),
        ("x.lp", "1 2\na.jpg 0 0 1\n", 1, "number of lights"),
        ("x.lp", "1\na.jpg 0 1\n", 2, "expected '<image file> x y z'"),
        ("capture.toml", 'title = "x"\ntitel = "y"\n', 2, "unknown key 'titel'"),
        ("capture.toml", 'title = "x"\n\nwidth_mm = "400"\n', 3, "width_mm must be a positive number"),
        ("capture.toml", "width_mm = -4\n", 1, "width_mm must be a positive number"),
        ("capture.toml", "saturation = true\n", 1, "saturation must be a positive number"),
        ("capture.toml", 'lights = "dome"\n', 1, 'lights must be "directions" or "positions"'),
        ("capture.toml", "camera_mm = [0, 1]\n", 1, "camera_mm must be a list of three numbers"),
        ("capture.toml", 'colorspace = "adobe"\n', 1, "colorspace must be"),
        ("capture.toml", "year = 1850.5\n", 1, "year must be an integer or a string"),
        ("capture.toml", "[extra]\nx = 1\n", 1, "unknown key 'extra'"),
        ("capture.toml", "title = \n", 1, "not valid TOML"),
    ],
)
def test_syntax_errors_name_file_line_and_what(path, text, line, fragment):
    with pytest.raises(InputError) as e:
        PARSERS[path](text, path)
    assert fragment in e.value.message and e.value.line == line and e.value.path == path


# ------------------------------------------------------------------------------------ path safety


def test_path_safety(tmp_path):
    cap = tmp_path / "cap"
    cap.mkdir()
    (cap / "sub").mkdir()
    (cap / "sub" / "a.png").write_bytes(b"")
    rel, p = resolve_image_path(cap, "sub\\a.png", "x.lp", 2)
    assert rel == "sub/a.png" and p == cap / "sub" / "a.png"
    for bad, fragment in [
        ("../other/a.png", "outside the capture folder"),
        ("sub/../../a.png", "outside the capture folder"),
        ("/etc/passwd", "absolute path"),
        ("C:\\captures\\a.jpg", "absolute path"),
    ]:
        with pytest.raises(InputError) as e:
            resolve_image_path(cap, bad, "x.lp", 7)
        assert fragment in e.value.message and e.value.line == 7
    (tmp_path / "secret.png").write_bytes(b"")
    os.symlink(tmp_path / "secret.png", cap / "link.png")
    with pytest.raises(InputError, match="symlink that points outside"):
        resolve_image_path(cap, "link.png", "x.lp", 3)
    os.symlink(cap / "sub" / "a.png", cap / "inside.png")  # a link within the folder is fine
    assert resolve_image_path(cap, "inside.png", "x.lp", 3)[0] == "inside.png"


# --------------------------------------------------------------------------- capture folders


def make_capture(folder, n=8, size=(48, 64), toml=None, dtype=np.uint8, suffix=".png", seed=0):
    """A small valid capture: n directions on a cone, random images."""
    folder.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    lines = [str(n)]
    for k in range(n):
        a = 2 * np.pi * k / n
        d = np.array([0.5 * np.cos(a), 0.5 * np.sin(a), 0.8])
        name = f"img{k:02d}{suffix}"
        hi = 255 if dtype == np.uint8 else 65535
        write_image(folder / name, rng.integers(0, hi, size=(*size, 3), endpoint=True).astype(dtype))
        lines.append(f"{name} {d[0]:.6f} {d[1]:.6f} {d[2]:.6f}")
    (folder / "lights.lp").write_text("\n".join(lines) + "\n")
    if toml is not None:
        (folder / "capture.toml").write_text(toml)
    return folder


def test_capture_without_toml_uses_defaults(tmp_path):
    spec = validate_capture(make_capture(tmp_path / "plain"))
    assert (
        spec.id == "plain" and spec.n_lights == 8 and (spec.height, spec.width, spec.channels) == (48, 64, 3)
    )
    assert (spec.light_kind, spec.colorspace, spec.saturation, spec.dtype) == (
        "directions",
        "srgb",
        255.0,
        "uint8",
    )
    assert spec.width_mm is None and spec.metadata == {} and spec.toml_path is None
    assert spec.image_files[3] == "img03.png"
    assert sorted(spec.input_files()) == [f"img0{k}.png" for k in range(8)] + ["lights.lp"]


def test_capture_toml_defaults_and_derived_height(tmp_path):
    spec = validate_capture(
        make_capture(
            tmp_path / "c16", dtype=np.uint16, suffix=".tif", toml='medium = "oil"\nwidth_mm = 640\n'
        )
    )
    assert spec.dtype == "uint16" and spec.saturation == 65535.0 and spec.colorspace == "srgb"
    assert spec.height_mm == pytest.approx(480.0) and spec.metadata == {"medium": "oil", "width_mm": 640}


def test_positions_need_a_size(tmp_path):
    with pytest.raises(InputError, match="needs width_mm"):
        validate_capture(make_capture(tmp_path / "p", toml='lights = "positions"\n'))


def test_saturation_above_dtype_max(tmp_path):
    with pytest.raises(InputError) as e:
        validate_capture(make_capture(tmp_path / "s", toml="title = 'x'\nsaturation = 300\n"))
    assert "above the uint8 maximum" in e.value.message and e.value.line == 2


def test_mixed_dtypes_refused(tmp_path):
    cap = make_capture(tmp_path / "m")
    write_image(cap / "img05.png", np.zeros((48, 64, 3), np.uint16))
    with pytest.raises(InputError, match="uint16 but img00.png has 3 of uint8"):
        validate_capture(cap)


def test_minimum_lights_constant():
    assert MIN_LIGHTS == 6


def test_discover_collection(tmp_path):
    make_capture(tmp_path / "coll" / "b")
    make_capture(tmp_path / "coll" / "a")
    (tmp_path / "coll" / "notes").mkdir()
    (tmp_path / "coll" / "notes" / "readme.txt").write_text("hi")
    (tmp_path / "coll" / ".hidden").mkdir()
    (tmp_path / "coll" / "loose").mkdir()
    write_image(tmp_path / "coll" / "loose" / "x.jpg", np.zeros((8, 8, 3), np.uint8))
    caps, problems = discover_collection(tmp_path / "coll")
    assert [c.name for c in caps] == ["a", "b"]
    assert len(problems) == 1 and problems[0].path.endswith("loose") and "no .lp" in problems[0].message
    # A capture folder given directly is a collection of one.
    assert discover_collection(tmp_path / "coll" / "a") == ([tmp_path / "coll" / "a"], [])
    with pytest.raises(InputError, match="not found"):
        discover_collection(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no captures found"):
        discover_collection(tmp_path / "empty")
