"""``python -m datasets_tools synthtown``: generate a synthetic town and print what it holds."""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

from agplace.common.memory import hold_freed_memory

from .generate import DEFAULT_LAT, DEFAULT_LON, SynthtownConfig, SynthtownError, generate
from .nuisances import CLEAN, REALISM, Nuisances
from .presets import PRESETS


def add_parser(sub: argparse._SubParsersAction) -> None:
    sizes = "; ".join(f"{p.name}: ~{p.extent_m:.0f} m square, {p.n_sequences} drives of ~{p.route_m:.0f} m, "
                      f"camera {p.image_size[0]}x{p.image_size[1]}, {p.lidar_beams}-beam LiDAR"
                      for p in PRESETS.values())
    p = sub.add_parser(
        "synthtown",
        help="generate the built-in synthetic town (KITTI-360 raw layout + XYZ tile pyramids)",
        description=(
            "Generate a procedural town, drive through it and render camera images, LiDAR scans, "
            "poses/OXTS/calibration in the KITTI-360 raw layout, satellite and road-map XYZ tile pyramids "
            "(tiles/<style>/{z}/{x}/{y}.png), world.geojson and a preview PNG per sequence. "
            "Deterministic for a seed. A rerun with the same parameters reuses the finished town; an "
            f"interrupted run resumes. Presets: {sizes}."),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--preset", choices=sorted(PRESETS), default="tiny", help="size of the town and sensors")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    p.add_argument("--lat", type=float, default=DEFAULT_LAT, help="latitude of the town centre")
    p.add_argument("--lon", type=float, default=DEFAULT_LON, help="longitude of the town centre")
    p.add_argument("--gnss-noise", type=float, default=0.0, metavar="METRES",
                   help="std. dev. of noise added to the OXTS lat/lon, independent per frame (poses.txt stays exact)")
    g = p.add_argument_group(
        "nuisances of real data",
        "each off unless given; --realism turns every one on at its default strength (in brackets), and an "
        "option given beside it sets that one (datasets_tools/synthtown/nuisances.py, docs/datasets.md)")
    g.add_argument("--realism", action="store_true", help="every nuisance below at its default strength")
    for flag, name, kind, meta, text in _NUISANCE_OPTIONS:
        g.add_argument(flag, dest=name, type=kind, default=argparse.SUPPRESS, metavar=meta,
                       help=f"{text} [{getattr(REALISM, name)}]")
    p.add_argument("--force", action="store_true", help="replace a town made with other parameters in --out")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="processes rendering frames and tiles (the output does not depend on it)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


_NUISANCE_OPTIONS = (
    ("--gnss-bias", "gnss_bias_m", float, "METRES", "std. dev. per axis of each drive's constant GNSS bias"),
    ("--gnss-walk", "gnss_walk_m", float, "METRES",
     "std. dev. per axis of the slowly varying GNSS error (Gauss-Markov)"),
    ("--gnss-tau", "gnss_tau_s", float, "SECONDS", "correlation time of the GNSS and heading errors"),
    ("--gnss-heading", "gnss_heading_deg", float, "DEGREES", "std. dev. of the GNSS heading error"),
    ("--misregistration", "misregistration_m", float, "METRES",
     "RMS displacement of each map type's tiles from the truth (a smooth field per map type)"),
    ("--off-nadir", "off_nadir_deg", float, "DEGREES",
     "largest view angle of the satellite's capture strips (each strip's drawn from a third of it up to it)"),
    ("--changed-buildings", "changed_buildings", float, "FRACTION",
     "buildings that differ between the aerial capture and the drives (half demolished, half built since)"),
    ("--foliage", "foliage", float, "F", "how far the capture's season differs (thinner crowns, dry grass; 0-1)"),
    ("--traffic", "cars_per_km", float, "PER_KM", "moving cars per km of road during the drives (not in the tiles)"),
    ("--pedestrians", "people_per_km", float, "PER_KM", "walking pedestrians per km of road during the drives"),
    ("--exposure", "exposure_ev", float, "EV", "std. dev. of the camera's exposure drift along a drive"),
    ("--white-balance", "white_balance", float, "SD", "std. dev. of each colour channel's log gain drift"),
    ("--tile-jpeg", "tile_jpeg_quality", int, "QUALITY", "satellite tiles through JPEG at this quality (0: PNG)"),
)


def nuisances_from_args(args: argparse.Namespace) -> Nuisances:
    """The town's :class:`Nuisances`: REALISM's with ``--realism``, else none, each given option set over
    them; a bad value is a ValueError naming the option."""
    base = REALISM if args.realism else CLEAN
    values = {name: getattr(args, name) for _, name, *_ in _NUISANCE_OPTIONS if hasattr(args, name)}
    try:
        return replace(base, **values)
    except ValueError as e:
        flags = {name: flag for flag, name, *_ in _NUISANCE_OPTIONS}
        named = next((flags[n] for n in flags if n in str(e)), "a nuisance option")
        raise ValueError(f"{named}: {e}") from None


def print_summary(out: Path, s: dict) -> None:
    print(f"synthtown '{s['params']['preset']}' (seed {s['params']['seed']}) in {out}"
          + (" [reused: already complete]" if s.get("reused") else ""))
    w = s["world"]
    print(f"  world: {w['extent_m']:.0f} m square, {w['roads']} road segments, {w['buildings']} buildings, "
          f"{w['trees']} trees, {w['parks']} parks, {w['plazas']} plazas")
    for q in s["sequences"]:
        print(f"  {q['name']}: {q['frames']} frames, {q['length_m'] / 1000:.2f} km, {q['lighting']['name']}")
    t = s["tiles"]
    per = ", ".join(f"z{z}: {n}" for z, n in t["per_style"].items())
    print(f"  total: {s['frames']} frames, {s['km_driven']:.2f} km driven; tiles per style ({', '.join(t['styles'])}): "
          f"{per}")
    nz = s["params"].get("nuisances")
    print("  nuisances: " + (", ".join(f"{k} {v}" for k, v in nz.items()) if nz else "none (exact world)"))
    print(f"  previews: {out / 'previews'}")
    if "timings" in s:
        tm = s["timings"]
        print(f"  time: {tm['total_s']:.1f} s (world {tm['world_s']:.1f} s, drives {tm['drives_s']:.1f} s, "
              f"tiles {tm['tiles_s']:.1f} s)")


def run(args: argparse.Namespace) -> int:
    try:
        nuisances = nuisances_from_args(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cfg = SynthtownConfig(preset=args.preset, seed=args.seed, lat=args.lat, lon=args.lon,
                          gnss_noise_m=args.gnss_noise, nuisances=nuisances)
    hold_freed_memory()  # this process renders too when --workers is 1 (the pool's workers hold theirs)
    try:
        summary = generate(args.out, cfg, progress=not args.quiet and sys.stderr.isatty(), force=args.force,
                           workers=args.workers)
    except SynthtownError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print_summary(args.out, summary)
    return 0
