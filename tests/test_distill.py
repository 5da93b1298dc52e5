from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from ferry_robot.preprocess import Preprocess
from models import checkpoint, registry
from models.artifact import Artifact
from optimize import augment, trainer
from optimize.distill import CacheMismatch, LogitCache, kd_loss

REPO = Path(__file__).resolve().parents[1]


def test_kd_loss_against_hand_values() -> None:
    s = torch.tensor([[1.0, 0.0, -1.0]])
    t = torch.tensor([[0.0, 1.0, 0.0]])
    y = torch.tensor([0])
    T, alpha = 2.0, 0.7
    ps = np.exp(np.array([0.5, 0.0, -0.5])) / np.exp(np.array([0.5, 0.0, -0.5])).sum()
    pt = np.exp(np.array([0.0, 0.5, 0.0])) / np.exp(np.array([0.0, 0.5, 0.0])).sum()
    kl = float(np.sum(pt * np.log(pt / ps)))
    ce = -math.log(math.exp(1) / (math.exp(1) + 1 + math.exp(-1)))
    expected = alpha * T * T * kl + (1 - alpha) * ce
    assert kd_loss(s, t, y, T, alpha).item() == pytest.approx(expected, rel=1e-6)
    assert kd_loss(t, t, y, T, 1.0).item() == pytest.approx(0.0, abs=1e-7)  # same logits: no soft loss


def _teacher(tmp_path: Path, name: str = "t", seed: int = 0, size: int = 48) -> Artifact:
    torch.manual_seed(seed)
    m = registry.build("fer_vgg", widths=(4, 8), depth=1).eval()
    pre = Preprocess(size=(size, size))
    f = checkpoint.save_model(tmp_path / f"{name}.safetensors", m, {
        "arch": "fer_vgg", "model_kwargs": {"widths": [4, 8], "depth": 1}, "num_classes": 7, "in_chans": 1,
        "preprocessing": pre.to_dict()})
    art = Artifact.create(name=name, stage="teacher", path=f, config={}, preprocessing=pre.to_dict())
    art.save()
    return art


def _images(n: int = 40) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (n, 48, 48), dtype=np.uint8)


def test_cached_logits_equal_the_teachers_on_the_same_augmented_input(tmp_path: Path) -> None:
    t = _teacher(tmp_path)
    x = _images()
    cache = LogitCache.build([t], x, "data-1", augment.AugConfig(), seed=0, epochs=2, cache_dir=tmp_path / "c")
    model, card = checkpoint.load_model(t.path)
    pre = Preprocess.from_dict(card["preprocessing"])
    for epoch in (0, 1, 3):  # epoch 3 cycles back to cached epoch 1
        p = cache.params(epoch)
        idx = torch.tensor([0, 5, 39])
        with torch.no_grad():
            direct = model(trainer.to_input(augment.apply(torch.from_numpy(x[idx.numpy()]), p[idx]), pre))
        torch.testing.assert_close(cache.logits(epoch)[idx], direct, rtol=1e-4, atol=1e-5)
    assert not torch.equal(cache.params(0), cache.params(1))
    # reopening finds the same cache without recomputing
    again = LogitCache.build([t], x, "data-1", augment.AugConfig(), seed=0, epochs=2, cache_dir=tmp_path / "c")
    assert again.root == cache.root


def test_flip_tta_cache_is_the_mean_over_the_augmented_face_and_its_mirror(tmp_path: Path) -> None:
    t = _teacher(tmp_path)
    x = _images(12)
    plain = LogitCache.build([t], x, "d", augment.AugConfig(), 0, 1, tmp_path / "c")
    flip = LogitCache.build([t], x, "d", augment.AugConfig(), 0, 1, tmp_path / "c", tta="flip")
    assert flip.root != plain.root and flip.meta["teacher_tta"] == "flip" and "teacher_tta" not in plain.meta
    model, card = checkpoint.load_model(t.path)
    pre = Preprocess.from_dict(card["preprocessing"])
    p = flip.params(0)
    with torch.no_grad():
        aug = augment.apply(torch.from_numpy(x), p).numpy()[:, 0]  # augmented pixels (N, 48, 48)
        mirrored = np.ascontiguousarray(aug[:, :, ::-1])
        hand = 0.5 * (model(torch.from_numpy(pre.normalize(aug))) + model(torch.from_numpy(pre.normalize(mirrored))))
    torch.testing.assert_close(flip.logits(0), hand, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(flip.logits(0), plain.logits(0))


def test_ensemble_cache_is_the_mean_of_its_teachers(tmp_path: Path) -> None:
    a, b = _teacher(tmp_path, "a", 0), _teacher(tmp_path, "b", 1)
    x = _images(8)
    ca = LogitCache.build([a], x, "d", augment.AugConfig(), 0, 1, tmp_path / "c")
    cb = LogitCache.build([b], x, "d", augment.AugConfig(), 0, 1, tmp_path / "c")
    cab = LogitCache.build([a, b], x, "d", augment.AugConfig(), 0, 1, tmp_path / "c")
    torch.testing.assert_close(cab.logits(0), (ca.logits(0) + cb.logits(0)) / 2, rtol=1e-5, atol=1e-6)


def test_cache_for_another_teacher_or_data_set_is_refused(tmp_path: Path) -> None:
    t1, t2 = _teacher(tmp_path, "t1", 0), _teacher(tmp_path, "t2", 1)
    x = _images(8)
    c = LogitCache.build([t1], x, "data-1", augment.AugConfig(), 0, 1, tmp_path / "c")
    other_teacher = LogitCache.describe([t2], "data-1", 8, augment.AugConfig(), 0, 1, c.meta["train_hash"])
    with pytest.raises(CacheMismatch, match="teachers"):
        LogitCache.open(c.root, other_teacher)
    other_data = LogitCache.describe([t1], "data-2", 8, augment.AugConfig(), 0, 1, c.meta["train_hash"])
    with pytest.raises(CacheMismatch, match="data_hash"):
        LogitCache.open(c.root, other_data)


@pytest.mark.slow
def test_distill_stage_end_to_end_on_the_embedded_default(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Cached KD produces a student artifact whose lineage names the teacher."""
    from ferry import synthetic
    from ferry.splits import DataConfig, prepare
    from optimize.distill import DistillConfig, distill
    from optimize.teacher import ModelConfig

    root = synthetic.generate(tmp_path / "embedded", train_per_class=12, test_per_class=4)
    t = _teacher(tmp_path)
    cfg = DistillConfig(name="s", student=ModelConfig(arch="fer_vgg", model_kwargs={"widths": [4, 8], "depth": 1}),
                        cache_dir=str(tmp_path / "cache"), data=DataConfig(source=str(root), val_fraction=0.2),
                        loop=trainer.LoopConfig(epochs=2, batch_size=16, threads=1))
    art = distill(t, cfg, tmp_path / "out")
    assert art.stage == "student" and art.parent_sha256 == t.sha256
    assert art.metrics["test"]["n"] == 28 and 0 <= art.metrics["test"]["accuracy"] <= 1
    assert Artifact.load(art.path).lineage[-1]["name"] == "t"
    assert len(list((tmp_path / "cache").glob("*/epoch_*.safetensors"))) == 2


_DDP = textwrap.dedent("""
    import json, os, sys, numpy as np, torch
    from ferry_robot.preprocess import Preprocess
    from models import registry
    from optimize import augment, trainer
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    y = rng.integers(0, 7, 64); x = rng.integers(0, 256, (64, 48, 48), dtype=np.uint8)
    m = registry.build("fer_vgg", widths=(4, 8), depth=1)
    st = trainer.fit(m, x, y, x[:16], y[:16], Preprocess(), trainer.LoopConfig(epochs=2, batch_size=16,
                     threads=1), augment.AugConfig(), sys.argv[1], fingerprint={})
    w = sum(float(p.sum()) for p in m.parameters())
    rank = torch.distributed.get_rank()
    # one file per rank: two processes printing to one pipe can lose or merge lines
    with open(os.path.join(sys.argv[1], "result_%d.json" % rank), "w") as f:
        json.dump({"rank": rank, "epoch": st.epoch, "loss": st.history[-1]["train_loss"], "wsum": w}, f)
""")


@pytest.mark.slow
def test_ddp_with_two_processes(tmp_path: Path) -> None:
    import json
    import socket

    script = tmp_path / "ddp.py"
    script.write_text(_DDP)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                          "--master_addr", "127.0.0.1", "--master_port", str(port), str(script),
                          str(tmp_path / "w")], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = [json.loads(f.read_text()) for f in sorted((tmp_path / "w").glob("result_*.json"))]
    assert sorted(r["rank"] for r in rows) == [0, 1]
    assert all(r["epoch"] == 2 for r in rows)
    r0 = next(r for r in rows if r["rank"] == 0)
    assert math.isfinite(r0["loss"])
    assert rows[0]["wsum"] == pytest.approx(rows[1]["wsum"], rel=1e-6)  # DDP keeps replicas identical
