"""Camera image files: how a manifest row's image is stored, by name (the ``image_format`` column).

- ``""`` (empty, and every manifest written before the column): an ordinary image file, decoded as it is
  stored (colour, or grey repeated into three channels);
- ``bayer_<pattern>``: a single-channel raw Bayer mosaic, demosaiced to RGB when loaded
  (:func:`agplace.data.io.demosaic`). The pattern is the colour order of the sensor's top-left 2 x 2 cell,
  row by row: ``rggb`` = R G / G B, ``gbrg`` = G B / R G, and so on (the naming of the RobotCar SDK and of
  colour_demosaicing).

The reader that finds the images records the format, since it knows the camera: Oxford RobotCar's raw
images are Bayer mosaics, ``gbrg`` for the Bumblebee stereo cameras (``stereo/left|centre|right``) and
``rggb`` for the Grasshopper mono cameras (``mono_left|right|rear``), as the SDK's ``image.py`` demosaics
them. A file's suffix says nothing of this (both are ``.png``).
"""

from __future__ import annotations

BAYER_PATTERNS = ("rggb", "bggr", "grbg", "gbrg")
IMAGE_FORMATS = ("", *(f"bayer_{p}" for p in BAYER_PATTERNS))


def bayer_format(pattern: str) -> str:
    """The ``image_format`` of a Bayer pattern (``gbrg`` -> ``bayer_gbrg``)."""
    if pattern not in BAYER_PATTERNS:
        raise ValueError(f"unknown Bayer pattern {pattern!r}; one of {', '.join(BAYER_PATTERNS)}")
    return f"bayer_{pattern}"


def check_image_format(text: str) -> str:
    """``text`` if it is a known ``image_format``, else ValueError listing them."""
    if text not in IMAGE_FORMATS:
        raise ValueError(f"unknown image_format {text!r}; known: '' (as stored), {', '.join(IMAGE_FORMATS[1:])}")
    return text


def bayer_pattern(image_format: str) -> str | None:
    """The Bayer pattern of an ``image_format`` (None for an image stored as it is shown)."""
    check_image_format(image_format)
    return image_format[len("bayer_"):] if image_format else None
