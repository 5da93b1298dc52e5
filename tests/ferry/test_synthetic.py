from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ferry import data, synthetic
from ferry.splits import DataConfig, resolve_source
from ferry_robot import LABELS


def test_embedded_default_is_a_kaggle_layout_with_seven_classes(tmp_path: Path) -> None:
    root = synthetic.generate(tmp_path / "emb", train_per_class=5, test_per_class=2)
    d = data.load_folder(root, progress=False)
    assert d.split("Training").class_counts() == {c: 5 for c in LABELS}
    assert len(d.split("PublicTest")) == 14
    assert d.images.std() > 10  # faces, not blank frames


@pytest.mark.slow
def test_classes_are_learnable(tmp_path: Path) -> None:
    """A tiny conv net trained for a few seconds separates the drawn expressions far above chance (1/7)."""
    import torch

    from ferry_robot.preprocess import Preprocess
    from models import registry
    from optimize import augment, trainer

    rng = np.random.default_rng(1)
    x = np.stack([synthetic.draw_face(c, rng) for c in range(7) for _ in range(60)])
    y = np.repeat(np.arange(7), 60)
    val = np.arange(len(y)) % 5 == 0
    torch.manual_seed(0)
    m = registry.build("fer_vgg", widths=(8, 16, 32), depth=1, dropout=0.0)
    st = trainer.fit(m, x[~val], y[~val], x[val], y[val], Preprocess(), trainer.LoopConfig(
        epochs=20, batch_size=32, lr=5e-3, threads=1, patience=100), augment.AugConfig(enabled=False), tmp_path)
    assert st.best_acc > 0.35, [h["val_acc"] for h in st.history]  # chance is 0.14


def test_no_dataset_falls_back_loudly(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                      caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.delenv("FER2013_DIR", raising=False)
    monkeypatch.setattr(synthetic, "DEFAULT_DIR", tmp_path / "emb")
    monkeypatch.setattr(synthetic, "generate", lambda root: (Path(root).mkdir(parents=True) or
                                                             (Path(root) / "DONE").write_text("x") and Path(root)))
    with caplog.at_level("WARNING"):
        path, embedded = resolve_source(DataConfig())
    assert embedded and path == tmp_path / "emb"
    assert "EMBEDDED DEFAULT" in caplog.text and "FER2013_DIR" in caplog.text


def test_configured_dataset_that_does_not_exist_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(data.DataError, match="does not exist"):
        resolve_source(DataConfig(source=str(tmp_path / "nope")))
