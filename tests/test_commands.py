"""The commands as a user meets them: configs by name, ``--version``, ``fit --help`` that explains every
option, the evaluation's default config (the run's own), one spelling of the checkpoint option, each
subcommand's own usage on its errors, an unthrottled local tile source."""

from __future__ import annotations

import inspect
import io
from contextlib import redirect_stdout
from pathlib import Path

import docstring_parser
import pytest

from agplace.commands.configs import (
    CONFIG_DIR,
    ConfigNotFound,
    expand_config_args,
    resolve_config,
    shipped_configs,
)

ROOT = Path(__file__).resolve().parents[1]


def test_configs_are_found_by_path_or_by_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # outside the clone: only the shipped files
    want = str(CONFIG_DIR / "synthtown.yaml")
    assert resolve_config("synthtown") == resolve_config("synthtown.yaml") == resolve_config("configs/synthtown.yaml")
    assert resolve_config("synthtown") == want
    assert resolve_config("ablations/no_mvmm") == str(CONFIG_DIR / "ablations/no_mvmm.yaml")
    own = tmp_path / "mine.yaml"
    own.write_text("{}\n")
    assert resolve_config(str(own)) == str(own)  # a file wins
    assert expand_config_args(["fit", "--config", "synthtown", "--config=ablations/no_mvmm", "--data.root", "x"]) == [
        "fit", "--config", want, f"--config={CONFIG_DIR / 'ablations/no_mvmm.yaml'}", "--data.root", "x"]
    with pytest.raises(ConfigNotFound, match=r"--config nope: no such file.*shipped: .*synthtown.*ablations/"):
        resolve_config("nope")
    with pytest.raises(ConfigNotFound):
        resolve_config("../pyproject.toml")  # nothing outside the shipped folder by name
    assert {"synthtown", "kitti360_ag", "nuscenes_ag", "trainer/checkpoint"} <= set(shipped_configs())
    assert (ROOT / "configs").resolve() == CONFIG_DIR  # the clone's configs/ is the shipped folder


def test_every_option_of_the_demo_components_is_described():
    """jsonargparse shows a parameter's description in ``fit --help`` only when the class docstring's Args
    section (google style) names it: every parameter of the demo config's components must be there."""
    from agplace.data.datamodule import AGDataModule
    from agplace.losses import AGPlaceLoss, InfoNCELoss, MVMMLoss, TripletLoss
    from agplace.mining import HardNegativeMining
    from agplace.models import (
        AerialEncoder,
        AerialModel,
        FusionManifold,
        GroundModel,
        ImageBackbone,
        Stage2,
        VoxelBackbone,
    )
    from agplace.module import AGPlaceModule

    for cls in (AGDataModule, AGPlaceModule, HardNegativeMining, GroundModel, VoxelBackbone, ImageBackbone,
                FusionManifold, Stage2, AerialModel, AerialEncoder, AGPlaceLoss, MVMMLoss, TripletLoss, InfoNCELoss):
        names = [n for n, p in inspect.signature(cls.__init__).parameters.items()
                 if n != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
        described = {p.arg_name for doc in (cls.__doc__, cls.__init__.__doc__) if doc
                     for p in docstring_parser.parse(doc).params}
        assert not [n for n in names if n not in described], cls.__name__


def test_fit_help_shows_the_descriptions(capsys):
    import train

    with pytest.raises(SystemExit) as e:
        train.main(["fit", "--config", "synthtown", "--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for option, words in [("--data.root ROOT", "the AG dataset folder"),
                          ("--data.num_workers NUM_WORKERS", "DataLoader worker processes"),
                          ("--model.lr_voxel LR_VOXEL", "learning rate of the voxel branch"),
                          ("--model.lr_scheduler LR_SCHEDULER", "``lr_scheduler(optimizer, total_steps)``, stepped every")]:
        assert f"{option} {words}" in text, option


@pytest.mark.parametrize("command", ["train", "eval", "data"])
def test_every_command_has_version(command, capsys):
    import eval as agp_eval
    import train
    from datasets_tools.cli import main as data_main

    run = {"train": train.main, "eval": agp_eval.main, "data": data_main}[command]
    with pytest.raises(SystemExit) as e:
        run(["--version"])
    assert e.value.code in (0, None) and capsys.readouterr().out.strip().endswith("0.1.0")


def test_eval_reads_the_runs_own_config_and_spells_the_checkpoint_as_train_does(tmp_path, capsys):
    import eval as agp_eval

    run = tmp_path / "logs" / "version_0"
    (run / "checkpoints").mkdir(parents=True)
    ckpt = run / "checkpoints" / "best.ckpt"
    ckpt.write_bytes(b"")
    with pytest.raises(SystemExit) as e:  # no config.yaml beside it: one line naming where it looked
        agp_eval.main(["--ckpt_path", str(ckpt)])
    assert e.value.code == 2 and f"no config.yaml of the run beside {ckpt}" in capsys.readouterr().err
    (run / "config.yaml").write_text("seed_everything: 0\nckpt_path: null\n")
    for spelling in ("--ckpt_path", "--ckpt"):
        req = agp_eval.parse_args([spelling, str(ckpt)])
        assert req.ckpt == ckpt and req.config == [str(run / "config.yaml")]
    assert agp_eval.parse_args(["--ckpt_path", str(ckpt), "--config", "synthtown"]).config == [
        str(ROOT / "agplace/configs/synthtown.yaml")]


def test_a_subcommands_unknown_option_gets_that_subcommands_usage(capsys):
    from datasets_tools.cli import main

    with pytest.raises(SystemExit) as e:
        main(["build", "--dataset", "synthtown", "--root", "x", "--out", "y", "--source", "local", "--zom", "19"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "datasets_tools build: error: unrecognized arguments: --zom 19" in err
    assert "usage: python -m datasets_tools build" in err


def test_a_local_source_is_not_rate_limited_unless_asked(monkeypatch, synthtown_tiny, tmp_path):
    from datasets_tools import build as build_module
    from datasets_tools.cli import main

    seen = []

    def capture(cfg, result, source, policy, *a, **k):
        seen.append(policy.rate)
        raise ValueError("stop here")  # reported as bad input: nothing is built

    monkeypatch.setattr(build_module, "build", capture)
    args = ["build", "--dataset", "synthtown", "--root", str(synthtown_tiny), "--out", str(tmp_path / "d"),
            "--source", "local", "--tiles", str(synthtown_tiny / "tiles"), "--quiet"]
    with redirect_stdout(io.StringIO()):
        assert main(args) == 2 and main([*args, "--rate", "3"]) == 2
    assert seen == [0.0, 3.0]
