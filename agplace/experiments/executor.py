"""How the paper-tables runner calls ``train.py`` and ``eval.py``: in a child process (the command line's
way: a crash or a leak stays in that run) or in this process (the tests': no interpreter start-up per run).
Each writes the script's output to a log file and raises :class:`StepFailed` with its last lines when the
script exits with an error."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import os
import subprocess
import sys
from pathlib import Path
from typing import Protocol

TAIL_LINES = 8


class StepFailed(RuntimeError):
    """train.py or eval.py exited with an error (the message holds the script, status and last log lines)."""


def log_tail(log: Path, lines: int = TAIL_LINES) -> str:
    """The last non-empty lines of a log file, joined with ' | ' (empty when there is none)."""
    try:
        text = log.read_text(errors="replace")
    except OSError:
        return ""
    return " | ".join([ln.strip() for ln in text.splitlines() if ln.strip()][-lines:])


def step_failure(script: str, status, log: Path) -> StepFailed:
    tail = log_tail(log)
    return StepFailed(f"{script} exited with status {status} (log: {log}){': ' + tail if tail else ''}")


class Executor(Protocol):
    calls: list[tuple[str, list[str]]]

    def run(self, script: str, args: list[str], log: Path) -> None:
        """Run ``script`` (train.py or eval.py of the repository) with ``args``, output into ``log``."""

    def help_text(self, script: str) -> str:
        """``script --help``."""


class SubprocessExecutor:
    """Each script in its own Python process (this interpreter), in the repository root."""

    def __init__(self, repo: Path, python: str = sys.executable) -> None:
        self.repo, self.python = Path(repo), python
        self.calls: list[tuple[str, list[str]]] = []

    def run(self, script: str, args: list[str], log: Path) -> None:
        self.calls.append((script, list(args)))
        log.parent.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        with open(log, "a", encoding="utf-8") as f:
            f.write(f"$ {script} {' '.join(args)}\n")
            f.flush()
            status = subprocess.run([self.python, str(self.repo / script), *args], cwd=self.repo, stdout=f,
                                    stderr=subprocess.STDOUT, env=env).returncode
        if status != 0:
            raise step_failure(script, status, log)

    def help_text(self, script: str) -> str:
        done = subprocess.run([self.python, str(self.repo / script), "--help"], cwd=self.repo, capture_output=True,
                              text=True)
        return done.stdout + done.stderr


class InProcessExecutor:
    """Each script's ``main(argv)`` called in this process (stdout and stderr into the log)."""

    def __init__(self, repo: Path) -> None:
        self.repo = Path(repo)
        self.calls: list[tuple[str, list[str]]] = []
        self._modules: dict[str, object] = {}

    def _module(self, script: str):
        if script not in self._modules:
            spec = importlib.util.spec_from_file_location(f"_paper_tables_{Path(script).stem}", self.repo / script)
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            self._modules[script] = mod
        return self._modules[script]

    def run(self, script: str, args: list[str], log: Path) -> None:
        self.calls.append((script, list(args)))
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a", encoding="utf-8") as f:
            f.write(f"$ {script} {' '.join(args)}\n")
            try:
                with contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
                    self._module(script).main(list(args))
            except SystemExit as e:
                if e.code not in (0, None):
                    f.write(f"{e.code}\n")
                    f.flush()
                    raise step_failure(script, e.code if isinstance(e.code, int) else 1, log) from None
            except Exception as e:
                f.write(f"{type(e).__name__}: {e}\n")
                f.flush()
                raise step_failure(script, f"1 ({type(e).__name__})", log) from None

    def help_text(self, script: str) -> str:
        out = io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out), contextlib.suppress(SystemExit):
            self._module(script).main(["--help"])
        return out.getvalue()
