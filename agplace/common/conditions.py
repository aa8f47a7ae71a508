"""Names that training, evaluation and the benchmarks' reports share, kept below all of them so that none
imports another for them (a report reader then loads without torch or Lightning): the sensor conditions a
ground model is run under, the test-time symmetry sets and the label of re-ranked rows."""

from __future__ import annotations

DROPS = ("none", "image", "lidar")
"""Sensor conditions by name: full sensors, the camera failed, the LiDAR failed
(:func:`agplace.models.ground.drop_image`, :func:`agplace.models.ground.drop_lidar`)."""

N_DIHEDRAL = 8
"""The symmetries of the square (four turns, each optionally mirrored) that tiles and north-up clouds are
augmented with and described under (:func:`agplace.data.datasets.dihedral_tile`)."""

TTA_SYMMETRIES = {"none": (0,), "dihedral": tuple(range(N_DIHEDRAL))}
"""Test-time symmetry sets by name: none, or the 8 symmetries of the square."""

RERANKED = "rerank-geometric"
"""The ``method`` of a metrics row re-ranked by the geometric check (:mod:`agplace.evaluation.rerank`)."""

RERANK_SUFFIX = "+rr"
"""What the text table's sensors column adds for a re-ranked row."""

FUSED = "fused-geometric"
"""The ``method`` of a metrics row ranked by the model's and the geometric floor's scores together
(:mod:`agplace.evaluation.fusion`)."""

FUSED_SUFFIX = "+geo"
"""What the text table's sensors column adds for a fused row."""

METHOD_SUFFIXES = {RERANKED: RERANK_SUFFIX, FUSED: FUSED_SUFFIX}
"""A metrics row's ``method`` -> the suffix its sensors (and its cell key) carry; a plain row has none."""


def method_suffix(row: dict) -> str:
    """The suffix of a metrics row's sensors: ``+rr`` re-ranked, ``+geo`` fused, empty otherwise."""
    return METHOD_SUFFIXES.get(row.get("method"), "")
