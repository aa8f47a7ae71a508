"""Nothing runs that should not: checkpoints are loaded weights-only, serve-tiles stays inside its folder."""

from __future__ import annotations

import http.client
import os
import pickletools
import socket
import struct
import subprocess
import sys
import time
import urllib.error
import urllib.request
import zipfile
from pathlib import Path
from typing import Self

import pytest
import torch

from agplace.checkpoint_io import UnsafeCheckpoint, load_checkpoint
from agplace.evaluation.checkpoint import CheckpointMismatch, load_weights
from datasets_tools.serve import serve_in_thread

ROOT = Path(__file__).resolve().parents[1]


class _CreatesFile:
    """Unpickling this calls ``open(path, 'w')``: a stand-in for any code a crafted checkpoint could run."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (open, (str(self.path), "w"))


@pytest.fixture()
def evil_ckpt(tmp_path) -> tuple[Path, Path]:
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {"weight": torch.zeros(1, 1), "bias": torch.zeros(1)}, "x": _CreatesFile(marker)},
               path)
    return path, marker


def test_crafted_checkpoint_is_refused_by_eval_loading(evil_ckpt):
    path, marker = evil_ckpt
    with pytest.raises(CheckpointMismatch, match="refused.*io.open") as e:
        load_weights(torch.nn.Linear(1, 1), path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)
    assert not marker.exists()
    with pytest.raises(UnsafeCheckpoint):
        load_checkpoint(path)
    assert not marker.exists()


def test_crafted_checkpoint_is_refused_by_train_resume(evil_ckpt, ag_tiny, capsys):
    import train

    path, marker = evil_ckpt
    with pytest.raises(SystemExit) as e:
        train.main(["fit", "--config", str(ROOT / "configs/synthtown.yaml"), "--data.root", str(ag_tiny),
                    "--trainer.logger", "false", "--ckpt_path", str(path)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "refused" in err and str(path) in err
    assert not marker.exists()


class _RunsShell:
    """Unpickling this runs ``touch path`` through ``os.system``, named by STACK_GLOBAL in protocols 4-5."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


SYSTEM = f"'{os.system.__module__}.system'"  # how a pickle records os.system (posix.system on Linux)


@pytest.mark.parametrize(("protocol", "zipped"), [(0, True), (2, True), (4, True), (5, True), (4, False)])
def test_crafted_checkpoint_of_any_protocol_names_the_call(protocol, zipped, tmp_path):
    marker, path = tmp_path / "pwned", tmp_path / f"evil{protocol}.ckpt"
    torch.save({"state_dict": {"weight": torch.zeros(1)}, "x": _RunsShell(marker)}, path, pickle_protocol=protocol,
               _use_new_zipfile_serialization=zipped)
    with pytest.raises(UnsafeCheckpoint) as e:
        load_checkpoint(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: refused: the file asks to call {SYSTEM} while loading"), msg
    assert "\n" not in msg and "operand" not in msg
    assert not marker.exists()


def _with_data_pkl(template: Path, data: bytes, out: Path) -> Path:
    """``template`` (a torch zip checkpoint) with its data.pkl member replaced by ``data``."""
    with zipfile.ZipFile(template) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            dst.writestr(info, data if info.filename.endswith("/data.pkl") else src.read(info))
    return out


def _str(text: str) -> bytes:
    """SHORT_BINUNICODE ``text``."""
    return b"\x8c" + bytes([len(text)]) + text.encode()


def test_stack_global_is_named_from_the_stack_not_the_last_strings(tmp_path):
    """The module taken back from the memo (MEMOIZE, POP, BINGET), a string pushed and popped just before
    STACK_GLOBAL: the call named is still the module and name on the stack."""
    forged = (b"\x80\x04" + _str(os.system.__module__) + b"\x94" + b"0" + b"h\x00" + _str("system") + _str("decoy")
              + b"0" + b"\x93" + _str("true") + b"\x85" + b"R" + b".")
    names = [op.name for op, _, _ in pickletools.genops(forged)]
    assert names == ["PROTO", "SHORT_BINUNICODE", "MEMOIZE", "POP", "BINGET", "SHORT_BINUNICODE", "SHORT_BINUNICODE",
                     "POP", "STACK_GLOBAL", "SHORT_BINUNICODE", "TUPLE1", "REDUCE", "STOP"]
    template = tmp_path / "plain.ckpt"
    torch.save({"w": torch.zeros(1)}, template, pickle_protocol=4)
    path = _with_data_pkl(template, forged, tmp_path / "forged.ckpt")
    with pytest.raises(UnsafeCheckpoint, match=f"refused: the file asks to call {SYSTEM} while") as e:
        load_checkpoint(path)
    assert str(path) in str(e.value) and "decoy" not in str(e.value)


def test_a_protocol_4_checkpoint_of_tensors_is_not_said_to_call_anything(tmp_path):
    """torch's weights-only unpickler takes no STACK_GLOBAL at all: the tensors' own rebuild functions are
    allowed, so the refusal says the file is unreadable, not that it asks for a call."""
    path = tmp_path / "p4.ckpt"
    torch.save({"w": torch.zeros(2)}, path, pickle_protocol=4)
    with pytest.raises(UnsafeCheckpoint, match="not a readable PyTorch checkpoint") as e:
        load_checkpoint(path)
    assert "asks to call" not in str(e.value) and str(path) in str(e.value)


def test_real_checkpoint_still_loads(tiny_checkpoint):
    data = load_checkpoint(tiny_checkpoint)
    assert "state_dict" in data and data["global_step"] == 3


def _get(port: int, path: str) -> int:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as r:
            r.read()
            return r.status
    except urllib.error.HTTPError as e:
        return e.code


def test_serve_tiles_does_not_follow_links_out_of_its_folder(tmp_path):
    root = tmp_path / "tiles"
    (root / "satellite/20/1").mkdir(parents=True)
    (root / "satellite/20/1/2.png").write_bytes(b"\x89PNG inside")
    secret = tmp_path / "secret.txt"
    secret.write_text("not for the web")
    (root / "satellite/20/1/3.png").symlink_to(secret)  # a link to a file outside the folder
    (root / "evil").symlink_to(tmp_path)  # a map-type folder that is a link out of it
    (tmp_path / "20/1").mkdir(parents=True)
    (tmp_path / "20/1/4.png").write_bytes(b"outside")
    (root / "roadmap").symlink_to(root / "satellite")  # a link that stays inside is fine
    server, _ = serve_in_thread(root)
    port = server.server_address[1]
    try:
        assert _get(port, "/satellite/20/1/2.png") == 200
        assert _get(port, "/roadmap/20/1/2.png") == 200
        assert _get(port, "/satellite/20/1/3.png") == 404
        assert _get(port, "/evil/20/1/4.png") == 404
    finally:
        server.shutdown()
        server.server_close()


class _ServeTiles:
    """``datasets_tools serve-tiles ROOT`` in a subprocess on a free port; ``err`` its stderr once stopped."""

    def __init__(self, root: Path, tmp_path: Path, *flags: str) -> None:
        self.port_file = tmp_path / f"port{len(list(tmp_path.glob('port*')))}"
        self.cmd = [sys.executable, "-m", "datasets_tools", "serve-tiles", str(root), "--port", "0", "--port-file",
                    str(self.port_file), *flags]
        self.err = ""

    def __enter__(self) -> Self:
        self.proc = subprocess.Popen(self.cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30
        while not (self.port_file.is_file() and self.port_file.read_text().strip()) and time.monotonic() < deadline:
            time.sleep(0.05)
        self.port = int(self.port_file.read_text())
        return self

    def __exit__(self, *exc) -> None:
        self.proc.terminate()
        _, self.err = self.proc.communicate(timeout=10)


def _status(port: int, path: str) -> int:
    """The status of GET ``path``, sent as is (http.client quotes nothing); fails when no response comes."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        conn.request("GET", path)
        return conn.getresponse().status
    finally:
        conn.close()


def _one_tile(tmp_path: Path) -> Path:
    root = tmp_path / "tiles"
    (root / "satellite/20/1").mkdir(parents=True)
    (root / "satellite/20/1/2.png").write_bytes(b"\x89PNG tile")
    return root


LONG_SEGMENT = "/satellite/20/1/" + "9" * 300 + ".png"  # a tile's shape, a name the file system refuses


def test_serve_tiles_answers_names_too_long_without_a_traceback(tmp_path):
    with _ServeTiles(_one_tile(tmp_path), tmp_path) as server:
        assert _status(server.port, LONG_SEGMENT) == 404
        assert _status(server.port, "/" + "s" * 300 + "/20/1/2.png") == 404
        assert _status(server.port, "/satellite/20/1/" + "9" * 2000 + ".png") == 414  # over MAX_PATH
        assert _status(server.port, "/" + "a" * 70_000) == 414  # over http.server's request line
        assert _status(server.port, "/satellite/20/1/2.png") == 200
    assert server.err == ""


def test_serve_tiles_logs_bad_requests_only_when_verbose(tmp_path):
    with _ServeTiles(_one_tile(tmp_path), tmp_path, "--verbose") as server:
        assert _status(server.port, LONG_SEGMENT) == 404
        assert _status(server.port, "/satellite/20/1/" + "9" * 2000 + ".png") == 414
    assert "Traceback" not in server.err and "OSError" not in server.err, server.err
    assert ' 404 ' in server.err and ' 414 ' in server.err, server.err


def test_serve_tiles_logs_an_early_disconnect_in_one_line(tmp_path):
    root = tmp_path / "tiles"
    (root / "satellite/20/1").mkdir(parents=True)
    (root / "satellite/20/1/2.png").write_bytes(os.urandom(8 << 20))  # large enough to outlast the client
    with _ServeTiles(root, tmp_path) as server:
        s = socket.create_connection(("127.0.0.1", server.port))
        s.sendall(b"GET /satellite/20/1/2.png HTTP/1.1\r\nHost: x\r\n\r\n")
        s.recv(1024)  # the response has started
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # close with a reset
        s.close()
        time.sleep(0.5)
        assert _get(server.port, "/satellite/20/1/2.png") == 200  # still serving
    assert "Traceback" not in server.err, server.err
    lines = [ln for ln in server.err.splitlines() if "disconnected" in ln]
    assert len(lines) == 1 and "/satellite/20/1/2.png" in lines[0], server.err
