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
