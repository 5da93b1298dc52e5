from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ferry import config as cfgio
from ferry import synthetic
from ferry.splits import prepare
from models import checkpoint
from optimize import trainer
from optimize.teacher import TeacherConfig, reported_tta, train_teacher


def test_the_teachers_publictest_adds_the_tta_its_epoch_was_picked_under(tmp_path: Path) -> None:
    """A crop-trained teacher picks its epoch under ``loop.val_tta = "tencrop"`` and is tested with ten-crop: the
    stage's end-of-run PublicTest (the record's ``test.tta``) gives that figure beside none and flip, and it is the
    saved model's ten-crop accuracy on the test faces. A run without it reports flip only, as before."""
    root = synthetic.generate(tmp_path / "emb", train_per_class=10, test_per_class=3)
    cfg = cfgio.from_dict(TeacherConfig, {
        "name": "t", "model": {"arch": "fer_vgg", "model_kwargs": {"widths": [8, 16], "depth": 1}},
        "loop": {"epochs": 1, "batch_size": 32, "threads": 1, "val_tta": "tencrop"},
        "data": {"source": str(root)}})
    art = train_teacher(cfg, tmp_path / "out")
    got = art.metrics["test"]["tta"]
    assert list(got) == ["flip", "tencrop"]
    model, _ = checkpoint.load_model(art.path)
    pre = cfg.model.preprocess()
    data = prepare(cfg.data, pre)
    logits = trainer.predict_logits(model, data.test_x, pre, tta="tencrop")
    assert got["tencrop"]["n"] == len(data.test_y)
    assert got["tencrop"]["accuracy"] == pytest.approx(float(np.mean(logits.argmax(1) == data.test_y)))
    assert reported_tta(trainer.LoopConfig()) == ("flip",)
    assert reported_tta(trainer.LoopConfig(val_tta="flip")) == ("flip",)
