import numpy as np
import pytest

from paintlight import metrics
from paintlight.color import srgb_to_linear
from paintlight.errors import InputError


def test_holdout_split_is_the_shared_protocol():
    train, test = metrics.holdout_split(43)
    assert test.tolist() == [2, 8, 14, 20, 26, 32, 38]
    assert len(train) == 36 and not set(train) & set(test)
    assert metrics.holdout_split(10, every=3, first=0)[1].tolist() == [0, 3, 6, 9]
    with pytest.raises(InputError):
        metrics.holdout_split(0)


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
