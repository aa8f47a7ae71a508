"""``python -m datasets_tools``: the dataset construction commands.

    synthtown    generate the built-in synthetic town (KITTI-360 raw layout + XYZ tile pyramids)
    build        raw driving log + tile source -> aerial-ground dataset (manifest.csv, meta.json, aerial/)
    verify       check an aerial-ground dataset; non-zero exit on problems
    serve-tiles  serve a local tile pyramid over HTTP on 127.0.0.1 (for the xyz source)
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

from agplace.common.files import disk_full

from . import __version__
from .synthtown import cli as synthtown_cli

NETWORK_RATE = 10.0
"""Requests per second to a network tile source unless ``--rate`` says otherwise."""

EPILOG_BUILD = """\
exit status: 0 done; 1 tiles missing (see failures.csv; rerun to resume, or --allow-missing); 2 bad input
(an --out that is, lies inside or holds --root or --tiles included), an --out holding another build's
dataset (see --force), or another build writing into --out.
"""


def _reader_option(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        return key, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return key, value


class _SourceGroup:
    """The argument group of one tile source, as its :meth:`TileSource.add_arguments` sees it.

    A flag an earlier source already added (``--user-agent``, ``--attribution``) is not added again
    (argparse would refuse it): it must have the same flags, default and type here, its help gains this
    source's, and this group's description says where it is listed. ``shared`` maps each flag added so
    far to (its action, the keywords it was declared with, {help text: the sources giving it})."""

    _SAME = ("default", "type", "action", "nargs", "choices", "dest", "required")

    def __init__(self, group, source: str, shared: dict[str, tuple]) -> None:
        self.group = group
        self.source = source
        self.shared = shared

    def add_argument(self, *flags: str, **kwargs) -> argparse.Action:
        known = next((self.shared[f] for f in flags if f in self.shared), None)
        if known is None:
            action = self.group.add_argument(*flags, **kwargs)
            entry = (action, kwargs, {kwargs.get("help", ""): [self.source]})
            self.shared.update(dict.fromkeys(flags, entry))
            return action
        action, declared, helps = known
        if set(flags) != set(action.option_strings) or any(kwargs.get(k) != declared.get(k) for k in self._SAME):
            raise ValueError(f"tile source {self.source!r} declares {'/'.join(flags)} {kwargs} unlike the source "
                             f"that declared it first ({'/'.join(action.option_strings)} {declared})")
        helps.setdefault(kwargs.get("help", ""), []).append(self.source)
        action.help = "; ".join(f"{'/'.join(names)}: {text}" for text, names in helps.items())
        note = f"also {action.option_strings[0]} (listed under source {next(iter(helps.values()))[0]})"
        self.group.description = f"{self.group.description}\n{note}" if self.group.description else note
        return action


def _add_source_options(p: argparse.ArgumentParser) -> None:
    """One argument group per registered tile source, titled with its name, holding its options."""
    from .sources import SOURCES

    shared: dict = {}
    for name, cls in SOURCES.items():
        group = p.add_argument_group(f"source {name}", cls.cli_help or None)
        cls.add_arguments(_SourceGroup(group, name, shared))


def _add_build(sub) -> None:
    from .readers import READERS
    from .sources import SOURCES

    p = sub.add_parser(
        "build", help="raw driving log + tile source -> aerial-ground dataset",
        description="Pair every ground frame of a raw driving log with north-up aerial tiles centred on its GNSS "
                    "position. Writes manifest.csv, meta.json and aerial/<maptype>/<seq>/<frame>.png into --out; "
                    "resumable (tiles already written are kept, source tiles are cached).",
        epilog=EPILOG_BUILD, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True, choices=sorted(READERS), help="raw log format")
    p.add_argument("--root", type=Path, required=True, help="raw dataset root")
    p.add_argument("--out", type=Path, required=True, help="output dataset folder")
    p.add_argument("--source", required=True, choices=sorted(SOURCES), help="tile source (options: below)")
    p.add_argument("--maptypes", default="satellite,roadmap", help="comma-separated map types (default: %(default)s)")
    p.add_argument("--zoom", type=int, default=20, help="web-map zoom level (default: %(default)s)")
    p.add_argument("--size", type=int, default=320, help="tile side in pixels (default: %(default)s)")
    p.add_argument("--sequences", nargs="+", help="only these sequences (default: all)")
    p.add_argument("--train-ratio", type=float, default=0.85,
                   help="per sequence, this first fraction of frames is train, the rest test (default: %(default)s)")
    p.add_argument("--split", default="ratio", metavar="ratio|NAME",
                   help="ratio: --train-ratio per sequence (default); NAME: a split of whole sequences that the log's "
                        "release defines, offered by its reader (nuscenes: official = v1.0-trainval train, "
                        "v1.0-test test, as the AGPlace paper; train-val = the devkit's 700 train / 150 val scenes)")
    p.add_argument("--every", type=int, default=1, help="keep every N-th frame of each sequence")
    p.add_argument("--grid", type=float, metavar="STRIDE_M",
                   help="also a database of tiles on a regular metric grid over the drives (aerial_grid.csv)")
    p.add_argument("--grid-margin", type=float, default=50.0, help="metres around the drives for --grid")
    p.add_argument("--position-offsets", type=Path, default=None, metavar="CSV",
                   help="move each frame's position by its offset first (seq,frame,east_m,north_m; what verify "
                        "--alignment --offsets-csv writes): tiles are cut where the LiDAR fits them; frames not "
                        "listed take their drive's interpolated offset (docs/datasets.md)")
    p.add_argument("--allow-missing", action="store_true", help="exit 0 even when some tiles could not be fetched")
    p.add_argument("--dry-run", action="store_true",
                   help="only plan: read the frames, lay out the grid, list the crops and the distinct source "
                        "requests (tiles) they need, count what --out and the cache already hold, and print "
                        "the summary; fetches nothing, writes nothing")
    p.add_argument("--force", action="store_true",
                   help="rebuild an --out holding a dataset built with other parameters (source, tiles, map types, "
                        "zoom, size, every, frames, split, grid): rewrite the tiles that differ, remove the ones "
                        "not listed (files no build wrote are left); without it such a rebuild is refused")
    p.add_argument("--reader-opt", type=_reader_option, action="append", default=[], metavar="KEY=VALUE",
                   help="option for the dataset reader (e.g. camera=CAM_FRONT, version=v1.0-mini, tolerance_s=0.05; "
                        "nuscenes: camera=panorama panorama_height=192 lidar_sweeps=10, see docs/datasets.md)")
    p.add_argument("--workers", type=int, default=0,
                   help="threads making the reader's ground files, e.g. nuScenes panoramas (default: one per core, "
                        "up to 8)")
    g = p.add_argument_group("fetching")
    g.add_argument("--cache", type=Path, help="tile cache folder (default: OUT/.tile-cache)")
    g.add_argument("--concurrency", type=int, default=4, help="parallel requests (default: %(default)s)")
    g.add_argument("--rate", type=float, default=None,
                   help=f"requests per second, 0 = unlimited (default: {NETWORK_RATE:g} for a network source, "
                        "unlimited for --source local, which reads files)")
    g.add_argument("--retries", type=int, default=5, help="retries per request (default: %(default)s)")
    g.add_argument("--timeout", type=float, default=20.0, help="seconds per request (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_source_options(p)
    p.set_defaults(func=_run_build)


def _make_source(args):
    """The ``--source`` chosen, from its own options, for ``--zoom`` and ``--size``."""
    from .sources import SOURCES

    return SOURCES.lookup(args.source).from_args(args, args.zoom, args.size)


def _run_build(args) -> int:
    from agplace.common.files import FolderLocked

    from .build import BuildConfig, BuildError, build, check_folders
    from .fetch import FetchPolicy, SourceUnreachable
    from .readers import read_frames

    progress = not args.quiet and sys.stderr.isatty()
    try:
        source = _make_source(args)
        maptypes = [m.strip() for m in args.maptypes.split(",") if m.strip()]
        offsets = None
        if args.position_offsets is not None:
            from .position_offsets import read_offsets

            offsets = read_offsets(args.position_offsets)
        cfg = BuildConfig(dataset=args.dataset, root=args.root, out=args.out, maptypes=maptypes, zoom=args.zoom,
                          size=args.size, train_ratio=args.train_ratio, split=args.split, every=args.every,
                          grid_stride=args.grid, grid_margin=args.grid_margin, allow_missing=args.allow_missing,
                          force=args.force, workers=args.workers,
                          position_offsets=offsets.describe() if offsets else None)
        check_folders(cfg, source)  # before the log is read: refused whatever it holds
        result = read_frames(args.dataset, args.root, args.sequences, **dict(args.reader_opt))
        print(f"{args.dataset} at {args.root}: {result.summary()}")
        if offsets is not None:
            from .position_offsets import apply_offsets

            result, moved = apply_offsets(result, offsets)
            print(moved.text())
        if args.dry_run:
            from .plan import plan_build

            print(plan_build(cfg, result, source, args.cache or args.out / ".tile-cache").summary())
            return 0
        rate = args.rate if args.rate is not None else 0.0 if args.source == "local" else NETWORK_RATE
        policy = FetchPolicy(concurrency=args.concurrency, rate=rate, retries=args.retries, timeout=args.timeout)
        report = build(cfg, result, source, policy, args.cache or args.out / ".tile-cache", progress=progress)
    except (BuildError, ValueError, FileNotFoundError, FolderLocked) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except SourceUnreachable as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    st = report.fetch_stats
    print(f"{args.out}: {report.frames} frames ({report.train} train, {report.test} test) x {len(maptypes)} map types; "
          f"tiles written {report.written}, kept {report.reused}"
          + (f", removed {report.removed}" if report.removed else "")
          + (f"; ground files made {report.derived_written}, kept {report.derived_reused}"
             + (f", {report.derived_failed} frames without theirs" if report.derived_failed else "")
             if report.derived_written or report.derived_reused or report.derived_failed else "")
          + f"; source requests fetched {st.get('fetched', 0)}, "
          f"cached {st.get('cached', 0)}, retried {st.get('retries', 0)}, failed {st.get('failed', 0)}"
          + (f"; grid {report.grid_points} points" if report.grid_points else ""))
    if report.missing:
        print(f"{len(report.missing)} tiles missing: see {args.out / 'failures.csv'}"
              + ("" if args.allow_missing else "; rerun to resume, or pass --allow-missing"), file=sys.stderr)
        return 0 if args.allow_missing else 1
    return 0


def _add_verify(sub) -> None:
    from .verify import SHIFT_PENALTY, TRACK_M

    p = sub.add_parser("verify", help="check an aerial-ground dataset (non-zero exit on problems)",
                       description="Check that every file the manifest lists is present and decodable, that "
                                   "meta.json and manifest.csv follow the schema and that coordinates are plausible; "
                                   "with --alignment, also that each LiDAR scan fits its own tile.")
    p.add_argument("out", type=Path, help="dataset folder (holding manifest.csv and meta.json)")
    p.add_argument("--no-raw", action="store_true", help="do not open the raw camera and LiDAR files")
    p.add_argument("--max-problems", type=int, default=50, help="how many problems to print")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="threads reading and decoding the tiles ahead of the checks (default: the CPU's cores, "
                        "at most 4; the report does not depend on it)")
    a = p.add_argument_group(
        "alignment", "--alignment also matches each frame's LiDAR scan (a raster of the points 1-6 m above the "
                     "ground, north-up with the manifest's yaw) against its own tile with the geometric "
                     "baseline's shift search (agplace.baselines.geometric) and reports, per sequence, the "
                     "median and 90th percentile of the best shift: how far GNSS + tile are from where the "
                     "LiDAR says the vehicle is. A sequence whose median exceeds --max-offset is a problem; "
                     "one with fewer than --min-frames placed frames is reported as not judged. Each frame's "
                     "offset is the peak of the NCC surfaces summed over --track-window metres of its drive "
                     "(GNSS errors and tile misregistration vary slowly; one frame's false peaks do not).")
    a.add_argument("--alignment", action="store_true", help="run the LiDAR-to-tile alignment check")
    a.add_argument("--search", type=float, default=8.0, metavar="M",
                   help="shift search, +- metres east and north (default: %(default)s)")
    a.add_argument("--max-offset", type=float, default=2.0, metavar="M",
                   help="flag sequences whose median offset exceeds this many metres (default: %(default)s)")
    a.add_argument("--maptype", default=None,
                   help="tiles to align against (default: roadmap when the dataset has it, else satellite)")
    a.add_argument("--every", type=int, default=1, metavar="N", help="only every N-th frame of each sequence")
    a.add_argument("--min-frames", type=int, default=10, metavar="N",
                   help="sequences with fewer placed frames are not judged: said, never flagged (default: "
                        "%(default)s)")
    a.add_argument("--track-window", type=float, default=TRACK_M, metavar="M",
                   help="each frame's offset sums the NCC surfaces of the frames within this many metres of track "
                        "around it; 0: each frame alone (default: %(default)s)")
    a.add_argument("--shift-penalty", type=float, default=SHIFT_PENALTY, metavar="NCC",
                   help="NCC per metre of shift taken off each frame's surface before the sum: a prior for small "
                        "offsets against look-alike placements metres away; 0: none (default: %(default)s)")
    a.add_argument("--offsets-csv", type=Path, default=None, metavar="FILE",
                   help="also write every placed frame's offset (seq,frame,east_m,north_m, the frame's own best "
                        "shift and NCC) to FILE")
    a.add_argument("--downsample", type=int, default=2, metavar="N",
                   help="raster cell = N tile pixels (default: %(default)s)")
    a.add_argument("--min-structure", type=float, default=30.0, metavar="M",
                   help="frames with fewer metres of occupied raster cells (open fields, parks) are left out "
                        "(default: %(default)s)")
    a.add_argument("--lidar-offset", default="auto", metavar="auto|none|FWD,LEFT",
                   help="the LiDAR's position relative to the GNSS: auto (a KITTI-360 layout's calibration), none, "
                        "or metres forward,left (default: %(default)s)")
    p.set_defaults(func=_run_verify)


def _run_verify(args) -> int:
    from agplace.common.files import atomic_write_text

    from .verify import alignment, verify

    progress = sys.stderr.isatty()
    if args.threads is not None and args.threads < 1:
        print(f"error: --threads {args.threads}: must be at least 1", file=sys.stderr)
        return 2
    rep = verify(args.out, check_raw=not args.no_raw, progress=progress, threads=args.threads)
    if args.alignment:
        try:
            offset = args.lidar_offset
            if offset not in ("auto", "none"):
                offset = [float(v) for v in offset.split(",")]
                if len(offset) != 2:
                    raise ValueError(f"--lidar-offset {args.lidar_offset}: expected auto, none or FWD,LEFT")
            al = alignment(args.out, search_m=args.search, max_median_m=args.max_offset, maptype=args.maptype,
                           downsample=args.downsample, every=args.every, min_structure_m=args.min_structure,
                           lidar_to_vehicle=offset, progress=progress, min_frames=args.min_frames,
                           track_m=args.track_window, shift_penalty=args.shift_penalty)
        except (ValueError, OSError) as e:  # agplace's DatasetError names the file
            rep.add(f"alignment: {e}")
        else:
            print(al.text())
            if args.offsets_csv is not None:
                try:
                    atomic_write_text(args.offsets_csv, al.offsets_csv())
                except OSError as e:
                    rep.add(f"{args.offsets_csv}: cannot write the offsets: {e}")
                else:
                    print(f"offsets of {sum(s.frames for s in al.sequences)} frames written to {args.offsets_csv}")
            for s in al.unjudged:
                rep.warnings.append(f"{args.out}: sequence {s.seq}: {s.frames} frames placed ({s.low_structure} with "
                                    f"too little structure), fewer than --min-frames {args.min_frames}: too few to "
                                    "judge its alignment")
            for s in al.flagged:
                rep.add(f"{args.out}: sequence {s.seq}: median offset {s.median_m:.2f} m between the LiDAR and its "
                        f"own {al.maptype} tiles exceeds {args.max_offset:g} m (GNSS, heading or tiles off?)")
    for msg in rep.warnings:
        print(f"warning: {msg}")
    for msg in rep.problems[: args.max_problems]:
        print(msg)
    if len(rep.problems) > args.max_problems:
        print(f"... and {len(rep.problems) - args.max_problems} more")
    print(f"{args.out}: {rep.rows} frames, {rep.files_checked} files checked, {len(rep.problems)} problems")
    return 1 if rep.problems else 0


def _add_serve(sub) -> None:
    p = sub.add_parser("serve-tiles", help="serve a local tile pyramid on 127.0.0.1 (for --source xyz)",
                       description="Serve DIR/<maptype>/{z}/{x}/{y}.png at http://127.0.0.1:PORT/<maptype>/{z}/{x}/{y}.png "
                                   "until interrupted.")
    p.add_argument("dir", type=Path, help="folder holding one pyramid per map type (e.g. a synthtown's tiles/)")
    p.add_argument("--port", type=int, default=8077, help="port; 0 picks a free one (default: %(default)s)")
    p.add_argument("--port-file", type=Path, help="write the port number here once listening")
    p.add_argument("--verbose", action="store_true", help="log every request")
    p.set_defaults(func=_run_serve)


def _run_serve(args) -> int:
    from agplace.common.files import atomic_write_text

    from .serve import make_server

    try:
        server = make_server(args.dir, args.port, quiet=not args.verbose)
    except (FileNotFoundError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    port = server.server_address[1]
    print(f"serving {args.dir} at http://127.0.0.1:{port}/<maptype>/{{z}}/{{x}}/{{y}}.png", flush=True)
    if args.port_file:
        atomic_write_text(args.port_file, f"{port}\n")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0


def build_parser(prog: str = "python -m datasets_tools") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Build aerial-ground place-recognition datasets: raw driving logs + aerial tiles.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    synthtown_cli.add_parser(sub)
    _add_build(sub)
    _add_verify(sub)
    _add_serve(sub)
    for p in sub.choices.values():  # an unknown option is the subcommand's error, with its own usage
        p.set_defaults(_parser=p)
    return parser


def cli() -> None:
    """The ``agplace-data`` console script."""
    sys.exit(main(prog="agplace-data"))


def main(argv: list[str] | None = None, prog: str = "python -m datasets_tools") -> int:
    """Run a subcommand; a full disk is one ``error:`` line and exit status 1 (a failure at run time:
    everything written so far is kept, and a rerun of a build carries on from it)."""
    parser = build_parser(prog)
    args, extra = parser.parse_known_args(argv)
    if extra:
        getattr(args, "_parser", parser).error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return args.func(args)
    except OSError as e:
        if not disk_full(e):
            raise
        print(f"error: {disk_full(e)}; run `datasets_tools {args.command}` again to carry on", file=sys.stderr)
        return 1
