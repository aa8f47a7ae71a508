"""Evaluation end to end on a checkpoint trained a few steps on synthtown tiny: every artifact, the sensor
drops and map types, the grid database, clear errors for bad input; the library call
(agplace.evaluation.evaluate) and the command over it (eval.py) give the same report."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import eval as agp_eval
from agplace.data import load_ag_dataset
from agplace.retrieval import chance_recall, recall_result

ROOT = Path(__file__).resolve().parents[1]
CFG = str(ROOT / "configs/synthtown.yaml")
SMALL = ["--data.image_short_side", "48", "--data.tile_resize", "64", "--data.num_workers", "0", "--quiet"]


@pytest.fixture(scope="module")
def full_report(tiny_checkpoint, ag_tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    metrics = agp_eval.main(["--config", CFG, "--ckpt", str(tiny_checkpoint), "--data.root", str(ag_tiny),
                             "--maptype", "satellite", "roadmap", "both", "--drop", "none", "image", "lidar",
                             "--thresholds", "10", "25", "--embedding", "pca", "--out", str(out), *SMALL])
    return out, metrics


@pytest.mark.slow  # a minute or more on 2 cores: `make test-all` runs it
def test_eval_writes_every_artifact(full_report, ag_tiny, tiny_checkpoint):
    out, metrics = full_report
    for name in ("metrics.json", "per_query.csv", "recall_curve.png", "retrieval_examples.png", "embedding.png",
                 "table.txt"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for png in ("recall_curve.png", "retrieval_examples.png", "embedding.png"):
        img = cv2.imread(str(out / png))
        assert img is not None and img.shape[0] > 200 and img.shape[1] > 300, png
    saved = json.loads((out / "metrics.json").read_text())
    n_test = len(load_ag_dataset(ag_tiny, val_ratio=0.1).split("test"))
    assert saved["split"] == "test" and saved["database"] == "frames" and saved["dataset"] == "synthtown"
    assert saved["checkpoint"] == str(tiny_checkpoint.resolve()) and saved["thresholds_m"] == [10.0, 25.0]
    assert saved["counts"]["queries"] == n_test == saved["counts"]["database"]
    assert len(saved["git"]["commit"]) == 40
    import torch
    env = saved["environment"]  # where a seeded table is expected to repeat: same CPU and builds
    assert env["packages"]["torch"] == torch.__version__.split("+")[0] and env["cpu"] and env["cpu_count"] >= 1
    assert env["cpu_capability"] == torch.backends.cpu.get_cpu_capability() != ""  # e.g. AVX2 vs AVX512
    assert saved["model_selection"]["val_ratio"] == 0.1
    combos = {(r["maptype"], r["drop"]) for r in saved["results"]}
    assert combos == {(m, d) for m in ("satellite", "roadmap", "both") for d in ("none", "image", "lidar")}
    for r in saved["results"]:
        for t in ("10", "25"):
            rec = r["thresholds"][t]["recall"]
            assert 0 <= rec["1"] <= rec["5"] <= rec["10"] <= 100
        assert "AR@1" in r["cross_drive"]
    assert metrics["results"][0]["thresholds"]["25"]["recall"][1] == saved["results"][0]["thresholds"]["25"]["recall"]["1"]
    text = (out / "table.txt").read_text()
    assert "camera failing" in text and "LiDAR failing" in text and "both" in text and "chance" in text
    xy = np.array([f.xy for f in load_ag_dataset(ag_tiny, val_ratio=0.1).split("test")])
    assert saved["chance"]["25"]["recall"]["5"] == pytest.approx(chance_recall(xy, xy, (5,), 25.0)[5])


def test_per_query_csv_reproduces_the_recall(full_report):
    """R@K recomputed from the CSV's first-match ranks equals metrics.json, per map type and drop."""
    out, _ = full_report
    saved = json.loads((out / "metrics.json").read_text())
    rows = list(csv.DictReader((out / "per_query.csv").open()))
    assert len(rows) == 9 * saved["counts"]["queries"]
    for r in saved["results"]:
        mine = [x for x in rows if x["maptype"] == r["maptype"] and x["drop"] == r["drop"]]
        ranks = np.array([int(x["first_match_rank_25m"]) for x in mine])
        nearest = np.array([float(x["nearest_db_distance_m"]) for x in mine])
        counted = nearest <= 25.0
        t = r["thresholds"]["25"]
        assert t["queries"] == counted.sum()
        for k in (1, 5, 10):
            expect = 100.0 * ((ranks > 0) & (ranks <= k) & counted).sum() / counted.sum()
            assert t["recall"][str(k)] == pytest.approx(expect)
        top1 = np.array([float(x["top1_distance_m"]) for x in mine])
        assert t["recall"]["1"] == pytest.approx(100.0 * (top1[counted] <= 25.0).mean(), abs=1e-6)


def test_sensor_drops_change_the_descriptor(full_report):
    """Zeroed camera and empty cloud are real inputs: their ground descriptors differ from the full ones,
    so the three rankings cannot all coincide."""
    out, _ = full_report
    rows = list(csv.DictReader((out / "per_query.csv").open()))
    by = {d: [x["top1_db_index"] for x in rows if x["maptype"] == "satellite" and x["drop"] == d]
          for d in ("none", "image", "lidar")}
    assert by["none"] != by["image"] or by["none"] != by["lidar"]


def test_grid_database_and_single_maptype(tiny_checkpoint, ag_tiny, tmp_path):
    metrics = agp_eval.main(["--config", CFG, "--ckpt", str(tiny_checkpoint), "--data.root", str(ag_tiny),
                             "--database", "grid", "--maptype", "roadmap", "--embedding", "pca",
                             "--out", str(tmp_path), *SMALL])
    n_grid = json.loads((ag_tiny / "meta.json").read_text())["counts"]["grid_points"]
    assert metrics["database"] == "grid" and metrics["counts"]["database"] == n_grid > 0
    assert [r["maptype"] for r in metrics["results"]] == ["roadmap"]
    # the KD-tree counts: with a 25 m grid every query has a grid point within 25 m
    assert metrics["results"][0]["thresholds"]["25"]["without_positive"] == 0
    assert (tmp_path / "retrieval_examples.png").is_file()


@pytest.mark.slow  # a minute or more on 2 cores: `make test-all` runs it
def test_recall_matches_metrics_function(full_report, tiny_checkpoint, ag_tiny):
    """The table's R@K is agplace.evaluation's recall on the same descriptors (frames database)."""
    import torch
    from torch.utils.data import DataLoader

    from agplace.data import collate
    from agplace.evaluation.checkpoint import build_from_config, load_weights
    from agplace.evaluation.extract import aerial_descriptors, fuse_aerial, ground_descriptors

    module, dm = build_from_config([CFG], ["--data.root", str(ag_tiny), "--data.image_short_side", "48",
                                           "--data.tile_resize", "64"])
    load_weights(module, tiny_checkpoint)
    dm.setup("test")
    torch.manual_seed(0)
    g = ground_descriptors(module, DataLoader(dm.ground("test"), 8, collate_fn=collate), progress=False)
    a = aerial_descriptors(module, DataLoader(dm.tiles("test"), 8, collate_fn=collate), ["satellite", "roadmap"],
                           progress=False)
    xy = np.array([f.xy for f in dm.frames["test"]])
    rec = recall_result(g, fuse_aerial(module, a, ["satellite", "roadmap"]), xy, xy).recall
    both = next(r for r in full_report[1]["results"] if r["maptype"] == "both" and r["drop"] == "none")
    assert both["thresholds"]["25"]["recall"] == pytest.approx(rec)


@pytest.mark.slow  # a minute or more on 2 cores: `make test-all` runs it
def test_drops_in_one_pass_equal_one_pass_per_drop(tiny_checkpoint, ag_tiny):
    """Evaluation describes every sensor failure from one pass of each backbone per batch (Table 2's rows);
    each drop's descriptors are exactly those of a pass of its own, under the test-time symmetries too."""
    import torch
    from torch.utils.data import DataLoader

    from agplace.data import collate
    from agplace.evaluation.checkpoint import build_from_config, load_weights
    from agplace.evaluation.extract import ground_descriptors, ground_descriptors_by_drop

    module, dm = build_from_config([CFG], ["--data.root", str(ag_tiny), "--data.image_short_side", "48",
                                           "--data.tile_resize", "64"])
    load_weights(module, tiny_checkpoint)
    dm.setup("test")
    loader = DataLoader(dm.ground("test"), 8, collate_fn=collate)
    drops = ("none", "image", "lidar")
    calls = []  # the image backbone's inputs: all-zero ones (the failed camera) once per batch shape
    hook = module.ground.image_backbone.register_forward_hook(
        lambda m, args, out: calls.append((tuple(args[0].shape), bool((args[0] == 0).all()))))
    joint = ground_descriptors_by_drop(module, loader, drops, progress=False, symmetries=(0, 3), bird_eye=True)
    hook.remove()
    shapes = {(len(b["points"]), *b["images"].shape[1:]) for b in loader}
    assert sorted(c for c in calls if c[1]) == sorted((s, True) for s in shapes)
    assert len([c for c in calls if not c[1]]) == 2 * len(loader)  # the real camera, per batch and symmetry
    for d in drops:
        alone = ground_descriptors(module, loader, d, progress=False, symmetries=(0, 3), bird_eye=True)
        np.testing.assert_array_equal(joint[d], alone)
    assert not np.allclose(joint["none"], joint["image"]) and not np.allclose(joint["none"], joint["lidar"])
    batch = next(iter(loader))
    one = module.describe_ground_drops(batch["images"], batch["points"], ("lidar",))
    assert set(one) == {"lidar"}
    torch.testing.assert_close(one["lidar"].descriptor, module.describe_ground(batch["images"], batch["points"],
                                                                               "lidar").descriptor, rtol=0, atol=0)
    with pytest.raises(ValueError, match="unknown drop"):
        module.describe_ground_drops(batch["images"], batch["points"], ("camera",))
    module.train()
    with pytest.raises(RuntimeError, match="eval mode"):
        module.describe_ground_drops(batch["images"], batch["points"], drops)


def _fails(capsys, argv) -> str:
    with pytest.raises(SystemExit) as e:
        agp_eval.main(argv)
    assert e.value.code not in (0, None)
    return str(e.value.code) + capsys.readouterr().err


def test_clear_errors(tiny_checkpoint, ag_tiny, tmp_path, capsys):
    base = ["--config", CFG, "--data.root", str(ag_tiny), "--out", str(tmp_path), *SMALL]
    # a checkpoint of the full model does not fit the "w/o stage 1" ablation's model
    msg = _fails(capsys, [*base, "--config", str(ROOT / "configs/ablations/no_stage1.yaml"),
                          "--ckpt", str(tiny_checkpoint)])
    assert str(tiny_checkpoint) in msg and "does not match" in msg and "fusion." in msg
    msg = _fails(capsys, [*base, "--ckpt", str(tmp_path / "nope.ckpt")])
    assert "nope.ckpt" in msg and "not found" in msg
    msg = _fails(capsys, [*base, "--ckpt", str(tiny_checkpoint), "--maptype", "hybrid"])
    assert "hybrid" in msg and "satellite" in msg
    msg = _fails(capsys, [*base, "--ckpt", str(tiny_checkpoint), "--split", "val", "--data.val_ratio", "0"])
    assert "val split" in msg and "no frames" in msg
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    assert "not a readable" in _fails(capsys, [*base, "--ckpt", str(bad)])
    assert "no test queries in that drive" in _fails(capsys, [*base, "--ckpt", str(tiny_checkpoint),
                                                             "--embedding-seq", "nope"])
    assert "--bogus" in _fails(capsys, [*base, "--ckpt", str(tiny_checkpoint), "--bogus", "1"])



@pytest.mark.slow  # a minute or more on 2 cores: `make test-all` runs it
def test_ivf_index_with_every_list_probed_matches_flat(full_report, tiny_checkpoint, ag_tiny, tmp_path):
    """--index ivf with 2 lists, both probed, ranks as the exact index: the flat report's recall and top-1,
    one index serving both drops. (With the default lists the test split's 31 tiles, fewer than two lists
    of 39, would be the flat index: tests/test_descriptor_index.py checks that fallback.)"""
    base = ["--config", CFG, "--ckpt", str(tiny_checkpoint), "--data.root", str(ag_tiny), "--maptype", "satellite",
            "--embedding", "pca", "--index", "ivf", *SMALL]
    ivf = agp_eval.main([*base, "--drop", "none", "image", "--nlist", "2", "--nprobe", "2",
                         "--out", str(tmp_path / "ivf")])
    assert ivf["search"] == {"backend": "auto", "index": "ivf", "nprobe": 2, "nlist": 2}
    flat = {r["drop"]: r for r in full_report[1]["results"] if r["maptype"] == "satellite"}
    assert [r["drop"] for r in ivf["results"]] == ["none", "image"]
    for r in ivf["results"]:
        assert r["search"]["kind"] == "ivf" and r["search"]["nlist"] == 2 == r["search"]["nprobe"]
        assert r["thresholds"]["25"] == flat[r["drop"]]["thresholds"]["25"]
        assert flat[r["drop"]]["search"]["kind"] == "flat"
    rows = [list(csv.DictReader(p.open())) for p in (tmp_path / "ivf" / "per_query.csv",
                                                     full_report[0] / "per_query.csv")]
    top1 = [[(r["drop"], r["top1_db_index"]) for r in x if r["maptype"] == "satellite" and r["drop"] != "lidar"]
            for x in rows]
    assert top1[0] == top1[1]


def test_library_call_is_the_command(full_report, tiny_checkpoint, ag_tiny, tmp_path):
    """evaluate(EvalRequest) writes the report eval.py writes and returns its table; progress notes go to
    the caller's log, and nothing is printed."""
    from agplace.evaluation import EvalRequest, evaluate

    lines: list[str] = []
    overrides = ["--data.root", str(ag_tiny), *SMALL[:-1]]
    res = evaluate(EvalRequest(config=[CFG], ckpt=tiny_checkpoint, overrides=overrides, maptype=["both"],
                               drop=["none", "lidar"], thresholds=[10, 25], embedding="pca", out=tmp_path,
                               progress=False), log=lines.append)
    assert res.out == tmp_path and (tmp_path / "table.txt").read_text() == res.table + "\n"
    assert any(line.startswith("test split of") for line in lines)
    ref = {(r["maptype"], r["drop"]): r["thresholds"] for r in full_report[1]["results"]}
    assert [(r["maptype"], r["drop"]) for r in res.metrics["results"]] == [("both", "none"), ("both", "lidar")]
    for r in res.metrics["results"]:
        assert r["thresholds"] == ref[(r["maptype"], r["drop"])]
    assert res.metrics["chance"] == full_report[1]["chance"]


def test_requests_are_checked_when_made(capsys, ag_tiny, tmp_path):
    """A bad request fails before anything is loaded, with the option named, from a script (EvalError) and
    from the command line (exit 2); the dataset options have the training config's spelling only."""
    from agplace.evaluation import EvalError, EvalRequest

    with pytest.raises(EvalError, match="--ckpt is required"):
        EvalRequest(config=[CFG])
    with pytest.raises(EvalError, match="--drop 'camera'"):
        EvalRequest(config=[CFG], ckpt="x.ckpt", drop=["camera"])
    with pytest.raises(EvalError, match="--nlist is a parameter of --index ivf"):
        EvalRequest(config=[CFG], ckpt="x.ckpt", nlist=4)
    with pytest.raises(EvalError, match="unrecognized arguments: --trainer.max_epochs"):
        EvalRequest(config=[CFG], ckpt="x.ckpt", overrides=["--trainer.max_epochs", "1"])
    base = ["--config", CFG, "--ckpt", str(tmp_path / "x.ckpt")]
    for old, new in (("--data-root", "--data.root"), ("--batch-size", "--data.eval_batch_size"),
                     ("--num-workers", "--data.num_workers")):
        with pytest.raises(SystemExit) as e:
            agp_eval.parse_args([*base, old, "1"])
        assert e.value.code == 2 and f"{old} is spelled {new}" in capsys.readouterr().err


@pytest.mark.slow  # a minute or more on 2 cores: `make test-all` runs it
def test_index_options_are_checked(tiny_checkpoint, ag_tiny, tmp_path, capsys):
    base = ["--config", CFG, "--ckpt", str(tiny_checkpoint), "--data.root", str(ag_tiny), "--out", str(tmp_path),
            *SMALL]
    msg = _fails(capsys, [*base, "--backend", "torch", "--index", "ivf"])
    assert "--index ivf" in msg and "exact only" in msg
    assert "--nprobe must be >= 1" in _fails(capsys, [*base, "--index", "ivf", "--nprobe", "0"])
    assert "--nlist is a parameter of --index ivf" in _fails(capsys, [*base, "--nlist", "4"])
    msg = _fails(capsys, [*base, "--index", "ivf", "--nlist", "1000"])
    assert "nlist=1000 lists needs at least 1000 database vectors" in msg
    with pytest.raises(SystemExit):
        agp_eval.parse_args(["--help"])
    assert "ivf (inverted lists of exact vectors" in " ".join(capsys.readouterr().out.split())
