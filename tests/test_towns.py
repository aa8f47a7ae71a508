"""benchmarks/towns.py (agplace.experiments.towns): two tiny towns end to end, cut off and rerun (the finished
training untouched, the cut one resumed from its last.ckpt, only the missing eval rerun, the town and dataset
steps skipped; a third run does nothing); the aggregation on hand-made numbers; a variant whose option eval.py
lacks is skipped with a note while a failing step stops only its town; bad arguments are one error line."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import pytest
import torch
from conftest import REPO, TINY_TRAIN_CLI

from agplace.experiments.executor import InProcessExecutor, StepFailed
from agplace.experiments.towns import VARIANTS, DatasetTools, main, missing_options
from agplace.experiments.towns_report import aggregate, load_report, render_markdown

pytestmark = pytest.mark.usefixtures("one_thread")

TINY_TRAIN = ["--trainer.accelerator", "cpu", "--trainer.limit_train_batches", "2",
              "--trainer.limit_val_batches", "1"]


def _argv(tmp: Path, *extra: str) -> list[str]:
    return ["--seeds", "1", "2", "--preset", "tiny", "--tile-size", "320", "--grid", "25", "--epochs", "1",
            "--town-workers", "2", "--config-args", " ".join(TINY_TRAIN_CLI),
            "--train-args", " ".join(TINY_TRAIN), "--eval-args", "--device cpu",
            "--variants", "frames", "grid", "--cross", "1:2", "--tuning-seeds", "0",
            "--root", str(tmp / "root"), "--out-json", str(tmp / "out/towns.json"),
            "--out-md", str(tmp / "out/towns.md"), *extra]


def _calls(executor, script: str) -> list[list[str]]:
    return [a for s, a in executor.calls if s == script]


def _out_of(args: list[str]) -> str:
    return Path(args[args.index("--out") + 1]).name


def _r1(metrics: Path, maptype: str, drop: str, reranked: bool = False) -> float:
    rows = json.loads(metrics.read_text())["results"]
    return next(r for r in rows if r["maptype"] == maptype and r["drop"] == drop
                and (r.get("method") == "rerank-geometric") == reranked)["thresholds"]["25"]["recall"]["1"]


@pytest.mark.slow  # a minute or more on 2 cores: `make test-all` runs it
def test_two_tiny_towns_are_cut_off_and_resumed(tmp_path, capsys):
    root, out_json, out_md = tmp_path / "root", tmp_path / "out/towns.json", tmp_path / "out/towns.md"
    ex, tools = InProcessExecutor(REPO), DatasetTools(REPO)
    assert main(_argv(tmp_path), executor=ex, tools=tools) == 0
    assert [c[0] for c in tools.calls] == ["synthtown", "build", "verify"] * 2
    build = " ".join(tools.calls[1])
    assert (f"--source local --tiles {root}/towns/tiny-1/tiles" in build
            and "--size 320 --rate 0 --grid 25" in build)
    assert len(_calls(ex, "train.py")) == 2
    assert sorted(_out_of(a) for a in _calls(ex, "eval.py")) == ["cross-2-frames", "eval-frames",
                                                                 "eval-frames",
                                                                 "eval-grid", "eval-grid"]
    cross_call = next(a for a in _calls(ex, "eval.py") if _out_of(a) == "cross-2-frames")
    assert cross_call[cross_call.index("--data.root") + 1] == str(root / "towns/tiny-2-ag")
    assert "--baseline" not in cross_call and "tiny-1/seed0" in cross_call[cross_call.index("--ckpt") + 1]
    err = capsys.readouterr().err
    assert "[towns] town tiny-1: started" in err and "[towns] eval tiny-2 seed 0 grid: finished in" in err

    rep = json.loads(out_json.read_text())
    assert ([t["seed"] for t in rep["towns"]] == [1, 2]
            and [t["identity"]["seed"] for t in rep["towns"]] == [1, 2])
    assert rep["tuning_seeds"]["seeds"] == [0] and rep["reported_seeds"] == [1, 2] and rep["failures"] == []
    assert len(rep["cpus"]) == 1 and rep["cpus"][0]
    by_name = {v["name"]: v for v in rep["variants"]}
    assert set(by_name) == {"frames", "grid"}
    # 3 map types x 3 sensor sets; the grid's re-ranked rows (no LiDAR-failing one: nothing to check);
    # the floor
    assert len(by_name["frames"]["rows"]) == 9 + 6 and len(by_name["grid"]["rows"]) == 9 + 6
    assert all(r.get("position_m") for r in by_name["grid"]["rows"])  # every grid row: its position error
    # 320 px tiles hold 3.1 m off the crop's centre
    curve = by_name["frames"]["curve"]
    assert curve["offsets_m"] == [0.0, 2.5] and set(curve["R@1"]) == {"satellite", "roadmap", "both"}
    curves = [json.loads((root / f"runs/tiny-{t}/seed0/eval-frames/metrics.json").read_text())["offset_curve"]
              for t in (1, 2)]
    both0 = [c["R@1"]["both"][0] for c in curves]
    assert curve["R@1"]["both"][0]["mean"] == pytest.approx(statistics.mean(both0))
    assert "R@1 against the query-to-tile offset" in out_md.read_text()
    for name, v in by_name.items():
        assert len(v["floor"]) == (3 if v["baseline"] else 0)
        for row in v["rows"]:  # each town's value is its metrics.json's; mean and sd over the two towns
            per = [_r1(root / f"runs/tiny-{t}/seed0/eval-{name}/metrics.json", row["maptype"], row["drop"],
                       row.get("reranked", False)) for t in (1, 2)]
            assert [t["R@1"]["mean"] for t in row["towns"]] == per and all(0.0 <= x <= 100.0 for x in per)
            assert row["over_towns"]["R@1"]["mean"] == pytest.approx(statistics.mean(per))
            assert row["over_towns"]["R@1"]["sd"] == pytest.approx(statistics.stdev(per))
            assert "over_train_seeds" not in row  # one training seed
        for block in (*v["floor"], v["chance"]):
            assert [t["town"] for t in block["towns"]] == [1, 2]
            assert all(0.0 <= t[k]["mean"] <= 100.0 for t in block["towns"] for k in ("R@1", "R@5", "R@10"))
    assert by_name["grid"]["cross"] == [] and len(by_name["frames"]["cross"]) == 1
    cross = by_name["frames"]["cross"][0]
    assert (cross["train_town"], cross["eval_town"], cross["train_seed"]) == (1, 2, 0)
    sat = next(r for r in cross["rows"] if r["maptype"] == "satellite" and r["drop"] == "none")
    assert sat["cross"]["R@1"] == _r1(root / "runs/tiny-1/seed0/cross-2-frames/metrics.json", "satellite",
                                      "none")
    assert sat["same_town"]["R@1"] == _r1(root / "runs/tiny-1/seed0/eval-frames/metrics.json", "satellite",
                                          "none")
    assert sat["eval_town_model"]["R@1"] == _r1(root / "runs/tiny-2/seed0/eval-frames/metrics.json",
                                                "satellite",
                                                "none")
    md = out_md.read_text()
    assert (md == render_markdown(rep) and "| satellite | camera + LiDAR |" in md
            and "chance (random ranking)" in md)
    assert ("geometric floor (LiDAR + heading)" in md
            and "tuning towns (the towns choices were made on): 0" in md)
    assert "R@1 per town (1 / 2)" in md and "| 1 -> 2 (seed 0) | satellite | camera + LiDAR |" in md

    # cut off: town 2's training did not finish (its marker gone, last.ckpt left), nor town 1's grid eval
    done, cut = root / "runs/tiny-1/seed0", root / "runs/tiny-2/seed0"
    kept = {p: p.stat().st_mtime_ns for p in (done / "trained.json", *done.rglob("*.ckpt"))}
    cut_ckpt = json.loads((cut / "trained.json").read_text())["checkpoint"]
    (cut / "trained.json").unlink()
    (done / "eval-grid.json").unlink()
    last = next(cut.rglob("last.ckpt")).resolve()
    again, tools2 = InProcessExecutor(REPO), DatasetTools(REPO)
    assert main(_argv(tmp_path), executor=again, tools=tools2) == 0
    assert tools2.calls == []  # the town and dataset steps are finished
    trains = _calls(again, "train.py")
    assert len(trains) == 1 and trains[0][trains[0].index("--data.root") + 1] == str(root / "towns/tiny-2-ag")
    assert trains[0][trains[0].index("--ckpt_path") + 1] == str(last)  # resumed, not started over
    assert {p: p.stat().st_mtime_ns for p in kept} == kept  # the finished training untouched
    # the resumed run chose the checkpoint it had (nothing left to train), so its evals stand
    assert json.loads((cut / "trained.json").read_text())["checkpoint"] == cut_ckpt
    assert [(a[a.index("--ckpt") + 1].split("/runs/")[1].split("/")[0], _out_of(a))
            for a in _calls(again, "eval.py")] == [("tiny-1", "eval-grid")]
    assert "eval tiny-1 seed 0 frames: finished earlier, skipped" in capsys.readouterr().err

    third, tools3 = InProcessExecutor(REPO), DatasetTools(REPO)
    assert main(_argv(tmp_path), executor=third, tools=tools3) == 0
    assert third.calls == [] and tools3.calls == []
    assert main(_argv(tmp_path, "--dry-run"), executor=third, tools=tools3) == 0
    assert "0 of 11 steps to run" in capsys.readouterr().out and third.calls == []
    out_md.unlink()
    assert main(["--report-only", "--out-json", str(out_json), "--out-md", str(out_md)]) == 0
    assert out_md.read_text() == render_markdown(load_report(out_json))


# ----------------------------------------------------------------------------------- aggregation
def test_aggregation_over_towns_and_training_seeds():
    per_town = {1: {0: {"R@1": 40.0, "R@5": 60.0, "R@10": 70.0}, 1: {"R@1": 50.0, "R@5": 62.0, "R@10": 72.0}},
                2: {0: {"R@1": 60.0, "R@5": 80.0, "R@10": 90.0}, 1: {"R@1": 80.0, "R@5": 84.0, "R@10": 94.0}}}
    agg = aggregate(per_town)
    assert [t["R@1"]["mean"] for t in agg["towns"]] == [45.0, 70.0]
    assert agg["towns"][0]["R@1"]["sd"] == pytest.approx(50 ** 0.5)  # |40 - 50| / sqrt(2)
    assert agg["towns"][1]["seeds"] == {"0": per_town[2][0], "1": per_town[2][1]}
    towns = agg["over_towns"]["R@1"]
    assert (towns["mean"], towns["n"], towns["values"]) == (57.5, 2, [45.0, 70.0])
    assert towns["sd"] == pytest.approx(25 / 2 ** 0.5)
    seeds = agg["over_train_seeds"]["R@1"]  # seed 0: (40 + 60) / 2, seed 1: (50 + 80) / 2
    assert (seeds["values"] == [50.0, 65.0] and seeds["mean"] == 57.5
            and seeds["sd"] == pytest.approx(15 / 2 ** 0.5))
    assert agg["over_towns"]["R@5"]["mean"] == pytest.approx((61.0 + 82.0) / 2)
    one = aggregate({3: {0: {"R@1": 10.0, "R@5": 20.0, "R@10": 30.0}}})
    assert one["over_towns"]["R@1"] == {"mean": 10.0, "sd": None, "n": 1, "values": [10.0]}
    assert "over_train_seeds" not in one
    assert aggregate({})["over_towns"]["R@1"] == {"mean": None, "sd": None, "n": 0, "values": []}


def test_missing_options_read_eval_help():
    tta = next(v for v in VARIANTS if v.name == "frames-tta")
    assert missing_options(tta, "  --database {frames,grid}\n  --tta {none,dihedral}") == []
    assert missing_options(tta, "  --database {frames,grid}\n  --tta-mode X\n  --no-tta") == ["--tta"]


# ----------------------------------------------------------------------------------- scripted steps
class FakeTools:
    """Stands in for datasets_tools: writes a town's synthtown.json and a dataset's meta.json;
    fails the build of
    the towns in ``fail``."""

    def __init__(self, fail: tuple[str, ...] = ()) -> None:
        self.fail, self.calls = fail, []

    def run(self, args: list[str], log: Path) -> None:
        self.calls.append(list(args))
        out = Path(args[args.index("--out") + 1]) if "--out" in args else None
        if args[0] == "synthtown":
            out.mkdir(parents=True, exist_ok=True)
            seed = int(args[args.index("--seed") + 1])
            (out / "synthtown.json").write_text(json.dumps({"params": {"seed": seed},
                                                            "preset": {"name": "tiny", "extent_m": 150.0}}))
        elif args[0] == "build":
            if out.name in self.fail:
                raise StepFailed(f"datasets_tools build exited with status 2 (log: {log})")
            out.mkdir(parents=True, exist_ok=True)
            (out / "meta.json").write_text(json.dumps({"source_root": args[args.index("--root") + 1],
                                                       "counts": {"train": 10, "test": 4}}))


class Scripted:
    """Stands in for train.py (a best checkpoint with a validation score and a last.ckpt) and eval.py (a
    metrics.json whose R@1 is ``10 x town + training seed``); its eval.py --help lacks --tta."""

    def __init__(self) -> None:
        self.calls = []

    def run(self, script: str, args: list[str], log: Path) -> None:
        self.calls.append((script, list(args)))
        if script == "train.py":
            ckpts = Path(args[args.index("--trainer.default_root_dir") + 1]) / "logs/version_0/checkpoints"
            ckpts.mkdir(parents=True, exist_ok=True)
            state = {"monitor": "val/R@1", "current_score": torch.tensor(50.0)}
            torch.save({"global_step": 2, "callbacks": {"ModelCheckpoint": state}},
                       ckpts / "best-epoch=0-step=2.ckpt")
            torch.save({"global_step": 2, "callbacks": {}}, ckpts / "last.ckpt")
            return
        out = Path(args[args.index("--out") + 1])
        town = int(args[args.index("--data.root") + 1].split("-")[-2])
        seed = int(Path(args[args.index("--ckpt") + 1]).parts[-6].removeprefix("seed"))
        rec = {"25": {"recall": {"1": 10.0 * town + seed, "5": 80.0, "10": 90.0}}}
        rows = [{"maptype": m, "drop": d, "thresholds": rec} for m in ("satellite", "roadmap", "both")
                for d in ("none", "image", "lidar")]
        metrics = {"results": rows, "chance": {"25": {"recall": {"1": 5.0, "5": 20.0, "10": 35.0}}},
                   "environment": {"cpu": "Test CPU 9000", "cpu_capability": "AVX2"}}
        if "--baseline" in args:
            metrics["baseline_results"] = [{"maptype": m, "thresholds": {"25": {"recall": {"1": 30.0,
                                                                                          "5": 50.0,
                                                                                          "10": 60.0}}}}
                                           for m in ("satellite", "roadmap", "both")]
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(metrics))

    def help_text(self, script: str) -> str:
        return "usage: eval.py [--database {frames,grid}] [--baseline {geometric}] [--offset-curve M ...]"


def _scripted_argv(tmp: Path, *extra: str) -> list[str]:
    return ["--seeds", "1", "2", "3", "--preset", "tiny", "--train-seeds", "0", "1", "--variants", "frames",
            "frames-tta", "--cross", "1:2", "--root", str(tmp / "root"), "--out-json", str(tmp / "t.json"),
            "--out-md", str(tmp / "t.md"), *extra]


def test_a_missing_eval_option_skips_its_variant_and_a_failure_stops_only_its_town(tmp_path, capsys):
    tools, ex = FakeTools(fail=("tiny-2-ag",)), Scripted()
    assert main(_scripted_argv(tmp_path), executor=ex, tools=tools) == 1
    evals = [a for s, a in ex.calls if s == "eval.py"]
    assert len(evals) == 4 and not any("--tta" in a for a in evals)  # towns 1 and 3 x 2 seeds, frames only
    assert [a[a.index("--seed_everything") + 1] for s, a in ex.calls
            if s == "train.py"] == ["0", "1", "0", "1"]
    rep = json.loads((tmp_path / "t.json").read_text())
    assert ([f["step"] for f in rep["failures"]] == ["dataset tiny-2"]
            and "status 2" in rep["failures"][0]["error"])
    tta = next(v for v in rep["variants"] if v["name"] == "frames-tta")
    assert tta["skipped"] == "eval.py --help does not list --tta"
    md = (tmp_path / "t.md").read_text()
    assert ("Not run: eval.py --help does not list --tta." in md
            and "- dataset tiny-2: datasets_tools build" in md)
    frames = next(v for v in rep["variants"] if v["name"] == "frames")
    row = frames["rows"][0]
    assert ([t["town"] for t in row["towns"]] == [1, 3]
            and [t["R@1"]["mean"] for t in row["towns"]] == [10.5, 30.5])
    assert (row["over_towns"]["R@1"]["mean"] == 20.5
            and row["over_train_seeds"]["R@1"]["values"] == [20.0, 21.0])
    assert frames["floor"][0]["over_towns"]["R@1"] == {"mean": 30.0, "sd": 0.0, "n": 2,
                                                       "values": [30.0, 30.0]}
    assert frames["chance"]["over_towns"]["R@1"]["mean"] == 5.0 and frames["cross"] == []
    err = capsys.readouterr().err
    assert "variant frames-tta: not run (eval.py --help does not list --tta)" in err
    assert "cross tiny-1 seed 0 on tiny-2 frames: not run (dataset tiny-2 did not finish)" in err
    # the instruction set beside the model name (one name covers AVX-512 and AVX2 machines); the
    # paper-tables test's reports, which lack it, give the name alone
    assert {r["cpu"] for r in rep["runs"] if r["state"] == "evaluated"} == {"Test CPU 9000 (AVX2)"}

    # the build works now: only town 2 and the cross row run; other eval arguments redo the evals,
    # not the training
    tools2, ex2 = FakeTools(), Scripted()
    assert main(_scripted_argv(tmp_path), executor=ex2, tools=tools2) == 0
    assert [c[0] for c in tools2.calls] == ["build", "verify"]
    assert sorted(Path(a[a.index("--out") + 1]).name for s, a in ex2.calls if s == "eval.py") == [
        "cross-2-frames", "eval-frames", "eval-frames"]
    ex3 = Scripted()
    assert main(_scripted_argv(tmp_path, "--eval-args", "--examples 2"), executor=ex3, tools=FakeTools()) == 0
    assert [s for s, a in ex3.calls] == ["eval.py"] * 7  # 3 towns x 2 seeds + the cross row
    assert all(a[-2:] == ["--examples", "2"] for s, a in ex3.calls)


def test_bad_arguments_are_one_error_line(tmp_path, capsys):
    ex, tools = Scripted(), FakeTools()
    base = ["--root", str(tmp_path / "root"), "--out-json", str(tmp_path / "t.json"),
            "--out-md", str(tmp_path / "t.md")]
    assert main(["--seeds", "1", "2", "--cross", "1:3", *base], executor=ex, tools=tools) == 2
    assert "--cross 1:3: two different towns of --seeds (1 2)" in capsys.readouterr().err
    assert main(["--seeds", "1", "--config", "configs/nope.yaml", *base], executor=ex, tools=tools) == 2
    assert "--config configs/nope.yaml: file not found" in capsys.readouterr().err
    assert main(["--seeds", "1", "--cross", "1:2", "--variants", "grid", *base], executor=ex,
                tools=tools) == 2
    assert "--cross needs one of the variants frames, frames-tta" in capsys.readouterr().err
    assert (main(base, executor=ex, tools=tools) == 2
            and "--seeds: give the town seeds" in capsys.readouterr().err)
    with pytest.raises(SystemExit) as e:
        main(["--seeds", "1", "--cross", "12", *base], executor=ex, tools=tools)
    assert e.value.code == 2 and "expected TRAIN_TOWN:EVAL_TOWN" in capsys.readouterr().err
    assert main(["--report-only", *base]) == 2 and "no report yet" in capsys.readouterr().err

    class Broken(Scripted):
        def help_text(self, script: str) -> str:
            return "Traceback (most recent call last):\nImportError: no module named torch"

    assert main(["--seeds", "1", *base], executor=Broken(), tools=tools) == 2
    assert "eval.py --help printed no usage" in capsys.readouterr().err
    assert ex.calls == [] and tools.calls == [] and not (tmp_path / "root").exists()


def test_build_args_join_the_dataset_command_and_its_identity(tmp_path):
    """--build-args: appended to the build command, so a dataset built without them is built again (another
    hash); recorded in the report's header only when given."""
    from agplace.experiments.towns import dataset_step, job_of, parser

    base = ["--seeds", "1", "--root", str(tmp_path)]
    plain = job_of(parser().parse_args(base))
    moved = job_of(parser().parse_args([*base, "--build-args=--position-offsets /x/off.csv"]))
    cmd = dataset_step(moved, 1).commands[0]
    assert cmd[0] == "build" and cmd[-2:] == ["--position-offsets", "/x/off.csv"]
    assert dataset_step(plain, 1).hash() != dataset_step(moved, 1).hash()
    assert plain.build_args == () and dataset_step(plain, 1).commands[0][-1] != "/x/off.csv"
    # {seed}: each town its own file
    per_town = job_of(parser().parse_args([*base, "--build-args=--position-offsets /x/demo-{seed}.csv"]))
    assert [dataset_step(per_town, s).commands[0][-1] for s in (1, 12)] == ["/x/demo-1.csv", "/x/demo-12.csv"]


def test_a_towns_root_through_a_link_is_the_same_towns(tmp_path):
    """--towns-root and --root reached through a symbolic link name the real folders: a benchmark that shares
    another's towns through a link finds their town and dataset steps finished instead of making them again
    (their identity is their commands, which hold these paths)."""
    from agplace.experiments.towns import dataset_step, job_of, parser, town_step

    real = tmp_path / "real"
    (real / "towns").mkdir(parents=True)
    (tmp_path / "link").symlink_to(real, target_is_directory=True)
    own = job_of(parser().parse_args(["--seeds", "1", "--root", str(real)]))
    shared = job_of(parser().parse_args(["--seeds", "1", "--root", str(tmp_path / "other"),
                                         "--towns-root", str(tmp_path / "link" / "towns")]))
    linked = job_of(parser().parse_args(["--seeds", "1", "--root", str(tmp_path / "link")]))
    for job in (shared, linked):
        assert job.town_dir(1) == own.town_dir(1) == real.resolve() / "towns" / "demo-1"
        assert town_step(job, 1).hash() == town_step(own, 1).hash()
        assert dataset_step(job, 1).hash() == dataset_step(own, 1).hash()
