"""``datasets_tools serve-tiles``: serve a local ``<maptype>/{z}/{x}/{y}.png`` pyramid over HTTP on
127.0.0.1, so the ``xyz`` source (fetcher, retries, cache) runs for real against synthtown's tiles.

Only files inside the folder are served: every path is resolved (symbolic links followed) and refused
unless it still lies under the folder. A request path longer than :data:`MAX_PATH` is answered 414, one the
filesystem cannot name (a segment over 255 bytes) or read 404: a bad request never ends in a traceback,
and is logged only with ``--verbose``. A client that hangs up before its tile is sent is one log line.
"""

from __future__ import annotations

import re
import sys
import threading
from functools import partial
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

MAX_PATH = 1024  # characters: far above any tile's path, far below what a file system accepts
_TILE = re.compile(r"^/(?P<maptype>[A-Za-z0-9_-]+)/(?P<z>\d+)/(?P<x>\d+)/(?P<y>\d+)\.png$")


class TileHandler(BaseHTTPRequestHandler):
    """GET /<maptype>/<z>/<x>/<y>.png -> the file, 404 when absent, unreadable or outside the folder, 414 when
    the path is over :data:`MAX_PATH`; nothing else is served."""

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
        try:  # a name the file system refuses (too long, bad bytes) names no tile
            path = (self.root / m["maptype"] / m["z"] / m["x"] / f"{m['y']}.png").resolve()
            if not path.is_relative_to(self.root) or not path.is_file():
                return None
        except OSError:
            return None
        return path

    def tile_bytes(self) -> bytes | None:
        """The requested tile's content, or None when there is none to send (see :meth:`tile_path`)."""
        path = self.tile_path(self.path)
        if path is None:
            return None
        try:
            return path.read_bytes()
        except OSError:  # removed or made unreadable since it was resolved
            return None

    def do_GET(self) -> None:  # http.server's naming
        if len(self.path) > MAX_PATH:
            self.send_error(414, f"request path over {MAX_PATH} characters")
            return
        data = self.tile_bytes()
        if data is None:
            self.send_error(404, "no such tile")
            return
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
