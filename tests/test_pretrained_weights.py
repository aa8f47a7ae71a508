"""Where the ResNet-18s start: ``weights: imagenet`` (torchvision's IMAGENET1K_V1 through its weights API:
the torch hub cache, else a download into it), a local state-dict file, or ``null`` (random). ImageNet
weights that cannot be had stop the model's construction with one message naming the cache path, never a
silent random start. No test touches the network: the ImageNet file is a stand-in made here, in a
temporary TORCH_HOME, and downloads are refused or faked."""

from __future__ import annotations

import sys
from pathlib import Path
from unittest import mock

import pytest
import torch
from helpers.fixtures_weights import refuse_download, resnet18_state, write_imagenet_stand_in
from torchvision.models import ResNet18_Weights

from agplace.models import (
    AerialEncoder,
    ImageBackbone,
    PretrainedWeightsUnavailable,
    defer_pretrained_weights,
)
from agplace.models.image_backbone import imagenet_cache_path

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def torch_home(tmp_path, monkeypatch) -> Path:
    """An empty TORCH_HOME; downloads refused (a test that fakes one patches it again)."""
    home = tmp_path / "torch_home"
    monkeypatch.setenv("TORCH_HOME", str(home))
    monkeypatch.setattr(torch.hub, "download_url_to_file", refuse_download)
    assert imagenet_cache_path() == home / "hub" / "checkpoints" / "resnet18-f37072fd.pth"
    return home


def _same_as(net: ImageBackbone, state: dict[str, torch.Tensor]) -> bool:
    ours = net.state_dict()
    return all(torch.equal(ours[k], v) for k, v in state.items() if k in ours)


@pytest.mark.parametrize("weights", ["imagenet", "path", None])
def test_the_three_weights_values(weights, torch_home, tmp_path):
    state = resnet18_state(layers=3, seed=1)
    if weights == "imagenet":
        expected_source = str(write_imagenet_stand_in(state))
    elif weights == "path":
        weights = tmp_path / "mine.pth"
        torch.save(state, weights)
        expected_source = str(weights)
    else:
        expected_source = "random"
    for net in (ImageBackbone(weights, layers=3), AerialEncoder(weights, layers=3).backbone):
        assert net.weights_source == expected_source
        assert _same_as(net, state) == (weights is not None)


def test_imagenet_is_downloaded_through_torchvision_when_not_cached(torch_home, monkeypatch):
    calls = []

    def fake_download(url, dst, *args, **kwargs):
        calls.append((url, Path(dst)))
        torch.save(resnet18_state(layers=3, seed=2), dst)

    monkeypatch.setattr(torch.hub, "download_url_to_file", fake_download)
    net = ImageBackbone("imagenet")
    assert calls == [(ResNet18_Weights.IMAGENET1K_V1.url, imagenet_cache_path())]
    assert net.weights_source == str(imagenet_cache_path()) and imagenet_cache_path().is_file()
    assert _same_as(net, resnet18_state(layers=3, seed=2))
    ImageBackbone("imagenet")  # now cached: no second download
    assert len(calls) == 1


def test_imagenet_unavailable_offline_is_one_message_naming_the_cache_path(torch_home):
    with pytest.raises(PretrainedWeightsUnavailable) as e:
        ImageBackbone("imagenet")
    message = str(e.value)
    assert "\n" not in message and str(imagenet_cache_path()) in message
    assert "could not be downloaded" in message and "no network in the tests" in message
    assert "local state-dict file" in message and "null" in message
    with pytest.raises(PretrainedWeightsUnavailable, match="unavailable"):
        AerialEncoder("imagenet")


def test_an_unreadable_cached_file_is_named(torch_home):
    path = imagenet_cache_path()
    path.parent.mkdir(parents=True)
    path.write_bytes(b"a broken download")
    with pytest.raises(PretrainedWeightsUnavailable, match=f"the cached file {path} could not be read"):
        ImageBackbone("imagenet")


def test_training_a_paper_config_offline_stops_at_start_in_one_line(torch_home, tmp_path, capsys):
    import train

    with mock.patch.object(sys, "argv", ["train.py"]), pytest.raises(SystemExit) as e:
        train.main(["fit", "--config", str(ROOT / "configs/kitti360_ag.yaml"), "--data.root",
                    str(tmp_path / "absent"), "--trainer.default_root_dir", str(tmp_path),
                    "--trainer.logger", "false"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    assert line.startswith("error: weights: imagenet: ") and str(imagenet_cache_path()) in line


def test_a_model_for_a_checkpoint_reads_no_pretrained_weights(torch_home):
    """Evaluation builds the training config's model only to load a checkpoint into it: a paper run is
    evaluated offline, without the ImageNet file."""
    from agplace.evaluation.checkpoint import build_from_config

    with defer_pretrained_weights():
        assert ImageBackbone("imagenet").weights_source == "deferred"
        assert ImageBackbone(None).weights_source == "random"
    module, _ = build_from_config([ROOT / "configs/kitti360_ag.yaml"])
    backbones = [module.ground.image_backbone, *(enc.backbone for enc in module.aerial.encoders.values())]
    assert [b.weights_source for b in backbones] == ["deferred"] * 3
    with pytest.raises(PretrainedWeightsUnavailable):  # outside the context, imagenet is read again
        ImageBackbone("imagenet")


def test_a_run_resumed_from_a_checkpoint_reads_no_pretrained_weights(torch_home, tiny_checkpoint, ag_tiny,
                                                                      tmp_path):
    """train.py with --ckpt_path: the checkpoint replaces every weight, so a config asking for ImageNet
    runs offline (here `validate` of the tiny run, its image backbone asking for imagenet)."""
    from conftest import TINY_TRAIN_CLI

    import train

    base = ["--config", str(ROOT / "configs/synthtown.yaml"), "--data.root", str(ag_tiny), *TINY_TRAIN_CLI,
            "--model.ground.init_args.image_backbone.init_args.weights", "imagenet",
            "--trainer.accelerator", "cpu", "--trainer.logger", "false", "--trainer.enable_progress_bar",
            "false", "--trainer.limit_val_batches", "1", "--trainer.default_root_dir", str(tmp_path)]
    with mock.patch.object(sys, "argv", ["train.py"]):
        cli = train.main(["validate", *base, "--ckpt_path", str(tiny_checkpoint)])
        assert cli.model.ground.image_backbone.weights_source == "deferred"
        with pytest.raises(SystemExit) as e:  # without a checkpoint the weights are read, and are not there
            train.main(["validate", *base])
    assert e.value.code == 2
