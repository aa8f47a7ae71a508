"""benchmarks/robustness.py (agplace.experiments.robustness): each condition runs the multi-town runner on
towns made with its synthtown options, in a root of its own, and the table gathers their rows; the clean
condition can come from an existing report; a town with nuisances is told apart in the runner's report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_towns import FakeTools, Scripted

from agplace.experiments import robustness, towns


def test_each_condition_runs_the_towns_runner_with_its_options_and_the_table_gathers_them(tmp_path):
    seen = []

    def run_towns(argv: list[str]) -> int:
        tools, ex = FakeTools(), Scripted()
        rc = towns.main(argv, executor=ex, tools=tools)
        seen.append((argv, tools.calls))
        return rc

    out_json, out_md = tmp_path / "rob.json", tmp_path / "rob.md"
    argv = ["--seeds", "1", "--conditions", "clean", "gnss", "realism", "--root", str(tmp_path / "robust"),
            "--towns-args", "--preset tiny", "--out-json", str(out_json), "--out-md", str(out_md)]
    assert robustness.main(argv, run_towns=run_towns) == 0
    synthtown = [next(c for c in calls if c[0] == "synthtown") for _, calls in seen]
    assert "--realism" not in synthtown[0] and "--gnss-walk" not in synthtown[0]  # clean
    assert synthtown[1][-6:] == ["--gnss-bias", "1.0", "--gnss-walk", "1.5", "--gnss-heading", "1.0"]
    assert synthtown[2][-1] == "--realism"
    roots = [Path(a[a.index("--root") + 1]).name for a, _ in seen]
    assert roots == ["robust-clean", "robust-gnss", "robust-realism"]
    report = json.loads((tmp_path / "robust-realism/towns.json").read_text())
    assert report["town_args"] == ["--realism"] and report["tuning_seeds"]["seeds"] == [0, 1]
    table = json.loads(out_json.read_text())
    assert [c["name"] for c in table["conditions"]] == ["clean", "gnss", "realism"]
    rows = table["conditions"][2]["rows"]
    assert rows["AGPlace, one pass"]["R@1"] == 10.0  # Scripted: 10 x town + training seed
    assert rows["floor, road map"]["R@1"] == 30.0 and rows["chance"]["R@1"] == 5.0
    md = out_md.read_text()
    assert "| realism | `--realism` | 10.0 / 80.0 / 90.0 |" in md
    # the table again from the reports alone, and the clean condition from another report
    assert robustness.main([*argv, "--report-only", "--clean-json", str(tmp_path / "robust-gnss/towns.json")],
                           run_towns=lambda a: pytest.fail("report-only ran a condition")) == 0
    again = json.loads(out_json.read_text())
    assert again["conditions"][0]["report"].endswith("robust-gnss/towns.json")


def test_a_town_with_nuisances_has_them_in_its_identity(tmp_path):
    from agplace.experiments.runner import town_identity

    town = tmp_path / "town"
    town.mkdir()
    (town / "synthtown.json").write_text(json.dumps({"params": {"seed": 3, "nuisances": {"misregistration_m": 2.0}},
                                                     "preset": {"name": "demo", "extent_m": 700.0}}))
    assert town_identity({"source_root": str(town)})["nuisances"] == {"misregistration_m": 2.0}
    (town / "synthtown.json").write_text(json.dumps({"params": {"seed": 3}, "preset": {"name": "demo"}}))
    assert "nuisances" not in town_identity({"source_root": str(town)})
