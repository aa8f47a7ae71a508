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
    assert "| realism | `--realism` | 1 | 10.0 / 80.0 / 90.0 |" in md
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


class GridScripted(Scripted):
    """Scripted with an eval.py that has the grid database and the re-ranking."""

    def help_text(self, script: str) -> str:
        return super().help_text(script) + " [--grid-stride M] [--rerank {geometric}]"


def test_two_towns_a_condition_on_one_and_the_grid_database_in_a_table_of_its_own(tmp_path):
    """A cell is the mean over the towns its condition has (one over fewer names them); --grid adds the 25 m
    grid variant to the runs and a second table."""
    def run_towns(argv: list[str]) -> int:
        return towns.main(argv, executor=GridScripted(), tools=FakeTools())

    root, out_json, out_md = tmp_path / "robust", tmp_path / "rob.json", tmp_path / "rob.md"
    common = ["--root", str(root), "--towns-args", "--preset tiny", "--out-json", str(out_json), "--out-md",
              str(out_md)]
    assert robustness.main(["--seeds", "1", "2", "--conditions", "clean", "--grid", *common], run_towns=run_towns) == 0
    assert robustness.main(["--seeds", "1", "--conditions", "realism", *common], run_towns=run_towns) == 0
    assert robustness.main(["--seeds", "1", "2", "--conditions", "clean", "realism", "--report-only", *common],
                           run_towns=lambda a: pytest.fail("report-only ran a condition")) == 0
    clean, realism = json.loads(out_json.read_text())["conditions"]
    assert clean["seeds"] == [1, 2] and realism["seeds"] == [1]
    assert clean["rows"]["AGPlace, one pass"]["R@1"] == pytest.approx(15.0)  # towns 1 and 2: 10 and 20
    assert clean["rows"]["AGPlace, one pass"]["towns"]["R@1"] == [10.0, 20.0]
    assert realism["rows"]["AGPlace, one pass"]["R@1"] == 10.0
    grid = json.loads((root.parent / "robust-clean/towns.json").read_text())
    assert [v["name"] for v in grid["variants"]] == ["frames", "grid2x"]
    assert clean["grid_rows"]["AGPlace, one pass"]["R@1"] == pytest.approx(15.0)
    assert clean["grid_rows"]["floor, road map"]["R@1"] == 30.0 and realism["grid_rows"] == {}
    md = out_md.read_text()
    assert "| realism | `--realism` | 1 | 10.0 / 80.0 / 90.0 |" in md
    assert "| clean | `(none)` | 1, 2 | 15.0 / 80.0 / 90.0 |" in md
    grid_table = md[md.index("## 25 m grid database"):]
    assert "| clean |" in grid_table and "| realism |" not in grid_table
    # a cell over fewer towns than its condition's names them
    cell = dict(clean["rows"]["AGPlace, one pass"], seeds=[1])
    assert robustness._cell(cell, [1, 2]).endswith("(town 1)")


def test_correct_positions_runs_a_twin_on_datasets_built_with_the_alignment_offsets(tmp_path):
    """--correct-positions: verify --alignment's offsets per town from the condition's own dataset (once:
    a rerun resumes), the same towns linked into the twin's root, its datasets built with that town's file,
    its row beside the condition's; a condition without a dataset is an error naming it."""
    seen, aligned = [], []

    def run_towns(argv: list[str]) -> int:
        tools = FakeTools()
        rc = towns.main(argv, executor=Scripted(), tools=tools)
        seen.append((argv, tools.calls))
        return rc

    def align(dataset: Path, csv: Path, log: Path) -> None:
        aligned.append(dataset)
        csv.parent.mkdir(parents=True, exist_ok=True)
        csv.write_text("seq,frame,east_m,north_m\n")

    root, out_json = tmp_path / "robust", tmp_path / "rob.json"
    argv = ["--seeds", "1", "2", "--conditions", "clean", "gnss", "--correct-positions", "--root", str(root),
            "--towns-args", "--preset tiny", "--out-json", str(out_json), "--out-md", str(tmp_path / "rob.md")]
    assert robustness.main(argv, run_towns=run_towns, align=align) == 0
    roots = [Path(a[a.index("--root") + 1]).name for a, _ in seen]
    assert roots == ["robust-clean", "robust-gnss", "robust-gnss-corrected"]  # clean has no twin
    assert aligned == [root.parent / "robust-gnss/towns" / f"tiny-{s}-ag" for s in (1, 2)]
    twin_argv, twin_calls = seen[2]
    assert "--build-args=--position-offsets " + str(root.parent / "robust-gnss-corrected/offsets/tiny-{seed}.csv") \
        in twin_argv and "--town-args=--gnss-bias 1.0 --gnss-walk 1.5 --gnss-heading 1.0" in twin_argv
    builds = [c for c in twin_calls if c[0] == "build"]
    assert [b[-1] for b in builds] == [str(root.parent / f"robust-gnss-corrected/offsets/tiny-{s}.csv") for s in (1, 2)]
    link = root.parent / "robust-gnss-corrected/towns/tiny-1"
    assert link.is_symlink() and link.resolve() == (root.parent / "robust-gnss/towns/tiny-1").resolve()
    table = json.loads(out_json.read_text())
    assert [c["name"] for c in table["conditions"]] == ["clean", "gnss", "gnss, positions corrected"]
    twin = table["conditions"][2]
    assert twin["rows"]["AGPlace, one pass"]["seeds"] == [1, 2] and "--position-offsets" in twin["build_args"]
    # a rerun: the offsets are there, nothing aligned again
    assert robustness.main(argv, run_towns=run_towns, align=align) == 0 and len(aligned) == 2
    # the twin of a condition never built
    assert robustness.main(["--seeds", "1", "--conditions", "misregistration", "--correct-positions", "--report-only",
                            "--root", str(root), "--out-json", str(out_json), "--out-md", str(tmp_path / "m.md")],
                           run_towns=run_towns, align=align) == 0  # report-only: nothing run
    assert [c["name"] for c in json.loads(out_json.read_text())["conditions"]] == ["misregistration"]  # no twin row
    with pytest.raises(RuntimeError, match="is not built"):
        robustness.correct_positions("misregistration", [1], root, ["--preset", "tiny"], align)


def test_tta_adds_agplaces_symmetries_to_its_runs_and_a_column_to_the_frames_table(tmp_path):
    seen = []

    def run_towns(argv: list[str]) -> int:
        seen.append(argv)
        return towns.main(argv, executor=TtaScripted(), tools=FakeTools())

    out_md = tmp_path / "rob.md"
    argv = ["--seeds", "1", "--conditions", "realism", "--tta", "--methods", "lidar_range", "agplace_symmetry",
            "--root", str(tmp_path / "robust"), "--towns-args", "--preset tiny", "--out-json",
            str(tmp_path / "rob.json"), "--out-md", str(out_md)]
    assert robustness.main(argv, run_towns=run_towns) == 0
    agp, rng, sym = (a[a.index("--variants") + 1:a.index("--root")] for a in seen)
    assert agp == ["frames", "frames-tta"] and rng == ["frames"]  # the baselines in one pass
    assert sym == ["frames", "frames-tta"]  # AGPlace with the consistency term: both, after its config
    assert seen[2][seen[2].index("--config", seen[2].index("--config") + 1) + 1] == (
        "configs/ablations/symmetry_consistency.yaml")
    rows = json.loads((tmp_path / "rob.json").read_text())["conditions"][0]["rows"]
    assert rows["AGPlace, symmetries"]["R@1"] == 10.0
    assert rows["AGPlace + symmetry consistency, symmetries"]["R@1"] == 10.0
    header = next(line for line in out_md.read_text().splitlines() if line.startswith("| condition"))
    assert header.index("LiDAR range image, one pass") < header.index(
        "AGPlace + symmetry consistency, one pass") < header.index("AGPlace, symmetries") < header.index(
        "AGPlace + symmetry consistency, symmetries") < header.index("AGPlace, re-ranked")


class TtaScripted(Scripted):
    """Scripted with an eval.py that has the test-time symmetries."""

    def help_text(self, script: str) -> str:
        return super().help_text(script) + " [--tta {none,dihedral}]"


def test_the_table_records_the_cpu_of_its_reports(tmp_path):
    def run_towns(argv: list[str]) -> int:
        return towns.main(argv, executor=Scripted(), tools=FakeTools())

    out_md = tmp_path / "rob.md"
    assert robustness.main(["--seeds", "1", "--conditions", "clean", "--root", str(tmp_path / "robust"),
                            "--towns-args", "--preset tiny", "--out-json", str(tmp_path / "rob.json"),
                            "--out-md", str(out_md)], run_towns=run_towns) == 0
    assert "CPU: Test CPU 9000 (AVX2)." in out_md.read_text()  # Scripted's eval.py environment


def test_baselines_alone_join_an_earlier_table_whose_runs_are_gone(tmp_path):
    """--no-agplace runs only the baselines; --keep-json takes from an earlier table the cells no report
    holds (AGPlace's rows, another condition, its report's provenance) and records them, while a cell a
    report holds replaces the earlier one."""
    def run_towns(argv: list[str]) -> int:
        return towns.main(argv, executor=GridScripted(), tools=FakeTools())

    first, root = tmp_path / "first", tmp_path / "robust"
    common = ["--seeds", "1", "--towns-args", "--preset tiny", "--grid"]
    assert robustness.main([*common, "--conditions", "clean", "gnss", "--root", str(first), "--out-json",
                            str(tmp_path / "a.json"), "--out-md", str(tmp_path / "a.md")], run_towns=run_towns) == 0
    earlier = json.loads((tmp_path / "a.json").read_text())
    earlier["conditions"][1]["rows"]["LiDAR range image, one pass"] = {"R@1": 1.0, "R@5": 2.0, "R@10": 3.0,
                                                                     "seeds": [1], "towns": {}}
    earlier["conditions"][1]["method_reports"]["lidar_range"] = "gone/towns.json"
    earlier["methods"] = ["lidar_range"]
    earlier["conditions"][1]["cpus"] = ["Old CPU"]
    (tmp_path / "a.json").write_text(json.dumps(earlier))
    seen = []

    def run_baselines(argv: list[str]) -> int:
        seen.append(argv)
        return run_towns(argv)

    out_json, out_md = tmp_path / "b.json", tmp_path / "b.md"
    argv = [*common, "--conditions", "clean", "gnss", "--root", str(root), "--out-json", str(out_json),
            "--out-md", str(out_md), "--keep-json", str(tmp_path / "a.json")]
    assert robustness.main([*argv, "--no-agplace"], run_towns=run_baselines) == 2  # nothing to run
    assert robustness.main([*argv, "--no-agplace", "--methods", "late_fusion"], run_towns=run_baselines) == 0
    assert [Path(a[a.index("--root") + 1]).name for a in seen] == ["robust-late_fusion-clean",
                                                                    "robust-late_fusion-gnss"]
    assert (root.parent / "robust-gnss/towns/tiny-1").is_dir()  # the condition's towns, made again
    table = json.loads(out_json.read_text())
    assert table["methods"] == ["late_fusion", "lidar_range"]
    clean, gnss = table["conditions"]
    assert "late fusion, one pass" in clean["rows"] and "kept" in clean  # AGPlace's clean rows kept
    assert gnss["rows"]["AGPlace, one pass"] == earlier["conditions"][1]["rows"]["AGPlace, one pass"]
    assert gnss["rows"]["LiDAR range image, one pass"]["R@1"] == 1.0
    assert "late fusion, one pass" in gnss["rows"] and "late fusion, one pass" in gnss["grid_rows"]
    assert gnss["report"] == earlier["conditions"][1]["report"] and gnss["git"] == earlier["conditions"][1]["git"]
    assert gnss["method_reports"]["lidar_range"] == "gone/towns.json"
    assert gnss["cpus"] == ["Old CPU", "Test CPU 9000 (AVX2)"]  # the kept report's and the baseline's
    assert gnss["method_reports"]["late_fusion"].endswith("robust-late_fusion-gnss/towns.json")
    assert "AGPlace, one pass" in gnss["kept"]["rows"] and "late fusion, one pass" not in gnss["kept"]["rows"]
    assert gnss["kept"]["from"] == str(tmp_path / "a.json") and gnss["seeds"] == [1]
    assert "Cells kept from an earlier table" in out_md.read_text()
    # a report's own cell replaces the earlier one
    earlier["conditions"][1]["rows"]["late fusion, one pass"] = {"R@1": 99.0, "R@5": 99.0, "R@10": 99.0,
                                                               "seeds": [1], "towns": {}}
    (tmp_path / "a.json").write_text(json.dumps(earlier))
    assert robustness.main([*argv, "--report-only", "--methods", "late_fusion"], run_towns=run_towns) == 0
    again = json.loads(out_json.read_text())["conditions"][1]["rows"]["late fusion, one pass"]
    assert again["R@1"] == gnss["rows"]["late fusion, one pass"]["R@1"] != 99.0
    # an earlier table that is not one is refused before anything runs
    (tmp_path / "bad.json").write_text("{}")
    assert robustness.main([*argv[:-1], str(tmp_path / "bad.json"), "--methods", "late_fusion"],
                           run_towns=lambda a: pytest.fail("ran with a bad --keep-json")) == 2
    # a condition neither AGPlace nor the earlier table ran: the floor and chance from the baseline's runs
    assert robustness.main([*argv, "--no-agplace", "--methods", "late_fusion", "--conditions", "realism"],
                           run_towns=run_towns) == 0
    (realism,) = json.loads(out_json.read_text())["conditions"]
    assert "AGPlace, one pass" not in realism["rows"] and "late fusion, one pass" in realism["grid_rows"]
    assert realism["rows"]["floor, road map"]["R@1"] == 30.0 and "chance" in realism["grid_rows"]
    assert realism["non_learned_from"]["grid_rows: floor, road map"].endswith("robust-late_fusion-realism/towns.json")
    assert "non_learned_from" not in gnss  # AGPlace's report (kept) had them
    # AGPlace's grid alone: its frames rows stay the earlier table's, its grid rows are the new run's
    seen.clear()
    assert robustness.main([*argv, "--grid-only", "--conditions", "gnss"], run_towns=run_baselines) == 0
    (grid_argv,) = seen
    assert grid_argv[grid_argv.index("--variants") + 1:grid_argv.index("--root")] == ["grid2x"]
    (gnss,) = json.loads(out_json.read_text())["conditions"]
    assert "AGPlace, one pass" in gnss["kept"]["rows"] and "grid_rows" not in gnss["kept"]
    assert gnss["report"].endswith("robust-gnss/towns.json") and "report" not in gnss["kept"]


class GridTtaScripted(GridScripted):
    """GridScripted with an eval.py that has the test-time symmetries too."""

    def help_text(self, script: str) -> str:
        return super().help_text(script) + " [--tta {none,dihedral}]"


def test_grid_with_tta_adds_agplaces_symmetries_on_the_grid_to_its_runs_and_the_grid_table(tmp_path):
    """--grid --tta: AGPlace's runs (and AGPlace + symmetry consistency's) evaluate the 25 m grid under the
    symmetries too, the baselines stay one pass; --grid-only --tta evaluates the grid alone, both ways."""
    seen = []

    def run_towns(argv: list[str]) -> int:
        seen.append(argv)
        return towns.main(argv, executor=GridTtaScripted(), tools=FakeTools())

    out_json, out_md = tmp_path / "rob.json", tmp_path / "rob.md"
    common = ["--seeds", "1", "--conditions", "gnss", "--tta", "--root", str(tmp_path / "robust"), "--towns-args",
              "--preset tiny", "--out-json", str(out_json), "--out-md", str(out_md)]
    assert robustness.main([*common, "--grid", "--methods", "lidar_range", "agplace_symmetry"],
                           run_towns=run_towns) == 0
    agp, rng, sym = (a[a.index("--variants") + 1:a.index("--root")] for a in seen)
    assert agp == sym == ["frames", "frames-tta", "grid2x", "grid2x-tta"] and rng == ["frames", "grid2x"]
    grid = json.loads(out_json.read_text())["conditions"][0]["grid_rows"]
    assert grid["AGPlace, symmetries"]["R@1"] == 10.0  # Scripted: 10 x town + training seed
    assert grid["AGPlace + symmetry consistency, symmetries"]["R@1"] == 10.0
    assert "LiDAR range image, symmetries" not in grid
    md = out_md.read_text()
    header = next(line for line in md[md.index("## 25 m grid database"):].splitlines()
                  if line.startswith("| condition"))
    assert header.index("AGPlace, one pass") < header.index("LiDAR range image, one pass") < header.index(
        "AGPlace, symmetries") < header.index("AGPlace + symmetry consistency, symmetries") < header.index(
        "AGPlace, re-ranked")
    # the grid alone, both ways: no frames database, no frames-tta
    seen.clear()
    assert robustness.main([*common, "--grid-only"], run_towns=run_towns) == 0
    (variants,) = (a[a.index("--variants") + 1:a.index("--root")] for a in seen)
    assert variants == ["grid2x", "grid2x-tta"]
