"""Tile fetching speed and build memory: tiles per second from a local tile server at several
concurrencies, and the peak memory (RSS) of a whole build, on a synthtown. Writes JSON.

    python benchmarks/tile_fetch.py [--town DIR] [--preset tiny] [--out benchmarks/results/tile_fetch.json]

The server runs in a separate process (as a real tile server would), serving synthtown's pyramid on
127.0.0.1; every run uses a fresh cache so each request really goes over HTTP.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from datasets_tools.fetch import Fetcher, FetchPolicy
from datasets_tools.readers import read_frames
from datasets_tools.sources import XYZSource
from datasets_tools.synthtown import SynthtownConfig, generate


def start_server(tiles: Path) -> tuple[subprocess.Popen, int]:
    port_file = Path(tempfile.mkdtemp()) / "port"
    proc = subprocess.Popen([sys.executable, "-m", "datasets_tools", "serve-tiles", str(tiles), "--port", "0",
                             "--port-file", str(port_file)], cwd=ROOT, stdout=subprocess.DEVNULL)
    for _ in range(300):
        if port_file.is_file() and port_file.read_text().strip():
            return proc, int(port_file.read_text())
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError("tile server did not start")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--town", type=Path, help="an existing synthtown (default: generate one in a temp folder)")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/tile_fetch.json")
    args = ap.parse_args()
    town = args.town or Path(tempfile.mkdtemp()) / "town"
    if not (town / "synthtown.json").is_file():
        generate(town, SynthtownConfig(preset=args.preset), progress=False, workers=2)
    frames = read_frames("synthtown", town).frames
    proc, port = start_server(town / "tiles")
    url = f"http://127.0.0.1:{port}/{{maptype}}/{{z}}/{{x}}/{{y}}.png"
    results = {"town": str(town), "frames": len(frames), "python": platform.python_version(),
               "machine": platform.machine(), "runs": []}
    try:
        src = XYZSource(20, 320, url, "agplace-benchmark/1.0")
        reqs = [r for m in ("satellite", "roadmap") for f in frames for r in src.requests_for(f.lat, f.lon, m)]
        unique = len({r.key for r in reqs})
        for c in args.concurrency:
            with tempfile.TemporaryDirectory() as cache:
                fetcher = Fetcher(src, Path(cache), FetchPolicy(concurrency=c, rate=0, timeout=10), progress=False)
                t0 = time.perf_counter()
                _ok, failed = fetcher.fetch(reqs)
                dt = time.perf_counter() - t0
            results["runs"].append({"concurrency": c, "tiles": unique, "seconds": dt, "tiles_per_s": unique / dt,
                                    "failed": len(failed)})
            print(f"concurrency {c:3d}: {unique} tiles in {dt:.2f} s = {unique / dt:.0f} tiles/s")
        base = results["runs"][0]["tiles_per_s"]
        for r in results["runs"]:
            r["speedup_vs_concurrency_1"] = r["tiles_per_s"] / base
        # peak memory of a whole build (frames + grid), measured in a child process
        with tempfile.TemporaryDirectory() as out:
            cmd = [sys.executable, "-m", "datasets_tools", "build", "--dataset", "synthtown", "--root", str(town),
                   "--out", out, "--source", "xyz", "--url", url, "--user-agent", "agplace-benchmark/1.0",
                   "--rate", "0", "--concurrency", "8", "--grid", "25", "--quiet"]
            t0 = time.perf_counter()
            subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
            build_s = time.perf_counter() - t0
        peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        results["build"] = {"seconds": build_s, "peak_rss_mib_children_max": peak_kib / 1024,
                            "note": "ru_maxrss over child processes: the largest of the tile server and the build"}
        print(f"build: {build_s:.1f} s, peak RSS {peak_kib / 1024:.0f} MiB")
    finally:
        proc.terminate()
        proc.wait()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
