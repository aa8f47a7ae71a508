"""``datasets_tools serve-tiles``: serve a local ``<maptype>/{z}/{x}/{y}.png`` pyramid over HTTP on
127.0.0.1, so the ``xyz`` source (fetcher, retries, cache) runs for real against synthtown's tiles."""

from __future__ import annotations

import re
import threading
from functools import partial
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

_TILE = re.compile(r"^/(?P<maptype>[A-Za-z0-9_-]+)/(?P<z>\d+)/(?P<x>\d+)/(?P<y>\d+)\.png$")


class TileHandler(BaseHTTPRequestHandler):
    """GET /<maptype>/<z>/<x>/<y>.png -> the file, 404 when absent; nothing else is served."""

    def __init__(self, *args, root: Path, quiet: bool = True, **kwargs) -> None:
        self.root = root
        self.quiet = quiet
        super().__init__(*args, **kwargs)

    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        m = _TILE.match(self.path.split("?", 1)[0])
        path = self.root / m["maptype"] / m["z"] / m["x"] / f"{m['y']}.png" if m else None
        if path is None or not path.is_file():
            self.send_error(404, "no such tile")
            return
        data = path.read_bytes()
        self.send_response(200)
        self.send_header("Content-Type", "image/png")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def log_message(self, fmt: str, *args) -> None:
        if not self.quiet:
            super().log_message(fmt, *args)


def make_server(root: Path | str, port: int = 0, quiet: bool = True) -> ThreadingHTTPServer:
    """A threaded tile server bound to 127.0.0.1:``port`` (0 = any free port; see ``server_address``)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: tile folder not found")
    server = ThreadingHTTPServer(("127.0.0.1", port), partial(TileHandler, root=root, quiet=quiet))
    server.daemon_threads = True
    return server


def serve_in_thread(root: Path | str, port: int = 0) -> tuple[ThreadingHTTPServer, threading.Thread]:
    server = make_server(root, port)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    return server, thread
