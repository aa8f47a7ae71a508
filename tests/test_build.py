"""Dataset construction end to end on synthtown tiny: sources, fetcher faults, resume, secrets, verify."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import itertools
import json
import math
import os
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import cv2
import mercantile
import numpy as np
import pytest

from agplace.common import provenance
from agplace.data.io import decode_image
from datasets_tools.build import BuildConfig, build, grid_points
from datasets_tools.cli import main as cli_main
from datasets_tools.fetch import Fetcher, FetchPolicy, RateLimiter, SourceUnreachable
from datasets_tools.readers import read_frames
from datasets_tools.sources import GoogleStaticSource, LocalSource, WMSSource, XYZSource
from datasets_tools.tiles import crop_centered, local_tile_reader
from datasets_tools.verify import verify

SECRET = "SECRET-KEY-7f3a9c"
FAST = FetchPolicy(concurrency=4, rate=0, retries=3, timeout=1.0, backoff=0.05, max_backoff=0.2)
# For servers that render each answer (WMS GetMap, the Static API): the test server crops and encodes in this
# process, so on a busy machine an answer can take longer than FAST's 1 s stall timeout; the timeout is not
# what these tests check.
RENDERED = dataclasses.replace(FAST, timeout=30.0)


class FaultServer:
    """Serves a tile pyramid at /<maptype>/<z>/<x>/<y>.png and a fake Google Static API at /staticmap,
    with scripted faults per path: each path maps to a list of actions consumed one per request
    ('429', '500', 'stall', 'truncate', '404', '403'); an empty list means serve normally."""

    def __init__(self, tiles: Path, margin: int = 30) -> None:
        self.tiles = tiles
        self.margin = margin
        self.faults: dict[str, list[str]] = {}
        self.always: dict[str, str] = {}
        self.log: list[tuple[float, str, str]] = []  # (time, path, query)
        self.wms_checks: list[tuple[float, float, int]] = []  # (m/px in x, m/px in y, zoom) per GetMap
        self.refuse: list[dict] = []  # Static API requests whose parameters include one of these -> 403
        self.in_flight = 0
        self.max_in_flight = 0
        self.lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *a):  # quiet
                pass

            def do_GET(self):
                url = urlparse(self.path)
                with outer.lock:
                    outer.log.append((time.monotonic(), url.path, url.query))
                    outer.in_flight += 1
                    outer.max_in_flight = max(outer.max_in_flight, outer.in_flight)
                    todo = outer.faults.get(url.path, [])
                    action = todo.pop(0) if todo else outer.always.get(url.path)
                    q = {k: v[0] for k, v in parse_qs(url.query).items()}
                    if any(all(q.get(k) == v for k, v in r.items()) for r in outer.refuse):
                        action = "403"
                try:
                    outer.handle(self, url, action)
                finally:
                    with outer.lock:
                        outer.in_flight -= 1

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/{{maptype}}/{{z}}/{{x}}/{{y}}.png"

    def body(self, url) -> bytes | None:
        if url.path == "/staticmap":
            q = {k: v[0] for k, v in parse_qs(url.query).items()}
            lat, lon = (float(v) for v in q["center"].split(","))
            w, h = (int(v) for v in q["size"].split("x"))
            big = crop_centered(lat, lon, int(q["zoom"]), h, local_tile_reader(self.tiles / q["maptype"]))
            img = big[:, (h - w) // 2:(h - w) // 2 + w].copy()
            img[-self.margin + 5:] = (255, 0, 255)  # the "logo band"
            return cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()
        if url.path == "/wms":
            q = {k: v[0] for k, v in parse_qs(url.query).items()}
            assert (q["SERVICE"], q["VERSION"], q["REQUEST"], q["CRS"]) == ("WMS", "1.3.0", "GetMap", "EPSG:3857")
            minx, miny, maxx, maxy = (float(v) for v in q["BBOX"].split(","))
            w, h = int(q["WIDTH"]), int(q["HEIGHT"])
            zoom = round(math.log2(2 * math.pi * 6378137.0 / ((maxx - minx) / w) / 256))
            self.wms_checks.append(((maxx - minx) / w, (maxy - miny) / h, zoom))
            lon, lat = mercantile.lnglat((minx + maxx) / 2, (miny + maxy) / 2)
            img = crop_centered(lat, lon, zoom, w, local_tile_reader(self.tiles / q["LAYERS"]))
            return cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()
        path = self.tiles / url.path.lstrip("/")
        return path.read_bytes() if path.is_file() else None

    def handle(self, h: BaseHTTPRequestHandler, url, action) -> None:
        if action in ("429", "500", "404", "403"):
            h.send_response(int(action))
            if action == "429":
                h.send_header("Retry-After", "1")
            h.send_header("Content-Length", "0")
            h.end_headers()
            return
        if action == "stall":
            time.sleep(2.5)
        data = self.body(url)
        if data is None:
            h.send_error(404)
            return
        if action == "truncate":
            data = data[: len(data) // 2]
        h.send_response(200)
        h.send_header("Content-Type", "image/png")
        h.send_header("Content-Length", str(len(data)))
        h.end_headers()
        with contextlib.suppress(BrokenPipeError):
            h.wfile.write(data)

    def times(self, path: str) -> list[float]:
        return [t for t, p, _ in self.log if p == path]

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture()
def server(synthtown_tiny: Path):
    s = FaultServer(synthtown_tiny / "tiles")
    yield s
    s.close()


@pytest.fixture(scope="module")
def frames(synthtown_tiny: Path):
    return read_frames("synthtown", synthtown_tiny)


def _digest(root: Path, skip=(".tile-cache",)) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file() and not any(part in skip for part in p.relative_to(root).parts)}


def _cfg(root: Path, out: Path, **kw) -> BuildConfig:
    return BuildConfig(dataset="synthtown", root=root, out=out, maptypes=["satellite", "roadmap"], **kw)


def test_local_and_xyz_builds_identical(synthtown_tiny, frames, server, tmp_path):
    local = LocalSource(20, 320, synthtown_tiny / "tiles")
    r1 = build(_cfg(synthtown_tiny, tmp_path / "local", grid_stride=25.0), frames, local, FAST, None, progress=False)
    xyz = XYZSource(20, 320, server.url(), "agplace-tests/1.0")
    r2 = build(_cfg(synthtown_tiny, tmp_path / "xyz", grid_stride=25.0), frames, xyz, FAST, tmp_path / "cache",
               progress=False)
    assert r1.frames == r2.frames == len(frames.frames) and not r1.missing and not r2.missing
    a, b = _digest(tmp_path / "local"), _digest(tmp_path / "xyz")
    a.pop("meta.json"), b.pop("meta.json")
    assert a.keys() == b.keys() and len(a) > 400
    # the tiles' pixels are identical; their bytes differ only in the provenance chunk, which names the source
    for name in a:
        if name.endswith(".png"):
            pa, pb = (cv2.imread(str(tmp_path / d / name)) for d in ("local", "xyz"))
            assert pa is not None and (pa == pb).all(), name
            assert provenance.read(tmp_path / "local" / name)["source"] == "local"
            assert provenance.read(tmp_path / "xyz" / name)["source"] == "xyz"
        else:
            assert a[name] == b[name], name
    # the manifest follows the contract and the split is per sequence, 85 % train first
    with (tmp_path / "xyz/manifest.csv").open() as f:
        rows = list(csv.DictReader(f))
    for col in ("seq", "frame", "split", "timestamp", "lat", "lon", "alt", "yaw", "utm_e", "utm_n", "utm_zone",
                "image", "lidar", "aerial_satellite", "aerial_roadmap"):
        assert col in rows[0]
    for seq in {r["seq"] for r in rows}:
        splits = [r["split"] for r in rows if r["seq"] == seq]
        n_train = int(len(splits) * 0.85)
        assert splits == ["train"] * n_train + ["test"] * (len(splits) - n_train)
    meta = json.loads((tmp_path / "xyz/meta.json").read_text())
    assert meta["tile_source"]["user_agent"] == "agplace-tests/1.0" and meta["zoom"] == 20
    assert meta["metres_per_pixel"] == pytest.approx(156543.03392 * np.cos(np.radians(48.995)) / 2**20, rel=1e-4)
    # every request carried the identifying User-Agent is implied by the server serving them; tiles are centred:
    f0 = frames.frames[0]
    tile = cv2.cvtColor(cv2.imread(str(tmp_path / "xyz" / rows[0]["aerial_satellite"])), cv2.COLOR_BGR2RGB)
    ref = crop_centered(f0.lat, f0.lon, 20, 320, local_tile_reader(synthtown_tiny / "tiles/satellite"))
    assert (tile == ref).all()
    assert verify(tmp_path / "xyz", progress=False).problems == []


def test_wms_source(synthtown_tiny, frames, server, tmp_path):
    """GetMap in EPSG:3857 with the zoom's pixel size; the tiles equal the XYZ crops of the same centre."""
    src = WMSSource(20, 320, f"http://127.0.0.1:{server.port}/wms", layers="{maptype}")
    sub = type(frames)(frames.frames[:12], [])
    rep = build(_cfg(synthtown_tiny, tmp_path / "w"), sub, src, RENDERED, tmp_path / "wc", progress=False)
    assert not rep.missing and len(server.wms_checks) == 24
    px = 2 * math.pi * 6378137.0 / (256 * 2**20)
    assert all(abs(a - px) < 1e-5 and abs(b - px) < 1e-5 and z == 20 for a, b, z in server.wms_checks)  # BBOX in mm
    f0 = sub.frames[0]
    tile = cv2.cvtColor(cv2.imread(str(tmp_path / f"w/aerial/roadmap/{f0.seq}/{f0.frame:010d}.png")), cv2.COLOR_BGR2RGB)
    assert (tile == crop_centered(f0.lat, f0.lon, 20, 320, local_tile_reader(synthtown_tiny / "tiles/roadmap"))).all()


def test_grid_database(frames, synthtown_tiny, tmp_path):
    pts = grid_points(frames.frames, 25.0, 50.0)
    e = [f.utm_e for f in frames.frames]
    n = [f.utm_n for f in frames.frames]
    cols = {p["col"] for p in pts}
    rows = {p["row"] for p in pts}
    assert len(pts) == len(cols) * len(rows)
    assert min(p["utm_e"] for p in pts) == pytest.approx(min(e) - 50.0)
    assert max(p["utm_e"] for p in pts) >= max(e) + 50.0 - 25.0 and max(p["utm_n"] for p in pts) == pytest.approx(
        max(n) + 50.0)
    assert all(abs(a["utm_e"] - b["utm_e"]) == pytest.approx(25.0) for a, b in itertools.pairwise(pts) if a["row"] == b["row"])


def test_fetcher_faults(synthtown_tiny, frames, server, tmp_path):
    """429 + Retry-After, 500 then success, a stall past the timeout, a truncated PNG, and a 404."""
    src = XYZSource(20, 320, server.url(), "agplace-tests/1.0")
    f0 = frames.frames[0]
    reqs = src.requests_for(f0.lat, f0.lon, "satellite")
    assert len(reqs) >= 4
    paths = [urlparse(r.url).path for r in reqs]
    server.faults = {paths[0]: ["429"], paths[1]: ["500", "500"], paths[2]: ["stall"], paths[3]: ["truncate"]}
    fetcher = Fetcher(src, tmp_path / "cache", FAST, progress=False)
    ok, failed = fetcher.fetch(reqs)
    assert not failed and len(ok) == len(reqs)
    t429 = server.times(paths[0])
    assert len(t429) == 2 and t429[1] - t429[0] >= 0.9  # waited for Retry-After: 1
    assert len(server.times(paths[1])) == 3 and len(server.times(paths[3])) == 2
    assert len(server.times(paths[2])) == 2  # the stalled one timed out and was retried
    for r in reqs:
        assert decode_image(ok[r.key].read_bytes()) is not None
    assert fetcher.stats["retries"] == 5
    # 404 is not retried and is reported missing; the frames needing that tile are left out
    server.always = {paths[0]: "404"}
    out = tmp_path / "ds"
    rep = build(_cfg(synthtown_tiny, out), frames, src, FAST, tmp_path / "cache2", progress=False)
    assert len(server.times(paths[0])) == 3  # 2 before + exactly one 404
    assert rep.missing and ("satellite", f0.seq, str(f0.frame)) in rep.missing
    with (out / "failures.csv").open() as f:
        fails = list(csv.DictReader(f))
    assert fails and fails[0]["status"] == "404" and fails[0]["attempts"] == "1"
    with (out / "manifest.csv").open() as f:
        listed = {(r["seq"], int(r["frame"])) for r in csv.DictReader(f)}
    assert (f0.seq, f0.frame) not in listed and len(listed) == len(frames.frames) - len(
        {(s, fr) for m, s, fr in rep.missing})


def test_concurrency_and_rate_limit(synthtown_tiny, frames, server, tmp_path):
    src = XYZSource(20, 320, server.url(), "agplace-tests/1.0")
    reqs = [r for f in frames.frames[:40] for r in src.requests_for(f.lat, f.lon, "roadmap")]
    Fetcher(src, tmp_path / "c", FetchPolicy(concurrency=2, rate=0, timeout=5), progress=False).fetch(reqs)
    assert 1 <= server.max_in_flight <= 2
    limiter = RateLimiter(20.0)
    t0 = time.monotonic()
    for _ in range(11):
        limiter.wait()
    assert time.monotonic() - t0 >= 0.5 - 1e-3  # 10 intervals of 1/20 s


def test_dead_server_gives_up(synthtown_tiny, frames, tmp_path):
    src = XYZSource(20, 320, "http://127.0.0.1:9/{maptype}/{z}/{x}/{y}.png", "agplace-tests/1.0")
    reqs = [r for f in frames.frames[:60] for r in src.requests_for(f.lat, f.lon, "satellite")]
    policy = FetchPolicy(concurrency=4, retries=1, timeout=0.5, backoff=0.01, give_up_after=10)
    with pytest.raises(SourceUnreachable, match="in a row failed"):
        Fetcher(src, tmp_path / "c", policy, progress=False).fetch(reqs)


def _grep_tree(root: Path, needle: str) -> list[str]:
    return [str(p) for p in root.rglob("*") if p.is_file() and needle.encode() in p.read_bytes()]


def test_google_source_logo_and_secret(synthtown_tiny, frames, server, tmp_path, monkeypatch, capsys, caplog):
    monkeypatch.setenv("GOOGLE_MAPS_API_KEY", SECRET)
    src = GoogleStaticSource(20, 320, endpoint=f"http://127.0.0.1:{server.port}/staticmap", margin=30)
    sub = type(frames)(frames.frames[:30], [])
    f0 = sub.frames[0]
    bad = dict(src.requests_for(sub.frames[1].lat, sub.frames[1].lon, "roadmap")[0].params)
    server.refuse = [{"center": bad["center"], "maptype": "roadmap"}]  # refused with 403: never retried
    out, cache = tmp_path / "g", tmp_path / "gcache"
    rep = build(_cfg(synthtown_tiny, out), sub, src, RENDERED, cache, progress=False)
    assert rep.missing == [("roadmap", sub.frames[1].seq, str(sub.frames[1].frame))]
    assert all(SECRET in q for _, p, q in server.log if p == "/staticmap")  # the key was sent...
    assert _grep_tree(out, SECRET) == [] and _grep_tree(cache, SECRET) == []  # ...and written nowhere
    captured = capsys.readouterr()
    assert SECRET not in captured.out + captured.err + caplog.text
    assert "key=" not in (out / "meta.json").read_text()
    # the logo band is cut off: the tile equals the XYZ crop of the same centre
    tile = cv2.cvtColor(cv2.imread(str(out / f"aerial/satellite/{f0.seq}/{f0.frame:010d}.png")), cv2.COLOR_BGR2RGB)
    ref = crop_centered(f0.lat, f0.lon, 20, 320, local_tile_reader(synthtown_tiny / "tiles/satellite"))
    assert (tile == ref).all()
    # a connection error's message (requests quotes the full URL) is not passed on either
    dead = GoogleStaticSource(20, 320, endpoint="http://127.0.0.1:9/staticmap")
    _, failed = Fetcher(dead, None, FetchPolicy(retries=0, timeout=0.5), progress=False).fetch(
        dead.requests_for(f0.lat, f0.lon, "satellite"))
    assert failed and SECRET not in failed[0].error and "connection error" in failed[0].error


def test_killed_build_resumes_byte_identical(synthtown_tiny, server, tmp_path):
    env = dict(os.environ, SOURCE_DATE_EPOCH="1700000000", PYTHONUNBUFFERED="1")
    base = [sys.executable, "-m", "datasets_tools", "build", "--dataset", "synthtown", "--root", str(synthtown_tiny),
            "--source", "xyz", "--url", server.url(), "--user-agent", "agplace-tests/1.0", "--quiet"]
    ref, out = tmp_path / "ref", tmp_path / "resumed"
    subprocess.run(base + ["--out", str(ref), "--rate", "0"], check=True, env=env, capture_output=True)
    proc = subprocess.Popen(base + ["--out", str(out), "--rate", "60"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not any((out / "aerial/satellite").rglob("*.png")):
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    assert not (out / "manifest.csv").exists()  # it really stopped midway
    # leave damage behind as a crash might: a truncated cached tile
    cached = sorted((out / ".tile-cache").rglob("*.img"))
    assert cached
    cached[0].write_bytes(cached[0].read_bytes()[:100])
    subprocess.run(base + ["--out", str(out), "--rate", "0"], check=True, env=env, capture_output=True)
    assert _digest(out) == _digest(ref)


def test_missing_tiles_exit_code_and_verify(synthtown_tiny, server, tmp_path):
    f = read_frames("synthtown", synthtown_tiny).frames[0]
    t = mercantile.tile(f.lon, f.lat, 20)
    server.always = {f"/roadmap/20/{t.x}/{t.y}.png": "404"}
    args = ["build", "--dataset", "synthtown", "--root", str(synthtown_tiny), "--out", str(tmp_path / "d"),
            "--source", "xyz", "--url", server.url(), "--user-agent", "agplace-tests/1.0", "--rate", "0", "--quiet"]
    assert cli_main(args) == 1
    assert cli_main(args + ["--allow-missing"]) == 0
    assert cli_main(["verify", str(tmp_path / "d")]) == 0
    # damage: a truncated tile and a missing raw image are both reported
    with (tmp_path / "d/manifest.csv").open() as fh:
        row = next(csv.DictReader(fh))
    tile = tmp_path / "d" / row["aerial_satellite"]
    tile.write_bytes(tile.read_bytes()[:200])
    rep = verify(tmp_path / "d", progress=False)
    assert any(str(tile) in p and "not decodable" in p for p in rep.problems)
    assert cli_main(["verify", str(tmp_path / "d")]) == 1
    # a gridded dataset damaged in the manifest and the grid: the tiles read ahead on threads give the same
    # report (problems and files opened, in order) as reading each where it is checked
    server.always = {}
    g = tmp_path / "g"
    assert cli_main(args[:6] + [str(g)] + args[7:] + ["--grid", "50"]) == 0
    rows = list(csv.DictReader((g / "manifest.csv").open()))
    (g / rows[3]["aerial_roadmap"]).unlink()
    (g / rows[0]["aerial_satellite"]).write_bytes(b"")
    grid = list(csv.DictReader((g / "aerial_grid.csv").open()))
    (g / grid[1]["aerial_satellite"]).write_bytes(b"\x89PNG not a png")
    reports = [verify(g, progress=False, threads=n) for n in (1, 3)]
    assert reports[0].problems == reports[1].problems and reports[0].checked == reports[1].checked
    assert len(reports[0].checked) > 4 * len(rows) > 0 and len(reports[0].problems) == 3
    assert any(rows[3]["aerial_roadmap"] in p and "missing" in p for p in reports[1].problems)
    assert any(rows[0]["aerial_satellite"] in p and "not decodable" in p for p in reports[1].problems)
    assert any(grid[1]["aerial_satellite"] in p and "not decodable" in p for p in reports[1].problems)


def test_cli_input_errors(synthtown_tiny, tmp_path, capsys):
    base = ["build", "--dataset", "synthtown", "--root", str(synthtown_tiny), "--out", str(tmp_path / "x")]
    assert cli_main(base + ["--source", "xyz", "--url", "http://127.0.0.1:1/{z}/{x}/{y}.png"]) == 2
    assert "user-agent" in capsys.readouterr().err.lower()
    assert cli_main(base + ["--source", "local", "--tiles", str(tmp_path / "nope")]) == 2
    assert "tile folder not found" in capsys.readouterr().err
    monkey_env = os.environ.pop("GOOGLE_MAPS_API_KEY", None)
    try:
        assert cli_main(base + ["--source", "google"]) == 2
        assert "GOOGLE_MAPS_API_KEY" in capsys.readouterr().err
    finally:
        if monkey_env is not None:
            os.environ["GOOGLE_MAPS_API_KEY"] = monkey_env
