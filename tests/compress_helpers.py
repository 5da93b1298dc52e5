"""Fixtures for the prune/export/quantize tests: procedurally drawn faces and a tiny fer_vgg trained on them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ferry.splits import Prepared
from ferry.synthetic import draw_face
from ferry_robot import LABELS
from ferry_robot.preprocess import Preprocess
from models import checkpoint, registry
from models.artifact import Artifact

PRE = Preprocess()  # 48x48 gray, the fer_vgg contract


def faces(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` uint8 48x48 synthetic faces (7 distinguishable expressions) and their labels."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, len(LABELS), n)
    return np.stack([draw_face(int(c), rng) for c in labels]), labels.astype(np.int64)


def prepared(n_train: int = 224, n_val: int = 56, n_test: int = 84, seed: int = 0) -> Prepared:
    x, y = faces(n_train + n_val + n_test, seed)
    a, b = n_train, n_train + n_val
    return Prepared(train_x=x[:a], train_y=y[:a], val_x=x[a:b], val_y=y[a:b], test_x=x[b:], test_y=y[b:],
                    test_keys=np.array([f"syn:{i}" for i in range(b, len(y))]), content_hash=f"synthetic-{seed}",
                    source="synthetic", embedded=True, dropped={})


def tiny_model(widths: tuple[int, ...] = (16, 32), depth: int = 1, steps: int = 60, seed: int = 0,
               arch: str = "fer_vgg"):
    """A fer_vgg (or ``arch``: fer_resnet takes the same widths and depth) trained for a few Adam steps on synthetic
    faces, so its logits mean something."""
    torch.manual_seed(seed)
    model = registry.build(arch, widths=widths, depth=depth, dropout=0.0)
    x, y = faces(256, seed + 100)
    xt, yt = torch.from_numpy(PRE.normalize(x)), torch.from_numpy(y)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    model.train()
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(0, len(yt), (32,), generator=g)
        loss = F.cross_entropy(model(xt[idx]), yt[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval(), {"widths": list(widths), "depth": depth, "dropout": 0.0}


def tiny_artifact(root: Path, name: str = "tiny", arch: str = "fer_vgg", **kw) -> Artifact:
    model, kwargs = tiny_model(arch=arch, **kw)
    card = {"arch": arch, "model_kwargs": kwargs, "num_classes": len(LABELS), "in_chans": 1,
            "preprocessing": PRE.to_dict(), "labels": list(LABELS), "params": registry.count_params(model)}
    path = checkpoint.save_model(Path(root) / f"{name}.safetensors", model, card)
    art = Artifact.create(name=name, stage="teacher", path=path, config={"test": True},
                          preprocessing=PRE.to_dict(), metrics={"params": card["params"]})
    art.save()
    return art
