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


def test_a_baseline_trains_on_each_conditions_towns_and_joins_the_table(tmp_path):
    """--methods: the baseline's runs get its config after the demo config, a root of their own and the
    condition's towns (a clean condition read from another report: --clean-towns-root); its one-pass row
    joins the table after AGPlace's."""
    seen = []

    def run_towns(argv: list[str]) -> int:
        seen.append(argv)
        return towns.main(argv, executor=Scripted(), tools=FakeTools())

    out_json, out_md = tmp_path / "rob.json", tmp_path / "rob.md"
    root = tmp_path / "robust"
    argv = ["--seeds", "1", "--conditions", "gnss", "--methods", "lidar_range", "--root", str(root),
            "--towns-args", "--preset tiny", "--out-json", str(out_json), "--out-md", str(out_md)]
    assert robustness.main(argv, run_towns=run_towns) == 0
    agp, rng = seen
    assert "--config" not in agp and Path(agp[agp.index("--root") + 1]).name == "robust-gnss"
    configs = [rng[i + 1] for i, a in enumerate(rng) if a == "--config"]
    assert configs == ["configs/synthtown.yaml", "configs/baselines/lidar_range.yaml"]
    assert Path(rng[rng.index("--root") + 1]).name == "robust-lidar_range-gnss"
    assert Path(rng[rng.index("--towns-root") + 1]) == root.parent / "robust-gnss" / "towns"
    table = json.loads(out_json.read_text())
    assert table["methods"] == ["lidar_range"]
    rows = table["conditions"][0]["rows"]
    assert "LiDAR range image, one pass" in rows and rows["AGPlace, one pass"]["R@1"] == 10.0
    header = next(line for line in out_md.read_text().splitlines() if line.startswith("| condition"))
    assert header.index("AGPlace, one pass") < header.index("LiDAR range image, one pass") < header.index(
        "AGPlace, re-ranked")
    # a clean condition borrowed from another report: its baselines need to know where its towns are
    clean = ["--seeds", "1", "--conditions", "clean", "--methods", "lidar_range", "--root", str(root),
             "--clean-json", str(root.parent / "robust-gnss/towns.json"), "--out-json", str(out_json),
             "--out-md", str(out_md)]
    assert robustness.main(clean, run_towns=lambda a: pytest.fail("ran without its towns")) == 2
    seen.clear()
    assert robustness.main([*clean, "--clean-towns-root", str(tmp_path / "elsewhere"), "--towns-args",
                            "--preset tiny"], run_towns=run_towns) == 0
    assert len(seen) == 1 and seen[0][seen[0].index("--towns-root") + 1] == str(tmp_path / "elsewhere")
