import numpy as np
import pytest

from paintlight import metrics
from paintlight.color import linear_to_srgb, srgb_to_linear
from paintlight.errors import InputError


def test_holdout_split_is_the_shared_protocol():
    train, test = metrics.holdout_split(43)
    assert test.tolist() == [2, 8, 14, 20, 26, 32, 38]
    assert len(train) == 36 and not set(train) & set(test)
    assert metrics.holdout_split(10, every=3, first=0)[1].tolist() == [0, 3, 6, 9]
    with pytest.raises(InputError):
        metrics.holdout_split(0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.float16])
def test_srgb_encoding_is_the_standards_formula_in_float32_bit_for_bit(dtype):
    """The in-place encoder gives exactly the textbook expression, evaluated in float32."""
    rng = np.random.default_rng(5)
    edges = np.float32([0.0, 0.0031308, 1.0, 1e-30, -0.5, 1.5, np.nan])
    edges = np.concatenate([edges, np.nextafter(np.float32(0.0031308), np.float32([0.0, 1.0]))])
    x = np.concatenate([rng.normal(0.4, 0.5, 50_000), np.linspace(0.0, 0.01, 50_000), edges]).astype(dtype)
    v = np.clip(x.astype(np.float32), 0.0, 1.0)
    want = np.where(v <= 0.0031308, v * np.float32(12.92),
                    np.float32(1.055) * np.power(np.maximum(v, np.float32(0.0031308)), np.float32(1 / 2.4))
                    - np.float32(0.055)).astype(np.float32)
    got = linear_to_srgb(x.reshape(7, -1))
    assert got.dtype == np.float32 and got.shape == (7, len(x) // 7)
    np.testing.assert_array_equal(got.ravel(), want)
    assert got.ravel()[-7] == pytest.approx(1.0, abs=1e-7) and np.isnan(got.ravel()[-3])
    # and round trip through the decoder within float32 rounding
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(v[:1000])), v[:1000], atol=2e-6)
    assert linear_to_srgb(0.5).shape == () and float(linear_to_srgb(0.5)) == pytest.approx(0.735357, abs=1e-6)


def test_rms_and_psnr_in_grey_levels():
    obs = np.full((4, 5, 3), 0.5, np.float32)
    pred = obs.copy()
    # one grey level up in sRGB everywhere: 128/255 -> 129/255
    obs_s = srgb_to_linear(np.full((4, 5, 3), 128 / 255))
    pred_s = srgb_to_linear(np.full((4, 5, 3), 129 / 255))
    assert metrics.rms_grey(pred_s, obs_s, "srgb") == pytest.approx(1.0, abs=1e-3)
    assert metrics.psnr(pred_s, obs_s, "srgb") == pytest.approx(20 * np.log10(255), abs=0.01)
    assert metrics.rms_grey(pred, obs, "linear") == 0.0
    assert metrics.psnr(pred, obs, "linear") == 100.0
    # predictions above the clip are clipped before scoring
    assert metrics.rms_grey(np.full(3, 1.7), np.ones(3), "linear") == 0.0
    with pytest.raises(InputError, match="shape"):
        metrics.rms_grey(np.zeros(3), np.zeros(4))


def test_ssim_identity_and_degradation():
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 1, (32, 32, 3)).astype(np.float32)
    assert metrics.ssim(img, img) == pytest.approx(1.0)
    noisy = np.clip(img + rng.normal(0, 0.1, img.shape), 0, 1).astype(np.float32)
    worse = np.clip(img + rng.normal(0, 0.3, img.shape), 0, 1).astype(np.float32)
    s1, s2 = metrics.ssim(noisy, img), metrics.ssim(worse, img)
    assert 0 < s2 < s1 < 1
    assert metrics.ssim(img[None], img[None]) == pytest.approx(1.0)
    assert metrics.ssim(img[..., 0], img[..., 0]) == pytest.approx(1.0)
