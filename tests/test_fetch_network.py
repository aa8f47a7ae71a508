"""Fetching survives a real network: bodies cut off mid-transfer are retried like timeouts, and a
malformed URL template or endpoint is refused before the first request."""

from __future__ import annotations

import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np
import pytest

from datasets_tools.cli import main as cli_main
from datasets_tools.fetch import Fetcher, FetchPolicy
from datasets_tools.sources import GoogleStaticSource, WMSSource, XYZSource

FAST = FetchPolicy(concurrency=2, rate=0, retries=3, timeout=2.0, backoff=0.01, max_backoff=0.05)
PNG = cv2.imencode(".png", np.random.default_rng(0).integers(0, 255, (256, 256, 3), dtype=np.uint8))[1].tobytes()


class CuttingServer:
    """Serves one PNG at every path; ``faults[path]`` lists what to do on the next requests: 'cut' (full
    Content-Length, half the body, connection closed), 'chunked' (a chunked body closed before its last
    chunk), 'gzip' (Content-Encoding gzip on bytes that are not gzip)."""

    def __init__(self) -> None:
        self.faults: dict[str, list[str]] = {}
        self.hits: list[str] = []
        self.lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *a):
                pass

            def do_GET(self):
                with outer.lock:
                    outer.hits.append(self.path)
                    todo = outer.faults.get(self.path, [])
                    action = todo.pop(0) if todo else None
                self.send_response(200)
                self.send_header("Content-Type", "image/png")
                if action == "chunked":
                    self.send_header("Transfer-Encoding", "chunked")
                    self.end_headers()
                    half = PNG[: len(PNG) // 2]
                    self.wfile.write(f"{len(half):x}\r\n".encode() + half + b"\r\n")
                elif action == "gzip":
                    self.send_header("Content-Encoding", "gzip")
                    self.send_header("Content-Length", str(len(PNG)))
                    self.end_headers()
                    self.wfile.write(PNG)
                    return
                else:
                    self.send_header("Content-Length", str(len(PNG)))
                    self.end_headers()
                    self.wfile.write(PNG if action is None else PNG[: len(PNG) // 2])
                    if action is None:
                        return
                self.wfile.flush()
                self.connection.shutdown(socket.SHUT_RDWR)
                self.close_connection = True

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture()
def cutting():
    s = CuttingServer()
    yield s
    s.close()


def test_bodies_cut_short_are_retried(cutting, tmp_path):
    src = XYZSource(20, 320, f"http://127.0.0.1:{cutting.port}/{{maptype}}/{{z}}/{{x}}/{{y}}.png", "agplace-tests/1.0")
    reqs = src.requests_for(48.995, 8.42, "satellite")
    assert len(reqs) >= 3
    paths = [r.url.split(str(cutting.port), 1)[1] for r in reqs]
    cutting.faults = {paths[0]: ["cut", "cut"], paths[1]: ["chunked"], paths[2]: ["gzip"]}
    fetcher = Fetcher(src, tmp_path / "cache", FAST, progress=False)
    ok, failed = fetcher.fetch(reqs)
    assert failed == [] and len(ok) == len(reqs)
    assert [cutting.hits.count(p) for p in paths[:3]] == [3, 2, 2]
    assert fetcher.stats["retries"] == 4
    assert all(ok[r.key].read_bytes() == PNG for r in reqs)


def test_a_body_cut_every_time_fails_after_the_retries(cutting, tmp_path):
    src = XYZSource(20, 320, f"http://127.0.0.1:{cutting.port}/{{z}}/{{x}}/{{y}}.png", "agplace-tests/1.0")
    req = src.requests_for(48.995, 8.42, "satellite")[0]
    cutting.faults = {req.url.split(str(cutting.port), 1)[1]: ["cut"] * 10}
    _, failed = Fetcher(src, tmp_path / "cache", FAST, progress=False).fetch([req])
    assert len(failed) == 1 and failed[0].attempts == FAST.retries + 1 and "incomplete" in failed[0].error


@pytest.mark.parametrize("template, says", [
    ("http://127.0.0.1:{port}/{{z}}/{{x}}/{{y}}/{{style}}.png", "unknown placeholder"),
    ("http://127.0.0.1:{port}/{{z}}/{{x}}/{{y}}.png?v={{", "not a valid template"),
    ("http://127.0.0.1:{port}/{{z}}/{{x}}/{{y}}.png?v={{0}}", "unknown placeholder"),
    ("127.0.0.1:{port}/{{z}}/{{x}}/{{y}}.png", "absolute http(s) URL"),
    ("http:///{{z}}/{{x}}/{{y}}.png", "absolute http(s) URL"),
    ("http://127.0.0.1:{port}x/{{z}}/{{x}}/{{y}}.png", "not a valid URL"),
])
def test_malformed_url_template_is_refused_before_any_request(template, says, cutting, synthtown_tiny, tmp_path,
                                                                capsys):
    url = template.format(port=cutting.port)
    args = ["build", "--dataset", "synthtown", "--root", str(synthtown_tiny), "--out", str(tmp_path / "d"),
            "--source", "xyz", "--url", url, "--user-agent", "agplace-tests/1.0", "--rate", "0", "--quiet"]
    assert cli_main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and says in err, err
    assert cutting.hits == []


def test_malformed_google_and_wms_endpoints_are_refused(monkeypatch):
    monkeypatch.setenv("GOOGLE_MAPS_API_KEY", "k")
    with pytest.raises(ValueError, match="--google-endpoint"):
        GoogleStaticSource(20, 320, endpoint="maps.googleapis.com/maps/api/staticmap")
    with pytest.raises(ValueError, match="--wms-url"):
        WMSSource(20, 320, "ftp://example.org/wms", layers="ortho")
    with pytest.raises(ValueError, match="--layers"):
        WMSSource(20, 320, "https://example.org/wms", layers="{kind}")
    t0 = time.monotonic()
    WMSSource(20, 320, "https://example.org/wms", layers="{maptype}")  # fine, and no request is made
    assert time.monotonic() - t0 < 1.0
