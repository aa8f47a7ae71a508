"""The tile fetcher: disk cache, atomic writes, resumable, bounded concurrency, rate limit, retries.

Retries (exponential backoff with jitter) on timeouts, connection errors, bodies cut off mid-transfer
(shorter than their Content-Length, a chunked transfer broken off, a body that does not decompress),
429 (honouring Retry-After), 5xx and undecodable bodies; no retry on other 4xx. A cached file is reused only if it decodes, so a rerun
refetches truncated files and skips good ones.
"""

from __future__ import annotations

import hashlib
import random
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import requests
from tqdm import tqdm

from agplace.common.files import atomic_write_bytes
from agplace.data.io import decode_image

from .sources.base import FetchError, TileSource
from .sources.crop_requests import TileRequest


@dataclass(frozen=True)
class FetchPolicy:
    concurrency: int = 4
    rate: float = 0.0  # requests per second over all threads; 0 = no limit
    retries: int = 5
    timeout: float = 20.0  # seconds per request
    backoff: float = 0.5  # first retry delay in seconds, doubled each attempt, jittered
    max_backoff: float = 60.0
    give_up_after: int = 25  # consecutive failed requests (after retries) that abort the fetch; 0 = never


@dataclass(frozen=True)
class Failure:
    key: str
    label: str
    status: int | None
    error: str
    attempts: int


class RateLimiter:
    """Spaces calls at least 1/rate seconds apart across threads."""

    def __init__(self, rate: float) -> None:
        self.interval = 1.0 / rate if rate > 0 else 0.0
        self._next = 0.0
        self._lock = threading.Lock()

    def wait(self) -> None:
        if not self.interval:
            return
        with self._lock:
            now = time.monotonic()
            slot = max(now, self._next)
            self._next = slot + self.interval
        if slot > now:
            time.sleep(slot - now)


class SourceUnreachable(RuntimeError):
    """Raised when ``give_up_after`` requests in a row failed: a wrong URL or a dead server, not bad luck."""


class Fetcher:
    """Fetches the requests of one source into ``cache_dir`` (or reads a local source in place)."""

    def __init__(self, source: TileSource, cache_dir: Path | None, policy: FetchPolicy = FetchPolicy(),
                 progress: bool = True) -> None:
        self.source = source
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.policy = policy
        self.progress = progress
        self._limiter = RateLimiter(policy.rate)
        self._local = threading.local()
        self.stats = {"cached": 0, "fetched": 0, "failed": 0, "retries": 0}
        self._stats_lock = threading.Lock()

    def cache_path(self, request: TileRequest) -> Path:
        digest = hashlib.sha256(request.key.encode()).hexdigest()
        assert self.cache_dir is not None
        return self.cache_dir / self.source.name / digest[:2] / f"{digest}.img"

    def _session(self) -> requests.Session:
        if not hasattr(self._local, "session"):
            self._local.session = requests.Session()
        return self._local.session

    def _count(self, name: str, n: int = 1) -> None:
        with self._stats_lock:
            self.stats[name] += n

    def _one(self, request: TileRequest) -> Path | Failure:
        cached = self.cache_path(request) if self.source.cacheable and self.cache_dir is not None else None
        if cached is not None and cached.is_file() and decode_image(cached.read_bytes()) is not None:
            self._count("cached")
            return cached
        p = self.policy
        attempt = 0
        while True:
            attempt += 1
            self._limiter.wait()
            try:
                data = self.source.send(self._session(), request, p.timeout)
                if decode_image(data) is None:
                    raise FetchError(f"{request.label}: truncated or undecodable image", retryable=True)
            except FetchError as e:
                if not e.retryable or attempt > p.retries:
                    self._count("failed")
                    return Failure(request.key, request.label, e.status, str(e), attempt)
                self._count("retries")
                delay = e.retry_after if e.retry_after is not None else min(
                    p.max_backoff, p.backoff * 2 ** (attempt - 1)) * random.uniform(0.5, 1.5)
                time.sleep(delay)
                continue
            self._count("fetched")
            if cached is None:
                return Path(request.url)  # a local file, read in place
            atomic_write_bytes(cached, data)
            return cached

    def fetch(self, requests_: list[TileRequest], desc: str = "tiles") -> tuple[dict[str, Path], list[Failure]]:
        """Fetch every distinct request; returns ({key: file}, [failures])."""
        unique = list({r.key: r for r in requests_}.values())
        ok: dict[str, Path] = {}
        failed: list[Failure] = []
        with tqdm(total=len(unique), desc=desc, disable=not self.progress, leave=False) as bar, \
                ThreadPoolExecutor(max(1, self.policy.concurrency)) as pool:
            futures = {pool.submit(self._one, r): r for r in unique}
            in_a_row = 0
            for fut in as_completed(futures):
                res = fut.result()
                if isinstance(res, Failure):
                    failed.append(res)
                    in_a_row += 1
                    if self.policy.give_up_after and in_a_row >= self.policy.give_up_after:
                        for f in futures:
                            f.cancel()
                        raise SourceUnreachable(
                            f"{self.source.name}: {in_a_row} requests in a row failed, giving up (last: {res.error}); "
                            "check the URL/endpoint and that the server is up, then rerun to resume")
                else:
                    ok[futures[fut].key] = res
                    in_a_row = 0
                bar.update()
        failed.sort(key=lambda f: f.key)
        return ok, failed
