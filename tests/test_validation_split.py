"""The validation split that holds the test split's kinds of places: the gap left out beside each drive's
validation stretch, and the labels of places (seen the same way, only the other way, unseen) on hand-made
drives and on synthtown tiny."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from agplace.data import Frame, load_ag_dataset
from agplace.data.manifest import GAP, carve_validation
from agplace.data.places import OTHER, SAME, UNSEEN, kind_counts, place_kinds


def _drive(seq: str, n: int, step: float, y: float, yaw: float, x0: float = 0.0) -> list[Frame]:
    """n training frames ``step`` metres apart along x (east), heading ``yaw``."""
    sign = 1.0 if math.cos(yaw) >= 0 else -1.0
    return [Frame(seq, i, "train", (x0 + sign * i * step, y), Path("i.png"), None, {}, yaw) for i in range(n)]


def test_gap_leaves_out_the_same_drives_frames_next_to_validation():
    east = _drive("a", 100, 2.0, 0.0, 0.0)
    west = _drive("b", 100, 2.0, 3.0, math.pi, x0=198.0)  # the same street driven the other way
    plain = carve_validation(east + west, 0.1)
    gapped = carve_validation(east + west, 0.1, gap=25.0)
    val_a = [f for f in gapped if f.seq == "a" and f.split == "val"]
    assert [f.frame for f in val_a] == list(range(90, 100)) == [f.frame for f in plain
                                                                if f.seq == "a" and f.split == "val"]
    # drive a's frames within 25 m of its validation stretch (x 180-198): x >= 155, frames 78..89
    assert [f.frame for f in gapped if f.seq == "a" and f.split == GAP] == list(range(78, 90))
    # drive b's frames near drive a's validation stretch stay in training (the test split has such revisits)
    assert all(f.split == "train" for f in gapped if f.seq == "b" and f.xy[0] > 150)
    assert sum(f.split == "train" for f in gapped) == 200 - 20 - 24
    with pytest.raises(ValueError, match="gap must be >= 0"):
        carve_validation(east, 0.1, gap=-1.0)
    # a drive too short for the gap keeps its training frames (with a warning) instead of losing them all
    short = _drive("c", 10, 2.0, 50.0, 0.0)
    with pytest.warns(UserWarning, match="drive c: every training frame lies within the validation gap"):
        kept = carve_validation(short, 0.2, gap=25.0)
    assert [f.split for f in kept] == ["train"] * 8 + ["val"] * 2


def test_place_kinds_on_hand_made_drives():
    train = _drive("a", 50, 2.0, 0.0, 0.0)  # x 0..98 heading east
    t_xy, t_yaw = np.array([f.xy for f in train]), np.array([f.yaw for f in train])
    q_xy = np.array([[50.0, 1.0], [60.0, -2.0], [200.0, 0.0], [120.0, 0.0]])
    q_yaw = np.array([0.3, math.pi, 0.0, math.pi / 2 + 0.2])
    kinds = place_kinds(q_xy, q_yaw, t_xy, t_yaw)
    # same way; driven only the other way; 100 m away; 22 m past the end, crossing at right angles
    assert kinds.tolist() == [SAME, OTHER, UNSEEN, OTHER]
    assert kind_counts(kinds) == {SAME: 1, OTHER: 2, UNSEEN: 1}
    assert place_kinds(q_xy, np.full(4, np.nan), t_xy, t_yaw).tolist() == [SAME, SAME, UNSEEN, SAME]


def test_tiny_town_validation_with_the_gap_holds_no_place_seen_the_same_way(ag_tiny):
    """On synthtown tiny the plain validation stretch holds places its own drive's
    training frames saw the same
    way (the test split holds none); with a 25 m gap it holds none either."""
    def kinds(gap: float) -> dict[str, dict[str, int]]:
        ds = load_ag_dataset(ag_tiny, val_gap=gap)
        train = ds.split("train")
        t_xy, t_yaw = ds.xy(train), np.array([f.yaw for f in train])
        return {s: kind_counts(place_kinds(ds.xy(ds.split(s)), np.array([f.yaw for f in ds.split(s)]),
                                           t_xy, t_yaw))
                for s in ("val", "test")}

    plain, gapped = kinds(0.0), kinds(25.0)
    assert plain["val"][SAME] > 0 and gapped["val"][SAME] == 0
    assert sum(gapped["val"].values()) == sum(plain["val"].values())  # the same validation frames
