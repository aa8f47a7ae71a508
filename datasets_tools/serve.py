"""``datasets_tools serve-tiles``: serve a local ``<maptype>/{z}/{x}/{y}.png`` pyramid over HTTP on
127.0.0.1, so the ``xyz`` source (fetcher, retries, cache) runs for real against synthtown's tiles.

Only files inside the folder are served: every path is resolved (symbolic links followed) and refused
unless it still lies under the folder. A client that hangs up before its tile is sent is one log line.
"""

from __future__ import annotations

import re
import sys
import threading
from functools import partial
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

_TILE = re.compile(r"^/(?P<maptype>[A-Za-z0-9_-]+)/(?P<z>\d+)/(?P<x>\d+)/(?P<y>\d+)\.png$")


class TileHandler(BaseHTTPRequestHandler):
    """GET /<maptype>/<z>/<x>/<y>.png -> the file, 404 when absent or outside the folder; nothing else is
    served."""

    def __init__(self, *args, root: Path, quiet: bool = True, **kwargs) -> None:
        self.root = root.resolve()
        self.quiet = quiet
        super().__init__(*args, **kwargs)

    def tile_path(self, url_path: str) -> Path | None:
        """The file a request names, resolved, or None when it is malformed, absent or leaves the folder
        (a symbolic link inside it pointing out of it)."""
        m = _TILE.match(url_path.split("?", 1)[0])
        if not m:
            return None
        path = (self.root / m["maptype"] / m["z"] / m["x"] / f"{m['y']}.png").resolve()
        if not path.is_relative_to(self.root) or not path.is_file():
            return None
        return path

    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        path = self.tile_path(self.path)
        if path is None:
            self.send_error(404, "no such tile")
            return
        data = path.read_bytes()
        try:
            self.send_response(200)
            self.send_header("Content-Type", "image/png")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
        except (BrokenPipeError, ConnectionResetError) as e:
            self.close_connection = True
            sys.stderr.write(f"serve-tiles: {self.client_address[0]}:{self.client_address[1]} disconnected before "
                             f"{self.path} was sent ({type(e).__name__})\n")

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
