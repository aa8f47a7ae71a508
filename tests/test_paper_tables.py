"""benchmarks/paper_tables.py (agplace.experiments): a two-row miniature on synthtown tiny that is cut off and
rerun (the finished row is not retrained, the cut-off training resumes from its last.ckpt, the unfinished
eval is rerun, the JSON and Markdown hold both rows); the claim verdicts on hand-made numbers; a missing
config file stops everything before any training; a missing eval.py --whiten fails only its rows."""

from __future__ import annotations

import json
import typing
from pathlib import Path

import pytest
import torch
from conftest import REPO, TINY_TRAIN_CLI

from agplace.experiments import claims as cl
from agplace.experiments.cli import main as tables_main
from agplace.experiments.executor import InProcessExecutor, StepFailed
from agplace.experiments.paper_numbers import PAPER_CELLS, paper_cell
from agplace.experiments.plan import TABLES, PlanError, select_rows, training, trainings_of
from agplace.experiments.report import load_report, render_markdown
from agplace.experiments.runner import TablesJob, TablesRunner
from agplace.experiments.runs import Budget

pytestmark = pytest.mark.usefixtures("one_thread")

TINY_TRAIN = ["--trainer.accelerator", "cpu", "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1"]
MINI_ROWS = ("4:agplace", "4:no_mvmm")


def _job(ag_root: Path, tmp: Path, **kw) -> TablesJob:
    budget = Budget(data_root=str(ag_root), epochs=1, tta="none", config_args=tuple(TINY_TRAIN_CLI),
                    train_args=tuple(TINY_TRAIN), eval_args=("--device", "cpu"))
    return TablesJob(repo=REPO, budget=budget, seeds=(0,), tables=("4",), rows=MINI_ROWS, results_root=tmp / "runs",
                     out_json=tmp / "out/paper_tables.json", out_md=tmp / "out/paper_tables.md", **kw)


def _calls(executor, script: str) -> list[list[str]]:
    return [a for s, a in executor.calls if s == script]


@pytest.mark.slow  # a minute or more on 2 cores: `make test-all` runs it
def test_miniature_is_resumed_without_retraining_the_finished_row(ag_tiny, tmp_path):
    job = _job(ag_tiny, tmp_path)
    first = InProcessExecutor(REPO)
    TablesRunner(job, first, progress=False, log=lambda line: None).run()
    assert len(_calls(first, "train.py")) == 2 and len(_calls(first, "eval.py")) == 2
    done = tmp_path / "runs/agplace-satellite/seed0"
    cut = tmp_path / "runs/no_mvmm-satellite/seed0"
    kept = {p: p.stat().st_mtime_ns for p in (done / "trained.json", *done.rglob("*.ckpt"))}
    kept_ckpt = json.loads((done / "trained.json").read_text())["checkpoint"]
    # cut off: the second row's training did not finish (its marker gone, its last.ckpt left), and the first
    # row's evaluation did not either
    (cut / "trained.json").unlink()
    (cut / "eval-plain.json").unlink()
    (done / "eval-plain.json").unlink()
    last = next(cut.rglob("last.ckpt")).resolve()

    again = InProcessExecutor(REPO)
    rep = TablesRunner(job, again, progress=False, log=lambda line: None).run()
    trains = _calls(again, "train.py")
    assert len(trains) == 1 and "configs/ablations/no_mvmm.yaml" in " ".join(trains[0])
    assert trains[0][trains[0].index("--ckpt_path") + 1] == str(last)  # resumed, not started over
    assert len(_calls(again, "eval.py")) == 2  # both unfinished evals rerun
    assert {p: p.stat().st_mtime_ns for p in kept} == kept  # the finished training untouched
    assert json.loads((done / "trained.json").read_text())["checkpoint"] == kept_ckpt

    on_disk = json.loads(job.out_json.read_text())
    assert on_disk == rep
    table4 = next(t for t in on_disk["tables"] if t["id"] == "4")
    for name in ("agplace", "no_mvmm"):
        cell = next(r for r in table4["rows"] if r["name"] == name)["cells"]["satellite"]
        assert cell["seeds"] == [0] and 0.0 <= cell["R@1"]["mean"] <= 100.0 and cell["R@1"]["sd"] is None
    mvmm = next(c for c in on_disk["claims"] if c["id"] == "mvmm")
    assert mvmm["verdict"] == cl.UNDETERMINED and mvmm["comparisons"][0]["seeds"] == [0]
    md = job.out_md.read_text()
    assert "full (AGPlace)" in md and "full w/o L_MVMM" in md and md == render_markdown(on_disk)
    assert f"{ag_tiny.resolve()}" in md and "1 epoch(s)" in md

    third = InProcessExecutor(REPO)  # everything finished: nothing runs
    TablesRunner(job, third, progress=False, log=lambda line: None).run()
    assert third.calls == []


# ----------------------------------------------------------------------------------- claims
def test_verdicts_on_hand_made_differences():
    assert cl.judge([3.0, 2.5, 3.5]) == cl.HOLDS  # mean 3.0 > 2 x 0.5
    assert cl.judge([-3.0, -2.5, -3.5]) == cl.FAILS
    assert cl.judge([1.0, -0.5, 2.0]) == cl.NOISE  # mean 0.83, sd 1.26
    assert cl.judge([2.0, 2.0]) == cl.HOLDS  # sd 0: any positive mean holds
    assert cl.judge([0.0, 0.0]) == cl.NOISE
    assert cl.judge([5.0]) == cl.UNDETERMINED and cl.judge([]) == cl.NOT_RUN
    m, s = cl.mean_sd([1.0, 2.0, 3.0])
    assert m == 2.0 and s == pytest.approx(1.0)  # the sample sd (ddof = 1)
    assert cl.combine([cl.HOLDS, cl.HOLDS]) == cl.HOLDS
    assert cl.combine([cl.HOLDS, cl.NOISE]) == cl.NOISE
    assert cl.combine([cl.HOLDS, cl.FAILS, cl.NOT_RUN]) == cl.FAILS
    assert cl.combine([cl.HOLDS, cl.NOT_RUN]) == cl.INCOMPLETE
    assert cl.combine([cl.HOLDS, cl.UNDETERMINED]) == cl.UNDETERMINED
    assert cl.combine([cl.NOT_RUN, cl.NOT_RUN]) == cl.NOT_RUN


def test_claims_pair_seeds_and_carry_the_papers_numbers():
    a, b = cl.CellRef("4", "agplace", "satellite"), cl.CellRef("4", "no_mvmm", "satellite")
    # B is higher on average over the seeds B has, but paired on the common seeds A wins by 4 +- 1
    values = {a: {0: 50.0, 1: 55.0, 2: 60.0}, b: {0: 45.0, 1: 52.0, 3: 99.0}}
    out = {c["id"]: c for c in cl.evaluate_claims(values)}
    comp = out["mvmm"]["comparisons"][0]
    assert comp["seeds"] == [0, 1] and comp["differences"] == [5.0, 3.0]
    assert comp["verdict"] == cl.HOLDS and out["mvmm"]["verdict"] == cl.HOLDS
    assert comp["paper"]["difference"] == pytest.approx(32.0 - 30.9)
    values[b] = {0: 51.0, 1: 54.0, 2: 62.0}  # A - B = -1, 1, -2: mean -0.67, sd 1.53
    assert cl.evaluate_claims(values)[[c.id for c in cl.CLAIMS].index("mvmm")]["verdict"] == cl.NOISE
    assert out["stage1"]["verdict"] == cl.NOT_RUN


def test_every_rows_paper_reference_is_transcribed():
    for t in TABLES:
        for r in t.rows:
            if t.paper_table and r.paper_row:
                for c in t.columns:
                    assert paper_cell(t.paper_table, r.paper_row, r.paper_columns.get(c, c))
    assert paper_cell("Table 6", "satellite + roadmap", "KITTI360-AG").r1 == 34.7
    assert len({(c.table, c.row, c.column) for c in PAPER_CELLS}) == len(PAPER_CELLS)


# ----------------------------------------------------------------------------------- selection, errors
def test_row_selection_and_the_full_plan():
    assert [r.key for r in select_rows(["4"], ["agplace", "4:no_mvmm"])] == ["4:agplace", "4:no_mvmm"]
    assert len(trainings_of(select_rows())) == 23
    assert training("agplace", "roadmap").overrides() == ["--data.maptypes", "[roadmap]", "--model.aerial",
                                                          "configs/model/aerial_road.yaml"]
    assert training("agplace", "both").overrides() == []  # the dataset config's two-encoder model
    with pytest.raises(PlanError, match="no row 'nope'"):
        select_rows(["4"], ["nope"])


def test_a_missing_config_file_stops_before_any_training(tmp_path, capsys):
    class Refuse:
        calls: typing.ClassVar[list] = []

        def run(self, script, args, log):
            raise AssertionError(f"{script} must not run")

        def help_text(self, script):
            return ""

    (tmp_path / "ag").mkdir()
    (tmp_path / "ag/meta.json").write_text("{}")
    budget = Budget(data_root=str(tmp_path / "ag"), dataset_config="configs/synthtown.yaml")
    job = TablesJob(repo=REPO, budget=budget, seeds=(0,), tables=("4",), rows=("agplace", "no_stage1"),
                    results_root=tmp_path / "runs", out_json=tmp_path / "t.json", out_md=tmp_path / "t.md")
    fake = tmp_path / "repo"  # the repository without configs/ablations/no_stage1.yaml
    for f in ("configs/synthtown.yaml", "configs/model/aerial_sat.yaml"):
        (fake / f).parent.mkdir(parents=True, exist_ok=True)
        (fake / f).write_text((REPO / f).read_text())
    job.repo = fake
    with pytest.raises(PlanError, match=r"configs/ablations/no_stage1\.yaml does not exist \(rows 4:no_stage1\)"):
        TablesRunner(job, Refuse(), progress=False).run()
    assert not (tmp_path / "runs").exists()
    code = tables_main(["--data-root", str(tmp_path / "ag"), "--results-root", str(tmp_path / "runs"),
                        "--out-json", str(tmp_path / "t.json"), "--out-md", str(tmp_path / "t.md"),
                        "--tables", "4", "--rows", "no_stage1", "--quiet"], executor=Refuse(), repo=fake)
    err = capsys.readouterr().err
    assert code == 2 and f"{fake}/configs/ablations/no_stage1.yaml does not exist" in err
    assert not (tmp_path / "runs").exists()


# ----------------------------------------------------------------------------------- a scripted executor
class Scripted:
    """Stands in for train.py / eval.py: writes a checkpoint with a validation score, or a metrics.json
    whose R@1 is given per training; its eval.py --help lacks --whiten."""

    def __init__(self, r1: dict[str, float]) -> None:
        self.r1, self.calls = r1, []

    def run(self, script: str, args: list[str], log: Path) -> None:
        self.calls.append((script, list(args)))
        if script == "train.py":
            root = Path(args[args.index("--trainer.default_root_dir") + 1]) / "logs/version_0/checkpoints"
            root.mkdir(parents=True, exist_ok=True)
            state = {"monitor": "val/R@1", "current_score": torch.tensor(50.0)}
            torch.save({"global_step": 2, "callbacks": {"ModelCheckpoint{'monitor': 'val/R@1'}": state}},
                       root / "best-epoch=0-step=2.ckpt")
            torch.save({"global_step": 2, "callbacks": {}}, root / "latest.ckpt")
            (root / "last.ckpt").symlink_to("latest.ckpt")
            return
        if "--whiten" in args:
            raise StepFailed("eval.py exited with status 2: unrecognized --whiten")
        out = Path(args[args.index("--out") + 1])
        out.mkdir(parents=True, exist_ok=True)
        name = next(k for k in self.r1 if f"/{k}-" in args[args.index("--out") + 1])
        maps = args[args.index("--maptype") + 1:args.index("--drop")]
        rows = [{"maptype": m, "drop": "none", "thresholds": {"25": {"recall": {"1": self.r1[name], "5": 90.0,
                                                                                 "10": 95.0}}}} for m in maps]
        (out / "metrics.json").write_text(json.dumps({"results": rows, "environment": {"cpu": "Test CPU 9000"}}))

    def help_text(self, script: str) -> str:
        return "usage: eval.py [--tta {none,dihedral}]"


def test_without_eval_whiten_only_the_whitening_rows_fail(tmp_path):
    (tmp_path / "ag").mkdir()
    (tmp_path / "ag/meta.json").write_text(json.dumps({"dataset": "synthtown", "maptypes": ["satellite"]}))
    budget = Budget(data_root=str(tmp_path / "ag"))
    job = TablesJob(repo=REPO, budget=budget, seeds=(0, 1), tables=("whitening",), rows=("agplace", "agplace_whiten"),
                    results_root=tmp_path / "runs", out_json=tmp_path / "t.json", out_md=tmp_path / "t.md")
    runner = TablesRunner(job, Scripted({"agplace": 40.0}), progress=False, log=lambda line: None)
    rep = runner.run()
    assert {f["step"] for f in runner.failures} == {"eval whiten"}
    assert len(runner.failures) == 4  # 2 trainings x 2 seeds
    assert "no --whiten option" in runner.failures[0]["error"]
    rows = {r["name"]: r for r in next(t for t in rep["tables"] if t["id"] == "whitening")["rows"]}
    assert rows["agplace"]["cells"]["satellite"]["R@1"] == {"mean": 40.0, "sd": 0.0, "n": 2, "values": [40.0, 40.0]}
    assert "R@1" not in rows["agplace_whiten"]["cells"]["satellite"]
    assert "no --whiten option" in job.out_md.read_text()
    # --report-only renders the same Markdown from the JSON alone
    job.out_md.unlink()
    assert tables_main(["--report-only", "--out-json", str(job.out_json), "--out-md", str(job.out_md)]) == 0
    assert job.out_md.read_text() == render_markdown(load_report(job.out_json))


def test_a_changed_spec_moves_the_old_run_aside(tmp_path):
    (tmp_path / "ag").mkdir()
    (tmp_path / "ag/meta.json").write_text("{}")

    def job(epochs):
        return TablesJob(repo=REPO, budget=Budget(data_root=str(tmp_path / "ag"), epochs=epochs), seeds=(0,),
                         tables=("4",), rows=("agplace",), results_root=tmp_path / "runs",
                         out_json=tmp_path / "t.json", out_md=tmp_path / "t.md")

    ex = Scripted({"agplace": 30.0})
    TablesRunner(job(1), ex, progress=False, log=lambda line: None).run()
    TablesRunner(job(1), ex, progress=False, log=lambda line: None).run()
    assert len([c for c in ex.calls if c[0] == "train.py"]) == 1  # reused
    TablesRunner(job(2), ex, progress=False, log=lambda line: None).run()
    assert len([c for c in ex.calls if c[0] == "train.py"]) == 2  # another budget: trained again
    assert [p.name for p in (tmp_path / "runs/agplace-satellite").iterdir() if ".stale-" in p.name]


def test_runs_of_an_earlier_report_are_carried_not_retrained(tmp_path):
    """Seeds finished elsewhere (their folders gone) come from the earlier report's JSON; the rest train."""
    (tmp_path / "ag").mkdir()
    (tmp_path / "ag/meta.json").write_text(json.dumps({"dataset": "synthtown", "maptypes": ["satellite"],
                                                       "counts": {"train": 10, "test": 4}}))

    def job(root: str, seeds, carry=None, epochs=1):
        return TablesJob(repo=REPO, budget=Budget(data_root=str(tmp_path / "ag"), epochs=epochs), seeds=seeds,
                         tables=("4",), rows=("agplace", "no_mvmm"), results_root=tmp_path / root,
                         out_json=tmp_path / f"{root}.json", out_md=tmp_path / f"{root}.md", carry_from=carry)

    first = Scripted({"agplace": 40.0, "no_mvmm": 30.0})
    TablesRunner(job("elsewhere", (0, 1)), first, progress=False, log=lambda line: None).run()
    earlier = tmp_path / "elsewhere.json"
    ex = Scripted({"agplace": 46.0, "no_mvmm": 31.0})  # seed 2, here
    rep = TablesRunner(job("here", (0, 1, 2), earlier), ex, progress=False, log=lambda line: None).run()
    trained = [a[a.index("--seed_everything") + 1] for s, a in ex.calls if s == "train.py"]
    assert trained == ["2", "2"]  # seeds 0 and 1 carried, not retrained
    cell = next(r for r in rep["tables"][0]["rows"] if r["name"] == "agplace")["cells"]["satellite"]
    assert cell["seeds"] == [0, 1, 2] and cell["R@1"]["values"] == [40.0, 40.0, 46.0]
    assert cell["R@1"]["mean"] == pytest.approx(42.0)
    states = {(r["training"], r["seed"]): r["state"] for r in rep["runs"] if r["training"].endswith("satellite")}
    assert states[("agplace-satellite", 0)] == "carried" and states[("agplace-satellite", 2)] == "evaluated"
    assert rep["carried_from"]["report"] == str(earlier) and rep["carried_from"]["runs"] == 4
    assert "4 run(s) are taken from the earlier report" in (tmp_path / "here.md").read_text()
    assert {r["cpu"] for r in rep["runs"] if r["state"] in ("carried", "evaluated")} == {"Test CPU 9000"}
    assert "CPUs of the finished runs: Test CPU 9000 (6)." in (tmp_path / "here.md").read_text()
    # a report carried again keeps its carried runs; nothing is retrained
    again = Scripted({})
    TablesRunner(job("third", (0, 1, 2), tmp_path / "here.json"), again, progress=False, log=lambda line: None).run()
    assert [c for c in again.calls if c[0] == "train.py"] == []

    # a run recorded with another spec hash is not carried (it would be trained)
    bad = json.loads(earlier.read_text())
    for r in bad["runs"]:
        r["hash"] = "0" * 16
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    _, runs = TablesRunner(job("x", (0,), tmp_path / "bad.json"), Scripted({}), progress=False).statuses()
    assert {r["state"] for r in runs} == {"not run"}
    # another budget or dataset is refused, naming the file
    with pytest.raises(PlanError, match=r"elsewhere\.json: made with another budget \(epochs 1 there, 2 here\)"):
        TablesRunner(job("y", (0,), earlier, epochs=2), Scripted({}), progress=False).run()
    (tmp_path / "ag/meta.json").write_text(json.dumps({"dataset": "synthtown", "maptypes": ["satellite"],
                                                       "counts": {"train": 11, "test": 4}}))
    with pytest.raises(PlanError, match=r"elsewhere\.json: made on another dataset \(counts"):
        TablesRunner(job("z", (0,), earlier), Scripted({}), progress=False).run()
    assert not (tmp_path / "y").exists() and not (tmp_path / "z").exists()
    # the same streets rendered at another sensor resolution (a synthtown source) are another dataset
    town = tmp_path / "town"
    town.mkdir()
    preset = {"name": "demo", "extent_m": 700.0, "image_size": [352, 94], "lidar_beams": 64, "lidar_columns": 720}
    (town / "synthtown.json").write_text(json.dumps({"params": {"seed": 0, "lat": 1.0, "lon": 2.0,
                                                                "gnss_noise_m": 0.0}, "preset": preset}))
    (tmp_path / "ag/meta.json").write_text(json.dumps({"dataset": "synthtown", "maptypes": ["satellite"],
                                                       "counts": {"train": 10, "test": 4},
                                                       "source_root": str(town)}))
    with pytest.raises(PlanError, match=r"made on another dataset \(town None there, .*'image_size': \[352, 94\]"):
        TablesRunner(job("w", (0,), earlier), Scripted({}), progress=False).run()
    TablesRunner(job("v", (0,), None), Scripted({"agplace": 40.0, "no_mvmm": 30.0}), progress=False,
                 log=lambda line: None).run()
    assert json.loads((tmp_path / "v.json").read_text())["dataset"]["town"] == {
        "seed": 0, "lat": 1.0, "lon": 2.0, "gnss_noise_m": 0.0, "extent_m": 700.0, "image_size": [352, 94],
        "lidar_beams": 64, "lidar_columns": 720}
    md = (tmp_path / "v.md").read_text()
    assert "built from a synthtown of seed 0 (700 m, camera 352 x 94, LiDAR 64 x 720)" in md
