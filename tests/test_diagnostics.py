"""agplace.diagnostics: spread and effective rank, triplet and top-1 statistics on hand-made cases, and the
TrainingDiagnostics callback (collapse warnings once per kind, logging cadence, the Lightning hook order)
with a fake trainer and with a real tiny Trainer."""

from __future__ import annotations

import csv
import logging
import math
from types import SimpleNamespace

import numpy as np
import pytest
import pytorch_lightning as pl
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, TensorDataset

from agplace.diagnostics import TrainingDiagnostics, descriptor_spread, distinct_top1, triplet_stats

pytestmark = pytest.mark.usefixtures("one_thread")
LOGGER = "agplace.diagnostics"


# ------------------------------------------------------------------------------------------- pure functions
def test_effective_rank_of_one_hot_rows_is_n_minus_one():
    # N orthonormal rows: the centred matrix has N - 1 equal singular values (centring removes one direction)
    s = descriptor_spread(np.eye(12))
    assert s["erank"] == pytest.approx(11.0, rel=1e-9)
    assert s["spread"] == pytest.approx(math.sqrt(11 / 12), rel=1e-9)
    wide = torch.cat([torch.eye(12), torch.zeros(12, 20)], 1)  # same rows in a wider space
    assert descriptor_spread(wide)["erank"] == pytest.approx(11.0, rel=1e-9)


def test_effective_rank_of_rank_one_set_is_one():
    rng = np.random.default_rng(0)
    v, c = rng.normal(size=16), rng.normal(size=16)
    x = rng.normal(size=(30, 1)) * v + c  # points on one line, off the origin
    s = descriptor_spread(x)
    assert s["erank"] == pytest.approx(1.0, abs=1e-6)
    assert s["spread"] > 0.1


def test_spread_of_identical_rows_is_zero():
    x = torch.full((7, 5), 0.1)
    s = descriptor_spread(x)
    assert s["spread"] == pytest.approx(0.0, abs=1e-12)
    assert s["erank"] == 0.0
    assert (s["rows"], s["dim"]) == (7, 5)
    assert math.isnan(descriptor_spread(np.zeros((0, 4)))["spread"])


def test_triplet_stats_hand_made():
    # margin 0.1; query 1: d_pos 0.5, negatives at 0.55 (hinge 0.05, active) and 1.0 (inactive);
    # query 2: d_pos 0.2, negatives at 0.15 (hinge 0.15, active) and 0.35 (hinge -0.05, inactive)
    g = torch.tensor([[0.0, 0.0], [10.0, 0.0]])
    p = torch.tensor([[0.5, 0.0], [10.2, 0.0]])
    n = torch.tensor([[[0.0, 0.55], [0.0, 1.0]], [[10.0, 0.15], [10.0, 0.35]]])
    st = triplet_stats(g, p, n, margin=0.1)
    assert st["active_triplets"] == pytest.approx(2 / 4)
    assert st["d_pos"] == pytest.approx((0.5 + 0.2) / 2)
    assert st["d_hardest_neg"] == pytest.approx((0.55 + 0.15) / 2)
    assert st["triplets"] == 4
    assert triplet_stats(g, p, n, margin=0.5)["active_triplets"] == pytest.approx(3 / 4)  # + (0.2-0.35+0.5)
    st0 = triplet_stats(g, p, n[:, :0])
    assert math.isnan(st0["active_triplets"]) and math.isnan(st0["d_hardest_neg"])


def test_distinct_top1_hand_made():
    db = np.eye(4, 3)[:3]  # three unit tiles e1, e2, e3
    q = np.array([[1.0, 0.1, 0.0], [0.9, 0.0, 0.2], [0.0, 1.0, 0.1], [0.1, 0.9, 0.0]])  # e1, e1, e2, e2
    t = distinct_top1(q, db)
    assert t["distinct"] == 2
    assert t["fraction"] == pytest.approx(2 / 3)  # of min(4 queries, 3 tiles)
    assert t["max_share"] == pytest.approx(0.5)
    same = distinct_top1(q, np.ones((5, 3)))  # identical tiles: every query ties, the first one wins
    assert same["distinct"] == 1 and same["max_share"] == 1.0


# ---------------------------------------------------------------------------------------------- fake trainer
class _FakeModule:
    triplet_margin = 0.1

    def __init__(self):
        self.logged: dict[str, float] = {}

    def log(self, name, value, **kw):
        self.logged[name] = value


def _fake_trainer(step: int, every: int = 1):
    return SimpleNamespace(global_step=step, log_every_n_steps=every, is_global_zero=True, current_epoch=0,
                           sanity_checking=False, loggers=[])


def _outputs(ground, positive, negatives):
    loss = torch.tensor(0.3)
    return {"loss": loss, "terms": {"triplet": loss, "mvmm": torch.tensor(0.01)}, "ground": ground,
            "positive": positive, "negatives": negatives}


def _collapsed(b=8, k=3, c=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    centre = F.normalize(torch.randn(c, generator=g), dim=0)
    def noisy(*s):
        return F.normalize(centre + 1e-3 * torch.randn(*s, c, generator=g), dim=-1)
    return noisy(b), noisy(b), noisy(b, k)


def _healthy(b=8, k=3, c=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return tuple(F.normalize(torch.randn(*s, c, generator=g), dim=-1) for s in ((b,), (b,), (b, k)))


def test_collapsed_descriptors_warn_once_per_kind(caplog):
    caplog.set_level(logging.WARNING, logger=LOGGER)
    cb, mod = TrainingDiagnostics(), _FakeModule()
    for step in (1, 2, 3):
        cb.on_train_batch_end(_fake_trainer(step), mod, _outputs(*_collapsed(seed=step)), None, step - 1)
    msgs = [r.getMessage() for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]
    assert len(msgs) == 2 and msgs == cb.warnings  # ground once, aerial once, not again at steps 2 and 3
    assert any(m.startswith("ground descriptors have collapsed") for m in msgs)
    aerial = [m for m in msgs if m.startswith("aerial descriptors have collapsed")]
    assert len(aerial) == 1 and "threshold 0.05" in aerial[0] and "at step 1" in aerial[0]
    assert "nearly the same point" in aerial[0]
    assert len(cb.history) == 3 and cb.history[0]["aerial_spread"] < 0.01
    for name in ("active_triplets", "d_pos", "d_hardest_neg", "ground_spread", "ground_erank",
                 "aerial_spread", "aerial_erank", "term_triplet", "term_mvmm"):
        assert f"diag/{name}" in mod.logged
    # near-identical descriptors: every hinge is about the margin, all triplets active
    assert mod.logged["diag/active_triplets"] == 1.0


def test_healthy_descriptors_do_not_warn_and_cadence_is_respected(caplog):
    caplog.set_level(logging.WARNING, logger=LOGGER)
    cb, mod = TrainingDiagnostics(), _FakeModule()
    for step in range(1, 7):
        out = _outputs(*_healthy(seed=step))
        cb.on_train_batch_end(_fake_trainer(step, every=3), mod, out, None, step - 1)
    assert not [r for r in caplog.records if r.name == LOGGER] and cb.warnings == []
    assert [h["step"] for h in cb.history] == [3, 6]  # only the steps Lightning logs
    assert cb.history[0]["ground_spread"] > 0.5 and cb.history[0]["aerial_erank"] > 5


def test_contract_violation_is_reported_once(caplog):
    caplog.set_level(logging.WARNING, logger=LOGGER)
    cb = TrainingDiagnostics()
    for step in (1, 2):
        cb.on_train_batch_end(_fake_trainer(step), _FakeModule(), torch.tensor(1.0), None, 0)
    assert len(cb.warnings) == 1 and "training_step returned Tensor" in cb.warnings[0]


def test_non_finite_terms_are_reported_once(caplog):
    caplog.set_level(logging.WARNING, logger=LOGGER)
    cb = TrainingDiagnostics()
    for step in (1, 2):
        out = _outputs(*_healthy(seed=step))
        out["terms"]["triplet"] = torch.tensor(float("nan"))
        cb.on_train_batch_end(_fake_trainer(step), _FakeModule(), out, None, 0)
    assert len(cb.warnings) == 1 and "term_triplet=nan" in cb.warnings[0]


# ---------------------------------------------------------------------------------------------- real Trainer
class _Toy(pl.LightningModule):
    """Training returns the diagnostics dict contract; validation sets ``last_eval`` in its
    ``on_validation_epoch_end`` with a database that shrinks by one row per epoch (to tell epochs apart)."""

    triplet_margin = 0.1

    def __init__(self, collapsed: bool, dim: int = 16):
        super().__init__()
        self.collapsed = collapsed
        self.g, self.a = nn.Linear(dim, dim), nn.Linear(dim, dim)
        if collapsed:  # ground: nearly constant, aerial: exactly constant (lr 0 keeps them so)
            nn.init.normal_(self.g.weight, std=1e-4)
            nn.init.zeros_(self.a.weight)
            for lin in (self.g, self.a):
                nn.init.constant_(lin.bias, 1.0)
        self._val = []
        self.last_eval = None

    def embed(self, x):
        return F.normalize(self.g(x), dim=-1), F.normalize(self.a(x), dim=-1)

    def training_step(self, batch, batch_idx):
        x, _ = batch
        g, p = self.embed(x)
        negatives = torch.stack([p.roll(1, 0), p.roll(2, 0)], 1)
        d_pos = (g - p).norm(dim=1, keepdim=True)
        triplet = F.relu(d_pos - (g.unsqueeze(1) - negatives).norm(dim=2) + self.triplet_margin).mean()
        return {"loss": triplet, "terms": {"triplet": triplet.detach()}, "ground": g.detach(),
                "positive": p.detach(), "negatives": negatives.detach()}

    def validation_step(self, batch, batch_idx):
        x, xy = batch
        self._val.append((*self.embed(x), xy))

    def on_validation_epoch_end(self):
        g, a, xy = (torch.cat(t).cpu().numpy() for t in zip(*self._val))
        self._val = []
        n = len(a) - self.current_epoch
        self.log("val/R@1", 50.0)
        self.last_eval = {"queries": g, "database": a[:n], "query_xy": xy, "db_xy": xy[:n], "threshold": 25.0,
                          "ks": (1, 5), "recall": {1: 50.0, 5: 80.0}}

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.0 if self.collapsed else 0.01)


def _loader(n: int = 24, dim: int = 16):
    g = torch.Generator().manual_seed(0)
    xy = torch.arange(n, dtype=torch.float64).unsqueeze(1) * torch.tensor([30.0, 0.0])  # 30 m apart
    return DataLoader(TensorDataset(torch.randn(n, dim, generator=g), xy), batch_size=8)


def _fit(module, cb, **kw):
    trainer = pl.Trainer(accelerator="cpu", max_epochs=2, log_every_n_steps=1, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, callbacks=[cb], **kw)
    trainer.fit(module, _loader(), _loader())
    return trainer


def test_real_trainer_collapsed_warns_once_per_kind_without_logger(caplog):
    caplog.set_level(logging.WARNING, logger=LOGGER)
    cb = TrainingDiagnostics()
    trainer = _fit(_Toy(collapsed=True), cb, logger=False, num_sanity_val_steps=0)
    msgs = [r.getMessage() for r in caplog.records if r.name == LOGGER]
    assert msgs == cb.warnings
    kinds = sorted(m.split(" ")[0] for m in msgs)
    assert kinds == ["aerial", "ground", "retrieval"]  # each once over 6 logged steps and 2 validations
    assert any("distinct top-1 tile" in m and "same few tiles" in m for m in msgs)
    assert [h["stage"] for h in cb.history].count("train") == 6
    assert "diag/active_triplets" in trainer.callback_metrics
    assert "diag/val_distinct_top1_frac" in trainer.callback_metrics


def test_real_trainer_reads_this_epochs_eval_and_logs_next_to_val_recall(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger=LOGGER)
    cb = TrainingDiagnostics()
    log = pl.loggers.CSVLogger(tmp_path, name="", version="")
    _fit(_Toy(collapsed=False), cb, logger=log, num_sanity_val_steps=1)
    assert cb.warnings == [] and not [r for r in caplog.records if r.name == LOGGER]
    val = [h for h in cb.history if h["stage"] != "train"]
    assert [h["stage"] for h in val] == ["sanity", "val", "val"]
    # the callback saw the last_eval set by the module in the SAME epoch (the database shrinks per epoch)
    assert [(h["queries"], h["database"]) for h in val] == [(8, 8), (24, 24), (24, 23)]
    assert [h["chance_R@1"] for h in val[1:]] == pytest.approx([100 / 24, 100 / 23])  # one positive each
    assert val[1]["distinct_top1_frac"] > 0.3 and val[1]["R@1"] == 50.0
    with open(tmp_path / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    def step_of(key):
        return [r["step"] for r in rows if r.get(key)]
    assert step_of("diag/val_distinct_top1") == step_of("val/R@1") == ["2", "5"]
    assert step_of("diag/val_chance_R@5") == ["2", "5"]
    assert len(step_of("diag/active_triplets")) == 6 and len(step_of("diag/term_triplet")) == 6
