"""Saved configs of earlier versions: rewritten to today's keys, they build today's model bit for bit."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import yaml

from agplace.config_migration import migrate_config, migrated_config_text
from agplace.digest import state_digest
from agplace.evaluation.checkpoint import build_from_config
from agplace.optim import Adam, WarmupCosine

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SAVED = Path(__file__).resolve().parent / "helpers" / "saved_config_6f5750a.yaml"


def test_migrate_config_moves_the_schedule_and_drops_the_derived_widths():
    old = yaml.safe_load(SAVED.read_text())
    changes = migrate_config(old)
    assert len(changes) == 3  # the schedule, the fusion's widths, stage 2's widths
    model = old["model"]
    assert not {"weight_decay", "warmup_steps", "cosine_schedule"} & set(model)
    assert "optimizer" not in model  # weight decay 0: the default Adam
    assert model["lr_scheduler"] == {"class_path": "agplace.optim.WarmupCosine",
                                     "init_args": {"warmup_steps": 0, "cosine": True}}
    ground = model["ground"]["init_args"]
    assert not {"channels_2d", "channels_3d", "dim"} & set(ground["fusion"]["init_args"])
    assert ground["fusion"]["init_args"]["direction"] == "last_to_first"  # its own settings stay
    assert set(ground["stage2"]["init_args"]) == {"gem_p", "bn_momentum"}
    assert migrate_config(old) == []  # today's keys: nothing to change
    decayed = {"model": {"weight_decay": 0.01, "warmup_steps": 5, "cosine_schedule": False}}
    migrate_config(decayed)
    assert decayed["model"] == {
        "optimizer": {"class_path": "agplace.optim.Adam", "init_args": {"weight_decay": 0.01}},
        "lr_scheduler": {"class_path": "agplace.optim.WarmupCosine", "init_args": {"warmup_steps": 5,
                                                                                   "cosine": False}}}
    constant = {"model": {"weight_decay": 0.0, "warmup_steps": 0, "cosine_schedule": False}}
    migrate_config(constant)
    assert constant["model"] == {}
    assert migrated_config_text(CONFIGS / "synthtown.yaml") == (None, [])


def test_a_saved_config_of_an_earlier_version_builds_todays_model(caplog):
    """The demo run's saved config from before the change builds the model today's demo config builds:
    the same weights bit for bit (seed 0), the same optimiser and schedule; the rewrite is logged."""
    with caplog.at_level(logging.WARNING, logger="agplace.evaluation.checkpoint"):
        old, _ = build_from_config([SAVED])
    assert "a config of an earlier version" in caplog.text and "cosine_schedule" in caplog.text
    new, _ = build_from_config([CONFIGS / "synthtown.yaml"], ["--data.root", "data/synthtown-demo-ag"])
    assert state_digest(old) == state_digest(new)
    for module in (old, new):
        optimizer = module.optimizer_factory([{"params": list(module.ground.parameters()), "lr": 1.0}])
        assert type(optimizer) is Adam and optimizer.defaults["weight_decay"] == 0.0
        scheduler = module.scheduler_factory(optimizer, 10)
        assert isinstance(scheduler, WarmupCosine) and scheduler.cosine and scheduler.warmup_steps == 0


def test_train_py_reads_a_saved_config_of_an_earlier_version(capsys):
    from agplace.commands.configs import expand_config_args

    args = expand_config_args(["fit", "--config", str(SAVED), "--config", str(CONFIGS / "synthtown.yaml")])
    assert args[4] == str(CONFIGS / "synthtown.yaml")  # today's config: passed as its path
    assert "cosine_schedule" not in args[2] and "lr_scheduler" in yaml.safe_load(args[2])["model"]
    assert "a config of an earlier version" in capsys.readouterr().err


def test_an_earlier_config_with_relative_includes_builds_from_its_text(tmp_path):
    """A config file of an earlier version that includes others by relative path (as configs/synthtown.yaml
    does): its rewritten text, parsed from no folder, still finds them."""
    old = yaml.safe_load((CONFIGS / "synthtown.yaml").read_text())
    model = old["model"]
    del model["lr_scheduler"]
    model.update(weight_decay=0.0, warmup_steps=0, cosine_schedule=True)
    (tmp_path / "model").mkdir()
    for key in ("ground", "aerial", "loss"):
        (tmp_path / model[key]).write_text((CONFIGS / model[key]).read_text())
    (tmp_path / "trainer").mkdir()
    (tmp_path / old["trainer"]["callbacks"]).write_text((CONFIGS / old["trainer"]["callbacks"]).read_text())
    path = tmp_path / "old.yaml"
    path.write_text(yaml.safe_dump(old, sort_keys=False))
    text, changes = migrated_config_text(path)
    assert changes and text is not None
    data = yaml.safe_load(text)
    assert data["model"]["ground"] == str(tmp_path / "model/ground_agplace_position.yaml")
    assert data["trainer"]["callbacks"] == str(tmp_path / "trainer/checkpoint.yaml")
    assert data["data"]["root"] == old["data"]["root"]  # not a file beside it: as it was
    module, _ = build_from_config([str(path)], ["--data.root", "nowhere"])
    built, _ = build_from_config([str(CONFIGS / "synthtown.yaml")], ["--data.root", "nowhere"])
    assert state_digest(module) == state_digest(built)


def test_warmup_cosine_factors():
    params = [{"params": [pytest.importorskip("torch").zeros(1, requires_grad=True)], "lr": 2.0}]
    s = WarmupCosine(Adam(params), total_steps=10, warmup_steps=2)
    assert [round(s.factor(i), 6) for i in (0, 1, 2, 6, 10, 50)] == [0.5, 1.0, 1.0, 0.5, 0.0, 0.0]
    flat = WarmupCosine(Adam(params), total_steps=10, warmup_steps=4, cosine=False)
    assert [flat.factor(i) for i in (0, 3, 4, 9)] == [0.25, 1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="warmup_steps must be >= 0"):
        WarmupCosine(Adam(params), total_steps=10, warmup_steps=-1)
