"""Camera image formats (agplace.common.camera): Bayer mosaics demosaiced to RGB when loaded.

The pattern names are the RobotCar SDK's (and colour_demosaicing's): the colours of the sensor's top-left
2 x 2 cell at (0, 0), (0, 1), (1, 0), (1, 1), so ``gbrg`` is G B / R G. OpenCV names its conversions by
other pixels; these tests mosaic known colours by hand and settle which OpenCV code each pattern needs.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agplace.common.camera import BAYER_PATTERNS, IMAGE_FORMATS, bayer_format, bayer_pattern
from agplace.data.io import _BAYER_TO_RGB, SampleError, demosaic, load_rgb

PATCH = 16
COLOURS = np.array([[220, 30, 40], [30, 200, 60], [20, 50, 230], [240, 220, 30],
                    [200, 40, 210], [30, 210, 220], [250, 250, 250], [10, 10, 10],
                    [128, 64, 32], [32, 128, 64], [64, 32, 128], [90, 180, 140],
                    [180, 90, 20], [20, 160, 100], [150, 150, 40], [60, 60, 200]], np.uint8)


def patches() -> np.ndarray:
    """A 64 x 64 RGB image of 16 flat 16 x 16 patches, each its own colour."""
    img = np.zeros((4 * PATCH, 4 * PATCH, 3), np.uint8)
    for i, c in enumerate(COLOURS):
        r, q = divmod(i, 4)
        img[r * PATCH:(r + 1) * PATCH, q * PATCH:(q + 1) * PATCH] = c
    return img


def mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """What a sensor with this colour filter array records of ``rgb``: one channel, each pixel the
    colour its filter passes (pattern[0] at (0, 0), pattern[1] at (0, 1), pattern[2] at (1, 0), pattern[3]
    at (1, 1), repeated)."""
    out = np.zeros(rgb.shape[:2], rgb.dtype)
    for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        out[dy::2, dx::2] = rgb[dy::2, dx::2, "rgb".index(pattern[k])]
    return out


def interiors(img: np.ndarray, margin: int = 2) -> list[np.ndarray]:
    """Each patch's pixels at least ``margin`` from its border ([n, 3] each)."""
    return [img[r * PATCH + margin:(r + 1) * PATCH - margin, q * PATCH + margin:(q + 1) * PATCH - margin].reshape(-1, 3)
            for r in range(4) for q in range(4)]


@pytest.mark.parametrize("pattern", BAYER_PATTERNS)
def test_demosaic_recovers_the_patch_colours(pattern):
    raw = mosaic(patches(), pattern)
    rgb = demosaic(raw, pattern)
    assert rgb.shape == (64, 64, 3) and rgb.dtype == np.uint8
    for colour, inside in zip(COLOURS, interiors(rgb)):
        np.testing.assert_array_equal(inside, np.broadcast_to(colour, inside.shape))


@pytest.mark.parametrize("pattern", BAYER_PATTERNS)
def test_every_other_opencv_code_gets_the_colours_wrong(pattern):
    """The test above tells the four codes apart: each other one misreads the patches."""
    raw = mosaic(patches(), pattern)
    for other, code in _BAYER_TO_RGB.items():
        if other == pattern:
            continue
        wrong = cv2.cvtColor(raw, code)
        errors = [np.abs(inside.astype(int) - colour).max() for colour, inside in zip(COLOURS, interiors(wrong))]
        assert max(errors) > 50, (pattern, other)


def test_robotcar_patterns_through_load_rgb(tmp_path):
    """The RobotCar stereo (gbrg) and mono (rggb) mosaics written as single-channel PNGs (8 and 16 bit)
    load as the RGB image; the same file read as an ordinary image is grey."""
    rgb = patches()
    for pattern in ("gbrg", "rggb"):
        png = tmp_path / f"{pattern}.png"
        cv2.imwrite(str(png), mosaic(rgb, pattern))
        got = load_rgb(png, bayer_format(pattern))
        for colour, inside in zip(COLOURS, interiors(got)):
            np.testing.assert_array_equal(inside, np.broadcast_to(colour, inside.shape))
        grey = load_rgb(png)
        assert (grey[..., 0] == grey[..., 1]).all() and (grey[..., 1] == grey[..., 2]).all()
        deep = tmp_path / f"{pattern}16.png"
        cv2.imwrite(str(deep), mosaic(rgb.astype(np.uint16) * 257, pattern))
        np.testing.assert_array_equal(load_rgb(deep, bayer_format(pattern))[4:12, 4:12], rgb[4:12, 4:12])


def test_bad_bayer_files_and_formats(tmp_path):
    colour = tmp_path / "colour.png"
    cv2.imwrite(str(colour), patches())
    with pytest.raises(SampleError, match=r"colour.png: has 3 channels, but its manifest row says bayer_gbrg"):
        load_rgb(colour, "bayer_gbrg")
    with pytest.raises(SampleError, match=r"colour.png: unknown image_format 'bayer_xyzw'"):
        load_rgb(colour, "bayer_xyzw")
    with pytest.raises(SampleError, match="missing"):
        load_rgb(tmp_path / "none.png", "bayer_rggb")
    assert load_rgb(colour).shape == (64, 64, 3)
    assert IMAGE_FORMATS == ("", "bayer_rggb", "bayer_bggr", "bayer_grbg", "bayer_gbrg")
    assert bayer_pattern("") is None and bayer_pattern("bayer_gbrg") == "gbrg"
    with pytest.raises(ValueError, match="unknown Bayer pattern"):
        demosaic(np.zeros((4, 4), np.uint8), "rgbg")
    with pytest.raises(ValueError, match="one 8- or 16-bit channel"):
        demosaic(np.zeros((4, 4, 3), np.uint8), "rggb")
