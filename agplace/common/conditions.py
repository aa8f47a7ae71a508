"""Names that training and evaluation share, kept below both so that neither imports the other for them:
the sensor conditions a ground model is run under and the test-time symmetry sets."""

from __future__ import annotations

DROPS = ("none", "image", "lidar")
"""Sensor conditions by name: full sensors, the camera failed, the LiDAR failed
(:func:`agplace.models.ground.drop_image`, :func:`agplace.models.ground.drop_lidar`)."""

N_DIHEDRAL = 8
"""The symmetries of the square (four turns, each optionally mirrored) that tiles and north-up clouds are
augmented with and described under (:func:`agplace.data.datasets.dihedral_tile`)."""

TTA_SYMMETRIES = {"none": (0,), "dihedral": tuple(range(N_DIHEDRAL))}
"""Test-time symmetry sets by name: none, or the 8 symmetries of the square."""
