"""``verify --alignment`` recovers the offsets synthtown injects (issue 28, part 3): the track window and the
sub-cell peak (``datasets_tools.verify``), the injected offsets themselves
(``datasets_tools.synthtown.offsets``), checked by independent routes, and the recovery on tiny towns
with a GNSS error and with a misregistered road map."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import mercantile
import numpy as np
import pytest
import utm

from datasets_tools.cli import main as dt_main
from datasets_tools.readers import kitti360
from datasets_tools.synthtown import generate
from datasets_tools.synthtown.nuisances import Nuisances
from datasets_tools.synthtown.offsets import injected_offsets
from datasets_tools.verify import alignment, subcell_peaks, track_peaks

GNSS = Nuisances(gnss_bias_m=1.0, gnss_walk_m=1.5)
MISREGISTERED = Nuisances(misregistration_m=2.0)


def test_a_subcell_peak_is_the_vertex_of_a_parabola():
    """A paraboloid peaking between cells is found to 1e-9; a peak on the border stays on its cell; each
    surface of a batch has its own peak."""
    u, v = np.meshgrid(np.arange(9.0), np.arange(9.0), indexing="ij")
    centres = [(3.3, 5.8), (4.0, 4.0), (6.45, 1.6)]
    surf = np.stack([-(u - a) ** 2 - 2 * (v - b) ** 2 for a, b in centres])
    pu, pv = subcell_peaks(surf)
    assert np.allclose(np.c_[pu, pv], centres, atol=1e-9)
    edge = -((u - 0.2) ** 2) - (v - 8.4) ** 2  # the argmax (0, 8) lies on the border on both axes
    eu, ev = subcell_peaks(edge[None])
    assert (eu[0], ev[0]) == (0.0, 8.0)
    flat = np.zeros((1, 5, 5))
    flat[0, 2, 2] = 1.0
    assert tuple(np.c_[subcell_peaks(flat)][0]) == (2.0, 2.0)  # neighbours equal: the vertex is the cell


def test_track_peaks_sum_the_frames_within_the_window():
    """Against a direct loop: each frame's window holds the frames within track_m / 2 of it; 0 is the frame
    alone; chunks do not change the answer."""
    rng = np.random.default_rng(0)
    surf = rng.normal(size=(40, 7, 7)).astype(np.float32)
    dist = np.cumsum(rng.uniform(0.0, 3.0, 40))
    for track in (0.0, 5.0, 12.5, 1e6):
        got = track_peaks(surf, dist, track, chunk=7)
        want = subcell_peaks(np.stack([surf[np.abs(dist - d) <= track / 2 + 1e-12].sum(axis=0, dtype=np.float64)
                                       for d in dist]))
        assert np.allclose(got, want, atol=1e-9)
    assert np.allclose(track_peaks(surf, dist, 0.0), subcell_peaks(surf.astype(np.float64)))
    with pytest.raises(ValueError, match="track_m must be >= 0"):
        track_peaks(surf, dist, -1.0)


@pytest.fixture(scope="module")
def gnss_town(synthtown_tiny_config, tmp_path_factory) -> tuple[Path, Path]:
    return _town(tmp_path_factory, replace(synthtown_tiny_config, nuisances=GNSS), "gnss")


@pytest.fixture(scope="module")
def misregistered_town(synthtown_tiny_config, tmp_path_factory) -> tuple[Path, Path]:
    return _town(tmp_path_factory, replace(synthtown_tiny_config, nuisances=MISREGISTERED), "misregistered")


def _town(tmp_path_factory, cfg, name: str) -> tuple[Path, Path]:
    """A tiny town with ``cfg``'s nuisances and its road-map dataset (zoom 20, 320 px, as ag_tiny's)."""
    base = tmp_path_factory.mktemp(name)
    town, ag = base / "town", base / "ag"
    generate(town, cfg, progress=False, workers=2)
    assert dt_main(["build", "--dataset", "synthtown", "--root", str(town), "--out", str(ag), "--source", "local",
                    "--tiles", str(town / "tiles"), "--maptypes", "roadmap", "--zoom", "20", "--size", "320",
                    "--rate", "0", "--quiet"]) == 0
    return town, ag


def test_a_clean_town_injects_nothing(synthtown_tiny):
    off = injected_offsets(synthtown_tiny)
    assert len(off) > 100 and max(np.hypot(*np.array(list(off.values())).T)) < 1e-6


def test_the_injected_gnss_error_is_the_utm_difference_of_oxts_and_poses(gnss_town):
    """By another route: the two readers' positions through the utm package, in one zone (the grid's
    convergence here turns the vector by under a degree: 2 cm of a 2.5 m error)."""
    town, _ = gnss_town
    off = injected_offsets(town)
    truth = {(r.seq, r.frame): r for r in kitti360.read(town, prefer="poses", check_files=False).frames}
    gnss = {(r.seq, r.frame): r for r in kitti360.read(town, prefer="oxts", check_files=False).frames}
    zone = utm.from_latlon(next(iter(truth.values())).lat, next(iter(truth.values())).lon)[2:]
    diffs = []
    for key, (e, n) in off.items():
        te, tn = utm.from_latlon(truth[key].lat, truth[key].lon, *zone)[:2]
        ge, gn = utm.from_latlon(gnss[key].lat, gnss[key].lon, *zone)[:2]
        diffs.append(np.hypot(te - ge - e, tn - gn - n))
    mags = np.hypot(*np.array(list(off.values())).T)
    assert len(off) == len(truth) and np.median(mags) > 0.5 and max(diffs) < 0.03 + 0.01 * mags.max()


def test_the_injected_misregistration_is_how_far_the_tiles_moved(misregistered_town, synthtown_tiny):
    """The misregistered road map's z20 tile under a frame against the clean town's same tile (phase
    correlation with a Hann window: the content's shift in pixels, with the tile's metres per pixel) is the
    injected offset, within 0.15 m, where GNSS is exact; tiles too plain to correlate (a response under
    0.3) are left out."""
    town, _ = misregistered_town
    off = injected_offsets(town)
    keys = sorted(off)[:: max(1, len(off) // 24)]
    truth = {(r.seq, r.frame): r for r in kitti360.read(town, prefer="poses", check_files=False).frames}
    errs, mags = [], []
    for key in keys:
        r = truth[key]
        t = mercantile.tile(r.lon, r.lat, 20)
        rel = Path("tiles/roadmap/20") / str(t.x) / f"{t.y}.png"
        a = cv2.cvtColor(cv2.imread(str(synthtown_tiny / rel)), cv2.COLOR_BGR2GRAY).astype(np.float32)
        b = cv2.cvtColor(cv2.imread(str(town / rel)), cv2.COLOR_BGR2GRAY).astype(np.float32)
        (sx, sy), response = cv2.phaseCorrelate(a, b, window=cv2.createHanningWindow(a.shape[::-1], cv2.CV_32F))
        if response < 0.3:
            continue
        b_ = mercantile.xy_bounds(t)
        mpp = (b_.right - b_.left) / 256 * np.cos(np.radians(r.lat))
        errs.append(np.hypot(sx * mpp - off[key][0], -sy * mpp - off[key][1]))
        mags.append(np.hypot(*off[key]))
    assert len(errs) >= 10 and np.median(mags) > 0.8 and np.median(errs) < 0.15


@pytest.mark.parametrize("which", ["gnss", "misregistered"])
def test_alignment_recovers_the_injected_offsets(which, gnss_town, misregistered_town, tmp_path):
    """Per frame, the check's offset over its track window against the injected one: the median error is a
    fraction of the offsets, below the frames' own best shifts' at the 90th percentile; the CSV holds
    every placed frame."""
    town, ag = gnss_town if which == "gnss" else misregistered_town
    off = injected_offsets(town)
    rep = alignment(ag, progress=False, min_frames=1)
    found = np.array([(o.east, o.north) for s in rep.sequences for o in s.offsets])
    raw = np.array([(o.raw_east, o.raw_north) for s in rep.sequences for o in s.offsets])
    inj = np.array([off[(s.seq, o.frame)] for s in rep.sequences for o in s.offsets])
    err, raw_err = np.hypot(*(found - inj).T), np.hypot(*(raw - inj).T)
    print(which, np.median(np.hypot(*inj.T)), np.median(err), np.percentile(err, 90), np.percentile(raw_err, 90))
    assert len(found) > 60 and np.median(np.hypot(*inj.T)) > 0.8
    assert np.median(err) < 0.35 and np.percentile(err, 90) <= np.percentile(raw_err, 90)
    csv = tmp_path / "offsets.csv"
    assert dt_main(["verify", str(ag), "--alignment", "--no-raw", "--offsets-csv", str(csv)]) in (0, 1)
    lines = csv.read_text().splitlines()
    assert lines[0] == "seq,frame,east_m,north_m,raw_east_m,raw_north_m,ncc" and len(lines) == len(found) + 1


def test_a_negative_track_window_is_refused(ag_tiny, capsys):
    with pytest.raises(ValueError, match="track_m must be >= 0"):
        alignment(ag_tiny, progress=False, track_m=-5)
    assert dt_main(["verify", str(ag_tiny), "--alignment", "--no-raw", "--track-window", "-5"]) == 1
    assert "track_m must be >= 0" in capsys.readouterr().out


def _position_errors(town: Path, ag: Path) -> np.ndarray:
    """[frames] metres between each manifest position and the frame's true (poses.txt) position."""
    import csv as csv_mod

    truth = {(r.seq, r.frame): r for r in kitti360.read(town, prefer="poses", check_files=False).frames}
    out = []
    for row in csv_mod.DictReader((ag / "manifest.csv").open()):
        t = truth[(row["seq"], int(row["frame"]))]
        out.append(np.hypot(float(row["utm_e"]) - t.utm_e, float(row["utm_n"]) - t.utm_n))
    return np.array(out)


def test_a_build_with_the_offsets_puts_the_frames_where_they_are(gnss_town, tmp_path, capsys):
    """verify --alignment --offsets-csv, then build --position-offsets: the positions move to within a
    fraction of the GNSS error of the truth, every tile is cut there (the check finds ~0 offsets), and
    meta.json records the file; a rebuild without it is refused as another build."""
    town, ag = gnss_town
    csv_path = tmp_path / "offsets.csv"
    dt_main(["verify", str(ag), "--alignment", "--no-raw", "--offsets-csv", str(csv_path)])
    fixed = tmp_path / "fixed"
    args = ["build", "--dataset", "synthtown", "--root", str(town), "--out", str(fixed), "--source", "local",
            "--tiles", str(town / "tiles"), "--maptypes", "roadmap", "--zoom", "20", "--size", "320", "--rate", "0",
            "--quiet"]
    capsys.readouterr()
    assert dt_main([*args, "--position-offsets", str(csv_path)]) == 0
    assert "position offsets:" in capsys.readouterr().out
    before, after = _position_errors(town, ag), _position_errors(town, fixed)
    print(np.median(before), np.median(after), np.percentile(after, 90))
    assert np.median(before) > 0.8 and np.median(after) < 0.4 * np.median(before)
    params = json.loads((fixed / "meta.json").read_text())["fingerprint"]["params"]
    assert params["position_offsets"]["file"] == "offsets.csv" and len(params["position_offsets"]["sha256"]) == 64
    rep = alignment(fixed, progress=False, min_frames=1)
    assert all(s.median_m < 0.4 for s in rep.sequences if s.frames >= 20)
    assert dt_main(args) == 2 and "position_offsets" in capsys.readouterr().err  # another build: refused


def test_bad_position_offsets_are_refused_naming_the_file_and_line(tmp_path, synthtown_tiny):
    from datasets_tools.position_offsets import apply_offsets, read_offsets

    bad = tmp_path / "off.csv"
    for text, match in (("seq,frame,east\n", "no column east_m, north_m"), ("seq,frame,east_m,north_m\n", "no offsets"),
                        ("seq,frame,east_m,north_m\na,1,x,0\n", r"off.csv:2: .* must be numbers"),
                        ("seq,frame,east_m,north_m\na,1,nan,0\n", r"off.csv:2: .* not finite"),
                        ("seq,frame,east_m,north_m\na,1,0,0\na,1,1,1\n", r"off.csv:3: frame a/1 listed twice")):
        bad.write_text(text)
        with pytest.raises(ValueError, match=match):
            read_offsets(bad)
    with pytest.raises(ValueError, match="cannot read"):
        read_offsets(tmp_path / "nowhere.csv")
    # interpolation between listed frames, held at the ends; a drive not listed stays
    result = kitti360.read(synthtown_tiny, check_files=False)
    seqs = sorted({f.seq for f in result.frames})
    bad.write_text(f"seq,frame,east_m,north_m\n{seqs[0]},10,2.0,0.0\n{seqs[0]},20,4.0,-2.0\nnope,1,0,0\n")
    moved, summary = apply_offsets(result, read_offsets(bad))
    assert summary.listed == 2 and summary.unused_sequences == ["nope"] and summary.unmoved_sequences == seqs[1:]
    old = {(f.seq, f.frame): f for f in result.frames}
    for f in moved.frames:
        o = old[(f.seq, f.frame)]
        want = (0.0, 0.0) if f.seq != seqs[0] else (2.0, 0.0) if f.frame <= 10 else (
            (4.0, -2.0) if f.frame >= 20 else (2.0 + 0.2 * (f.frame - 10), -0.2 * (f.frame - 10)))
        # east/north offsets seen in UTM: the grid's north is 0.4 degrees off true north here
        assert (f.utm_e - o.utm_e, f.utm_n - o.utm_n) == pytest.approx(want, abs=0.05)
