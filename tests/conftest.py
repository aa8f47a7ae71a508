"""Shared fixtures: one tiny synthetic town per test session (generated once, ~20 s)."""

from __future__ import annotations

from pathlib import Path

import pytest

from datasets_tools.synthtown import SynthtownConfig, generate

TINY = SynthtownConfig(preset="tiny", seed=0)


@pytest.fixture(scope="session")
def synthtown_tiny_config() -> SynthtownConfig:
    return TINY


@pytest.fixture(scope="session")
def synthtown_tiny(tmp_path_factory) -> Path:
    """A synthtown 'tiny' (seed 0), rendered with two worker processes."""
    out = tmp_path_factory.mktemp("synthtown") / "tiny"
    generate(out, TINY, progress=False, workers=2)
    return out


@pytest.fixture(scope="session")
def ag_tiny(synthtown_tiny: Path, tmp_path_factory) -> Path:
    """The aerial-ground dataset of synthtown tiny (satellite + roadmap, zoom 20, 320 px), from its
    local pyramid."""
    from datasets_tools.build import BuildConfig, build
    from datasets_tools.fetch import FetchPolicy
    from datasets_tools.readers import read_frames
    from datasets_tools.sources import LocalSource

    out = tmp_path_factory.mktemp("ag") / "tiny"
    cfg = BuildConfig(dataset="synthtown", root=synthtown_tiny, out=out, maptypes=["satellite", "roadmap"])
    build(cfg, read_frames("synthtown", synthtown_tiny), LocalSource(20, 320, synthtown_tiny / "tiles"),
          FetchPolicy(), None, progress=False, log=lambda *a: None)
    return out
