import numpy as np
import pytest
from scipy import ndimage

from robot.capture.blur import BlurFilterConfig, laplacian_variance


def _textured(seed: int, size=(90, 160)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = ndimage.zoom(rng.random((size[0] // 6, size[1] // 6)), 6, order=0)[: size[0], : size[1]]
    return (np.repeat(img[..., None], 3, axis=2) * 255).astype(np.uint8)


def _motion_blur(img: np.ndarray, length: int = 9) -> np.ndarray:
    kernel = np.ones((1, length, 1)) / length
    return ndimage.convolve(img.astype(float), kernel, mode="reflect").astype(np.uint8)


def test_blurred_images_score_lower():
    sharp = _textured(0)
    assert laplacian_variance(_motion_blur(sharp)) < 0.5 * laplacian_variance(sharp)
    assert laplacian_variance(np.full((20, 20, 3), 128, np.uint8)) == 0.0
    # float images in [0, 1] score like their uint8 version
    assert laplacian_variance(sharp / 255.0) == pytest.approx(laplacian_variance(sharp), rel=1e-6)


def test_relative_filter_rejects_exactly_the_blurred_frames():
    frames = [_textured(i) for i in range(10)]
    blurred = {2, 7}
    frames = [_motion_blur(f) if i in blurred else f for i, f in enumerate(frames)]
    report = BlurFilterConfig().setup()(frames)
    assert set(report.rejected) == blurred
    assert report.kept == [i for i in range(10) if i not in blurred]
    assert "2, 7" in report.summary()


def test_absolute_threshold_and_disabled_filter():
    frames = [_textured(0), _motion_blur(_textured(1))]
    scores = [laplacian_variance(f) for f in frames]
    report = BlurFilterConfig(min_variance=(scores[0] + scores[1]) / 2).setup()(frames)
    assert report.rejected == [1]
    assert BlurFilterConfig(enabled=False).setup()(frames).rejected == []
    with pytest.raises(ValueError):
        laplacian_variance(np.zeros(5))
