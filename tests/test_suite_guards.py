"""The suite's own guards (tests/conftest.py): it refuses to start on a disk too full for its towns, names the
machine's state in its header, and prints the first failures as they happen, so a CI log cut short by a time
limit still says what went wrong."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

pytest_plugins = ["pytester"]

CONFTEST = (Path(__file__).parent / "conftest.py").read_text()


@pytest.fixture
def suite(pytester: pytest.Pytester) -> pytest.Pytester:
    pytester.makeconftest(CONFTEST)
    pytester.makepyfile(test_two="""
        def test_passes():
            assert True

        def test_fails():
            assert 1 + 1 == 3, "arithmetic is broken"
    """)
    return pytester


def test_a_disk_without_room_is_refused_before_any_test(suite: pytest.Pytester, monkeypatch):
    monkeypatch.setenv("AGPLACE_TEST_MIN_FREE_GIB", "1e9")
    result = suite.runpytest_subprocess("-p", "no:cacheprovider")
    assert result.ret == 3
    out = result.stdout.str() + result.stderr.str()
    assert re.search(r"only [\d.]+ GiB free in /\S*, where the tests write", out), out
    assert "needs about 1e+09 GiB" in out
    assert "test_passes" not in out and " passed" not in out


def test_the_header_names_the_machine_and_failures_print_as_they_happen(suite: pytest.Pytester, monkeypatch):
    monkeypatch.setenv("AGPLACE_TEST_MIN_FREE_GIB", "0")
    result = suite.runpytest_subprocess("-p", "no:cacheprovider")
    assert result.ret == 1
    lines = result.stdout.lines
    assert any(re.fullmatch(r"machine: \d+ CPUs(, [\d.]+ GiB memory available)?, [\d.]+ GiB free in /\S+", ln)
               for ln in lines), lines
    shown = [i for i, ln in enumerate(lines) if ln.startswith("[failed call] test_two.py::test_fails: ")]
    assert len(shown) == 1, lines
    assert "arithmetic is broken" in lines[shown[0]]
    summary = next(i for i, ln in enumerate(lines) if "short test summary info" in ln)
    assert shown[0] < summary
    result.assert_outcomes(passed=1, failed=1)
