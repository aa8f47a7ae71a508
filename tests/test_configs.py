"""The shipped configs: every combination train.py accepts resolves (as ``train.py fit --config ...
--print_config`` prints it) and builds a model whose widths agree, the two paper datasets share all but
their own facts, eval.py's YAML reader of the data section sees what the CLI resolves, and each file that
is applied over another states only what it changes. Widths that disagree are refused when the model is
built, naming the key to set. The paper configs start the ResNet-18s from ImageNet, the demo from random
initialisation; the ImageNet file the paper configs' models read here is a stand-in in a temporary
TORCH_HOME (tests/helpers/fixtures_weights.py), and downloads are refused."""

from __future__ import annotations

import contextlib
import functools
import inspect
import io
import sys
from pathlib import Path
from unittest import mock

import pytest
import torch
import yaml
from helpers.fixtures_weights import refuse_download, write_imagenet_stand_in

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
DATASETS = ("synthtown.yaml", "kitti360_ag.yaml", "nuscenes_ag.yaml")
"""The top-level configs train.py takes alone."""
OVERRIDES = {"synthtown_long.yaml": "synthtown.yaml"}
"""The top-level configs passed after another one: file -> the config it goes after."""
ABLATIONS = tuple(sorted(f"ablations/{p.name}" for p in (CONFIGS / "ablations").glob("*.yaml")))
PAPER = ("kitti360_ag.yaml", "nuscenes_ag.yaml")
PAPER_OWN = {"data.root", "model.voxel_size", "data.image_short_side", "trainer.default_root_dir",
             "trainer.logger.init_args.save_dir"}
"""Where the two paper dataset configs differ; all else is the same (model and trainer: one base)."""


@pytest.fixture(scope="module", autouse=True)
def imagenet_stand_in(tmp_path_factory):
    """``weights: imagenet`` of the paper configs reads a stand-in file (the right names and shapes) from a
    temporary TORCH_HOME; nothing is downloaded."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TORCH_HOME", str(tmp_path_factory.mktemp("torch_home")))
        mp.setattr(torch.hub, "download_url_to_file", refuse_download)
        yield write_imagenet_stand_in()


def combinations() -> list[tuple[str, ...]]:
    """Every config combination that train.py accepts: each dataset config alone and with each ablation,
    and each override after its config."""
    out = [(d,) for d in DATASETS] + [(d, a) for d in DATASETS for a in ABLATIONS]
    return out + [(base, o) for o, base in OVERRIDES.items()]


@functools.cache
def resolve(*configs: str) -> dict:
    """The config that ``train.py fit --config A --config B ... --print_config`` prints, as a dict."""
    import train

    args = ["fit", *[a for c in configs for a in ("--config", str(CONFIGS / c))], "--print_config"]
    out = io.StringIO()
    with mock.patch.object(sys, "argv", ["train.py"]), contextlib.redirect_stdout(out), \
            pytest.raises(SystemExit) as e:
        train.main(args)
    assert e.value.code in (0, None), f"{configs}: exit status {e.value.code}"
    return yaml.safe_load(out.getvalue())


def flatten(d, prefix: str = "") -> dict:
    """{"a.b.c": leaf} of a nested mapping (lists and None are leaves; a dotted key is split like nesting)."""
    if not isinstance(d, dict):
        return {prefix: d}
    if not d and prefix:
        return {prefix: d}
    out = {}
    for k, v in d.items():
        out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def raw(name: str) -> dict:
    return yaml.safe_load((CONFIGS / name).read_text()) or {}


def test_every_top_level_config_is_a_dataset_config_or_an_override():
    assert {p.name for p in CONFIGS.glob("*.yaml")} == set(DATASETS) | set(OVERRIDES)


@pytest.mark.parametrize("configs", combinations(), ids="+".join)
def test_every_combination_resolves(configs):
    cfg = resolve(*configs)
    assert cfg["model"]["ground"]["class_path"] and cfg["data"]["root"] and cfg["trainer"]["max_epochs"]


def test_paper_datasets_differ_only_in_their_own_facts():
    for ablation in ((), *((a,) for a in ABLATIONS)):
        kitti, nuscenes = (flatten(resolve(d, *ablation)) for d in PAPER)
        assert set(kitti) == set(nuscenes)
        assert {k for k in kitti if kitti[k] != nuscenes[k]} == PAPER_OWN, ablation
    assert resolve("kitti360_ag.yaml")["model"]["voxel_size"] == 0.5  # the official KITTI-360 downsampling
    assert resolve("nuscenes_ag.yaml")["model"]["voxel_size"] == 2.0  # the official nuScenes quantisation
    assert resolve("kitti360_ag.yaml")["data"]["image_short_side"] == 256  # the paper's query images
    assert resolve("nuscenes_ag.yaml")["data"]["image_short_side"] == 192  # the six-camera panorama, 192 px high


@pytest.mark.parametrize("configs", combinations(), ids="+".join)
def test_the_paper_starts_from_imagenet_and_the_demo_from_random_initialisation(configs):
    """Every ResNet-18 (the image backbone, each aerial encoder) of a paper config asks for ImageNet, with
    every ablation; the demo's (and its long run's) say null."""
    weights = {k: v for k, v in flatten(resolve(*configs)).items() if k.endswith(".init_args.weights")}
    assert {k.split(".init_args.")[-2] for k in weights} == {"image_backbone", "encoders.satellite",
                                                             "encoders.roadmap"}
    expected = "imagenet" if configs[0] in PAPER else None
    assert set(weights.values()) == {expected}, weights


def _build_model(model_section: dict):
    """The AGPlaceModule of a resolved config's model section (built as LightningCLI builds it)."""
    from jsonargparse import ArgumentParser

    from agplace.module import AGPlaceModule

    parser = ArgumentParser(exit_on_error=False)
    parser.add_class_arguments(AGPlaceModule, "model", fail_untyped=False, sub_configs=True)
    return parser.instantiate(parser.parse_object({"model": model_section})).model


@pytest.mark.parametrize("configs", [c for c in combinations() if c[-1] not in OVERRIDES], ids="+".join)
def test_every_combination_builds_its_model_and_its_widths_agree(configs, imagenet_stand_in):
    from agplace.sparse.voxelize import feature_width

    module = _build_model(resolve(*configs)["model"])
    g = module.ground
    img, vox = g.image_backbone, g.voxel_backbone
    backbones = [img, *(enc.backbone for enc in module.aerial.encoders.values())]
    assert {b.weights_source for b in backbones} == {
        str(imagenet_stand_in) if configs[0] in PAPER else "random"}
    assert vox.in_channels == feature_width(module.hparams.voxel_features)
    if g.fusion is not None:
        assert g.fusion.channels_2d == tuple(img.level_channels)
        assert g.fusion.channels_3d == tuple(vox.level_channels)
        assert g.fusion.dim == g.embedding_dim
    if g.stage2 is not None:
        assert (g.stage2.channels_2d, g.stage2.channels_3d) == (img.out_channels, vox.out_channels)
        assert g.stage2.out_dim == g.embedding_dim
        assert g.stage2.fusion_dim == (g.fusion.dim if g.fusion is not None else None)
    assert module.aerial.out_channels == g.embedding_dim


@pytest.mark.parametrize("name", DATASETS)
def test_eval_reads_the_data_section_the_cli_resolves(name):
    """eval.py's baseline without a checkpoint reads the `data` entry of the YAML itself, without jsonargparse
    (agplace.evaluation.loading.data_config): each dataset config must state its data section where that
    reader finds it."""
    from agplace.data import AGDataModule
    from agplace.evaluation.loading import data_config

    defaults = {k: p.default for k, p in inspect.signature(AGDataModule).parameters.items()
                if p.default is not inspect.Parameter.empty}
    assert {**defaults, **data_config([str(CONFIGS / name)], [])} == resolve(name)["data"]


# ----- each file applied over another states only what it changes ---------------------------------------
_ABSENT = object()


def _at(cfg: dict, dotted: str):
    for part in dotted.split("."):
        if not isinstance(cfg, dict) or part not in cfg:
            return _ABSENT
        cfg = cfg[part]
    return cfg


ADOPTED: set[tuple[str, str]] = set()
"""(dataset config, ablation) pairs where the dataset config has taken the ablation over: there the file
restates its config by design (it is for the other dataset configs). None now: the demo config trains the
second symmetry at weight 0, symmetry_consistency.yaml at weight 1."""


@pytest.mark.parametrize("configs", [c for c in combinations() if len(c) == 2 and c not in ADOPTED],
                         ids="+".join)
def test_an_override_file_states_only_what_differs(configs):
    """An ablation or override restates nothing its config already resolves to (no_stage1.yaml once
    restated all of stage 2's arguments to change one)."""
    base, override = configs
    resolved = resolve(base)
    same = [k for k, v in flatten(raw(override)).items() if _at(resolved, k) == v]
    assert not same, f"{override} restates what {base} already resolves to: {same}"


def _bases() -> list[str]:
    return [n for n in DATASETS + tuple(OVERRIDES) if "config" in raw(n)]


def _base_chain(name: str) -> list[dict]:
    """The files a config applies first, nearest first: its ``config:``, that file's ``config:``, ..."""
    chain, path = [], CONFIGS / name
    while "config" in (own := yaml.safe_load(path.read_text()) or {}):
        path = path.parent / own["config"]
        chain.append(yaml.safe_load(path.read_text()) or {})
    return chain


def test_the_paper_configs_name_the_paper_base():
    assert set(_bases()) == set(PAPER) and all(raw(n)["config"] == "base/paper.yaml" for n in PAPER)


@pytest.mark.parametrize("name", [*_bases(), "base/paper.yaml"])
def test_a_config_on_a_base_states_only_its_own_facts(name):
    """A config that names a base (`config: <file>`, which may name its own) applies it first, then its
    own keys: a key before `config:` would be overwritten by the base, a section of the base written out as
    a mapping would replace that whole section, and a key both files state would be stated twice. A dotted
    key may change a key inside a section file the base names (base/paper.yaml's `weights: imagenet`)."""
    own = raw(name)
    assert next(iter(own)) == "config", f"{name}: `config:` must come first"
    own.pop("config")
    bases = _base_chain(name)
    sections = {k for base in bases for k in base if k != "config"}
    replaced = [k for k in own if "." not in k and isinstance(own[k], dict) and k in sections]
    assert not replaced, f"{name}: the base's sections {replaced} written out as mappings (use dotted keys)"
    mine = flatten(own)
    theirs = {k: v for base in bases for k, v in flatten(base).items() if k != "config"}
    twice = [k for k in mine for t, v in theirs.items() if k == t or t.startswith(k + ".")
             or (k.startswith(t + ".") and not (isinstance(v, str) and v.endswith(".yaml")))]
    assert not twice, f"{name}: states again what its base states: {twice}"


VARIANTS = {  # a model file -> (the file it varies, the keys in which they differ)
    "model/ground_agplace_position.yaml": ("model/ground_agplace.yaml", {
        "init_args.voxel_backbone.init_args.in_channels"}),
    "model/ground_agplace_grid.yaml": ("model/ground_agplace.yaml", {
        "init_args.voxel_backbone.init_args.in_channels", "init_args.fusion.init_args.grid",
        "init_args.fusion.init_args.grid_half_width", "init_args.fusion.init_args.voxel_size"}),
    "model/ground_late_fusion_position.yaml": ("model/ground_late_fusion.yaml", {
        "init_args.voxel_backbone.init_args.in_channels", "prior_init_args"}),
    "model/aerial_sat_road_grid.yaml": ("model/aerial_sat_road.yaml", {
        "init_args.encoders.satellite.init_args.grid", "init_args.encoders.roadmap.init_args.grid"}),
    "model/aerial_sat.yaml": ("model/aerial_sat_road.yaml", {
        f"init_args.encoders.roadmap.{k}" for k in ("class_path", "init_args.weights", "init_args.layers",
                                                    "init_args.out_dim")}),
    "model/aerial_road.yaml": ("model/aerial_sat_road.yaml", {
        f"init_args.encoders.satellite.{k}" for k in ("class_path", "init_args.weights", "init_args.layers",
                                                      "init_args.out_dim")}),
    "model/loss_agplace_infonce.yaml": ("model/loss_agplace.yaml", {
        "init_args.contrastive.class_path", "init_args.contrastive.init_args.temperature",
        "init_args.contrastive.init_args.label_smoothing", "init_args.contrastive.init_args.exclusion_radius",
        "init_args.beta"}),
}


@pytest.mark.parametrize("variant", VARIANTS)
def test_a_model_variant_differs_from_its_original_only_where_it_says(variant):
    """A section file cannot be written as another one plus changes (jsonargparse loads it whole), so the
    variants restate their original: they must keep its widths and everything else they do not change."""
    original, keys = VARIANTS[variant]
    a, b = flatten(raw(variant)), flatten(raw(original))
    assert {k for k in set(a) | set(b) if a.get(k, _ABSENT) != b.get(k, _ABSENT)} == keys


# ----- what the module's arguments and its models must agree on is refused at construction --------------
def _small_models(in_channels: int = 1, aerial_width: int = 256):
    from agplace.models import (
        AerialEncoder,
        AerialModel,
        FusionManifold,
        GroundModel,
        ImageBackbone,
        Stage2,
        VoxelBackbone,
    )

    img, vox = ImageBackbone(), VoxelBackbone(in_channels=in_channels, planes=(8, 16, 24))
    ground = GroundModel(img, vox, FusionManifold, Stage2)
    return ground, AerialModel({"roadmap": AerialEncoder(out_dim=aerial_width)})


def test_module_refuses_voxel_features_the_backbone_does_not_take():
    from agplace.module import AGPlaceModule

    message = (r"model.voxel_features \['ones', 'position'\] give 4 channels but the voxel backbone's "
               r"in_channels is 1: set model.ground.init_args.voxel_backbone.init_args.in_channels to 4")
    with pytest.raises(ValueError, match=message):
        AGPlaceModule(*_small_models(in_channels=1), voxel_features=("ones", "position"))
    assert AGPlaceModule(*_small_models(in_channels=4), voxel_features=("ones", "position"))


def test_module_refuses_aerial_descriptors_of_another_width():
    from agplace.module import AGPlaceModule

    message = (r"ground descriptors are 256 wide but the aerial descriptors 128: set each aerial encoder's "
               r"out_dim \(model.aerial.init_args.encoders.<maptype>.init_args.out_dim\) to 256")
    with pytest.raises(ValueError, match=message):
        AGPlaceModule(*_small_models(aerial_width=128))


def test_a_mismatch_in_a_config_is_one_error_line(tmp_path, capsys):
    """train.py with the demo config and the paper's one voxel feature: one line, status 2, naming the key."""
    import train

    with mock.patch.object(sys, "argv", ["train.py"]), pytest.raises(SystemExit) as e:
        train.main(["fit", "--config", str(CONFIGS / "synthtown.yaml"), "--model.voxel_features", "[ones]",
                    "--data.root", str(tmp_path / "absent"), "--trainer.default_root_dir", str(tmp_path),
                    "--trainer.logger", "false"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: ") and "in_channels is 4" in err
    assert "set model.ground.init_args.voxel_backbone.init_args.in_channels to 1" in err
