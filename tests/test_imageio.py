"""Image readers and writers: dtypes kept, formats round-trip, bad files refused by name."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from paintlight.errors import InputError
from workflow.imageio import (
    DEFAULT_MAX_PIXELS,
    check_size,
    iter_bands,
    max_pixels_limit,
    read_header,
    read_image,
    read_image_into,
    write_image,
)


def _ramp16(h=48, w=64, c=3):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 65536, size=(h, w, c), dtype=np.uint16)
    img[5, 7, 1] = 40000
    return img


@pytest.mark.parametrize("suffix", [".png", ".tif", ".tiff"])
def test_16bit_round_trip_keeps_40000(tmp_path, suffix):
    img = _ramp16()
    p = write_image(tmp_path / f"a{suffix}", img)
    out, info = read_image(p)
    assert out.dtype == np.uint16 and info.dtype == "uint16"
    assert out[5, 7, 1] == 40000
    np.testing.assert_array_equal(out, img)
    assert read_header(p) == info


@pytest.mark.parametrize("suffix", [".png", ".tif"])
def test_8bit_and_grey_round_trip(tmp_path, suffix):
    img = (_ramp16() >> 8).astype(np.uint8)
    out, info = read_image(write_image(tmp_path / f"a{suffix}", img))
    np.testing.assert_array_equal(out, img)
    grey, ginfo = read_image(write_image(tmp_path / f"g{suffix}", img[:, :, 0]))
    assert grey.shape == (48, 64, 1) and ginfo.channels == 1
    np.testing.assert_array_equal(grey[:, :, 0], img[:, :, 0])


def test_png_alpha_is_dropped(tmp_path):
    import imagecodecs

    rgba = np.zeros((8, 9, 4), np.uint16)
    rgba[..., 0], rgba[..., 3] = 40000, 123
    (tmp_path / "a.png").write_bytes(imagecodecs.png_encode(rgba))
    out, info = read_image(tmp_path / "a.png")
    assert out.shape == (8, 9, 3) and info.channels == 3 and out[0, 0, 0] == 40000


def test_jpeg_round_trip_is_close_on_smooth_image(tmp_path):
    yy, xx = np.mgrid[0:48, 0:64]
    img = np.stack([xx * 3, yy * 4, (xx + yy) * 2], axis=-1).astype(np.uint8)
    out, info = read_image(write_image(tmp_path / "a.jpg", img, quality=95))
    assert info.format == "jpeg" and out.dtype == np.uint8 and out.shape == img.shape
    assert np.abs(out.astype(int) - img).mean() < 1.5


@pytest.mark.parametrize("channels", [3, 1])
def test_jpeg_decoded_in_place_equals_read_image(tmp_path, channels):
    """``read_image_into`` fills the given array with ``read_image``'s pixels; other formats are left."""
    yy, xx = np.mgrid[0:48, 0:64]
    img = np.stack([xx * 3, yy * 4, (xx + yy) * 2], axis=-1).astype(np.uint8)[:, :, :channels]
    p = write_image(tmp_path / "a.jpg", img if channels == 3 else img[:, :, 0], quality=95)
    want, _ = read_image(p)
    out = np.zeros((2, 48, 64, channels), np.uint8)
    assert read_image_into(p, out[1]) is True
    np.testing.assert_array_equal(out[1], want)
    assert not out[0].any()
    with pytest.raises(InputError, match="expected 63 x 48"):
        read_image_into(p, np.zeros((48, 63, channels), np.uint8))
    png = write_image(tmp_path / "a.png", img if channels == 3 else img[:, :, 0])
    assert read_image_into(png, out[0]) is False and not out[0].any()
    data = p.read_bytes()
    p.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(InputError) as e:
        read_image_into(p, out[1])
    assert e.value.path == str(p) and ("truncated" in str(e.value) or "corrupt" in str(e.value))


@pytest.mark.parametrize("channels", [3, 1])
def test_exr_round_trip_float32(tmp_path, channels):
    rng = np.random.default_rng(1)
    img = (rng.random((48, 64, channels)) * 4.0).astype(np.float32)  # HDR: above 1.0 too
    out, info = read_image(write_image(tmp_path / "a.exr", img))
    assert out.dtype == np.float32 and info.dtype == "float32" and info.channels == channels
    np.testing.assert_array_equal(out, img)


def test_float_tiff_round_trip(tmp_path):
    img = np.linspace(0, 2, 48 * 64 * 3, dtype=np.float32).reshape(48, 64, 3)
    out, _ = read_image(write_image(tmp_path / "a.tif", img))
    np.testing.assert_array_equal(out, img)


def _forged_png(width, height):
    """A valid-looking PNG header claiming a huge image, with a tiny body."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))  # noqa: E731
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 10))
        + chunk(b"IEND", b"")
    )


def test_decompression_bomb_refused_from_header(tmp_path):
    p = tmp_path / "bomb.png"
    p.write_bytes(_forged_png(100_000, 100_000))
    info = read_header(p)
    assert (info.width, info.height) == (100_000, 100_000)
    with pytest.raises(InputError) as e:
        read_image(p)  # would need 30 GB if decoded
    assert "above the limit" in str(e.value) and e.value.path == str(p)
    assert "10,000,000,000" in str(e.value)


def test_pixel_limit_parameter_and_environment(tmp_path, monkeypatch):
    p = write_image(tmp_path / "a.png", np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(InputError, match="3,072 pixels"):
        read_image(p, max_pixels=3000)
    read_image(p, max_pixels=3072)
    monkeypatch.setenv("PAINTLIGHT_MAX_PIXELS", "3000")
    assert max_pixels_limit() == 3000
    with pytest.raises(InputError, match="above the limit of 3,000"):
        check_size(read_header(p))
    monkeypatch.setenv("PAINTLIGHT_MAX_PIXELS", "lots")
    with pytest.raises(InputError, match="PAINTLIGHT_MAX_PIXELS"):
        max_pixels_limit()
    monkeypatch.delenv("PAINTLIGHT_MAX_PIXELS")
    assert max_pixels_limit() == DEFAULT_MAX_PIXELS


@pytest.mark.parametrize("suffix", [".png", ".jpg", ".tif", ".exr"])
def test_truncated_files_are_refused_by_name(tmp_path, suffix):
    rng = np.random.default_rng(2)
    img = rng.integers(0, 255, size=(48, 64, 3), dtype=np.uint8)
    if suffix == ".exr":
        img = img.astype(np.float32)
    p = write_image(tmp_path / f"a{suffix}", img)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(InputError) as e:
        read_image(p)
    assert e.value.path == str(p)
    assert ("truncated" in str(e.value)) or ("corrupt" in str(e.value))


@pytest.mark.parametrize("suffix", [".png", ".jpg", ".tif", ".exr"])
def test_garbage_files_are_refused_by_name(tmp_path, suffix):
    p = tmp_path / f"junk{suffix}"
    p.write_bytes(b"this is not an image at all" * 10)
    with pytest.raises(InputError) as e:
        read_image(p)
    assert e.value.path == str(p) and ("corrupt" in str(e.value) or "not a" in str(e.value))


def test_missing_and_unsupported(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_image(tmp_path / "nope.png")
    (tmp_path / "a.gif").write_bytes(b"GIF89a")
    with pytest.raises(InputError, match="unsupported image type"):
        read_header(tmp_path / "a.gif")
    with pytest.raises(InputError, match="cannot write uint16 as jpeg"):
        write_image(tmp_path / "a.jpg", np.zeros((4, 4, 3), np.uint16))


@pytest.mark.parametrize("suffix, planar", [(".tif", "contig"), (".tif", "separate"), (".png", None)])
def test_bands_reassemble_the_image(tmp_path, suffix, planar):
    import tifffile

    img = _ramp16(50, 37, 3)
    p = tmp_path / f"a{suffix}"
    if suffix == ".tif":
        tifffile.imwrite(
            p,
            img if planar == "contig" else np.moveaxis(img, -1, 0),
            photometric="rgb",
            planarconfig=planar,
            rowsperstrip=7,
            compression="zlib",
        )
    else:
        write_image(p, img)
    bands = list(iter_bands(p, 16))
    assert [r0 for r0, _ in bands] == [0, 16, 32, 48] and bands[-1][1].shape == (2, 37, 3)
    np.testing.assert_array_equal(np.concatenate([b for _, b in bands]), img)
    assert bands[0][1].dtype == np.uint16


def test_bands_of_a_corrupt_tiff_strip_name_the_file(tmp_path):
    img = _ramp16(64, 40, 3)
    p = write_image(tmp_path / "a.tif", img)
    import tifffile

    with tifffile.TiffFile(p) as tf:
        off, n = tf.pages[0].dataoffsets[0], tf.pages[0].databytecounts[0]
    d = bytearray(p.read_bytes())
    d[off : off + n] = b"\x00" * n  # the first strip's compressed data destroyed, sizes intact
    p.write_bytes(bytes(d))
    with pytest.raises(InputError) as e:
        list(iter_bands(p, 16))
    assert e.value.path == str(p) and "corrupt TIFF" in e.value.message
