"""Knowledge distillation's two pieces, used by distillation and by pruning recovery: the Hinton KD loss and the
FKD-style cache of teacher logits per augmentation.

For each cached epoch the cache stores the augmentation parameter rows of every training image and the teacher's
logits on exactly those augmented faces (optionally averaged over the face and its mirror, ``tta="flip"``). A
student epoch then costs what a plain student epoch costs; the teacher runs once per cached epoch. A cache built
for another teacher, data set, augmentation, seed or TTA is refused.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import save_file
from tqdm import tqdm

from ferry.io import atomic_path, write_json_atomic
from ferry.splits import resize_all
from ferry_robot.preprocess import Preprocess
from models import checkpoint
from models.artifact import Artifact
from optimize import augment, trainer

log = logging.getLogger(__name__)


def kd_loss(student_logits: torch.Tensor, teacher_logits: torch.Tensor, labels: torch.Tensor,
            temperature: float = 4.0, alpha: float = 0.9) -> torch.Tensor:
    """alpha · T² · KL(softmax(t/T) ‖ softmax(s/T)) + (1 − alpha) · CE(s, y)   (Hinton et al., 2015)."""
    t = temperature
    soft = F.kl_div(F.log_softmax(student_logits / t, dim=1), F.log_softmax(teacher_logits / t, dim=1),
                    reduction="batchmean", log_target=True) * (t * t)
    hard = F.cross_entropy(student_logits, labels)
    return alpha * soft + (1 - alpha) * hard


TEACHER_TTA = ("none", "flip")  # views the teacher logits are averaged over (ferry_robot.tta names)


class CacheMismatch(ValueError):
    """A logit cache on disk was built for another teacher, data set or augmentation."""


def _teacher_forward(teachers: list[tuple[torch.nn.Module, Preprocess]], images: np.ndarray,
                     params: torch.Tensor, batch_size: int = 256, tta: str = "none",
                     bf16: bool = False) -> torch.Tensor:
    """Mean logits of the teachers on the augmented faces ``apply(images, params)`` (each at its own size).

    ``tta="flip"``: each teacher's logits are the mean over the augmented face and its mirror (the robot's
    ``ferry_robot.tta`` flip view, applied to the augmented face), so the student learns the TTA teacher."""
    if tta not in TEACHER_TTA:
        raise ValueError(f"teacher_tta must be one of {list(TEACHER_TTA)}, got {tta!r}")
    total = None
    for model, pre in teachers:
        model.eval()
        imgs = torch.from_numpy(np.ascontiguousarray(resize_all(images, pre)))
        chunks = []
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            for i in range(0, len(imgs), batch_size):
                x = trainer.to_input(augment.apply(imgs[i:i + batch_size], params[i:i + batch_size]), pre)
                out = model(x).float()
                if tta == "flip":
                    out = 0.5 * (out + model(x.flip(-1)).float())
                chunks.append(out)
        logits = torch.cat(chunks)
        total = logits if total is None else total + logits
    return total / len(teachers)


class LogitCache:
    """Teacher logits per (cached epoch, training image), with the augmentation rows that produced them."""

    def __init__(self, root: Path, meta: dict[str, Any]):
        self.root = Path(root)
        self.meta = meta
        self.epochs = int(meta["epochs"])
        self._loaded: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    # ------------------------------------------------------------------ identity
    @staticmethod
    def describe(teachers: list[Artifact], data_hash: str, n: int, aug: augment.AugConfig, seed: int,
                 epochs: int, train_hash: str, tta: str = "none") -> dict[str, Any]:
        meta = {"format": "ferry.logit_cache/1", "teachers": sorted(t.sha256 for t in teachers),
                "data_hash": data_hash, "train_hash": train_hash, "n": n, "aug": aug.to_dict(), "seed": seed,
                "epochs": epochs}
        if tta != "none":  # absent for plain logits, so caches built before TTA existed stay valid
            meta["teacher_tta"] = tta
        return json.loads(json.dumps(meta))  # the form it takes on disk (tuples become lists)

    @staticmethod
    def key(meta: dict[str, Any]) -> str:
        return hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:24]

    @classmethod
    def open(cls, root: Path, expect: dict[str, Any]) -> "LogitCache":
        root = Path(root)
        meta_path = root / "meta.json"
        if not meta_path.exists():
            raise CacheMismatch(f"{root}: not a logit cache (no meta.json)")
        meta = json.loads(meta_path.read_text())
        diffs = [k for k in sorted(set(meta) | set(expect)) if k not in ("complete",) and meta.get(k) != expect.get(k)]
        if diffs:
            what = ", ".join(f"{k} (cache {str(meta.get(k))[:40]!r} vs wanted {str(expect.get(k))[:40]!r})"
                             for k in diffs)
            raise CacheMismatch(f"{root}: logit cache was built for another run: {what}; delete it or use another "
                                f"cache_dir")
        return cls(root, meta)

    @classmethod
    def build(cls, teachers: list[Artifact], train_x: np.ndarray, data_hash: str, aug: augment.AugConfig,
              seed: int, epochs: int, cache_dir: Path, tta: str = "none", bf16: bool = False) -> "LogitCache":
        """Open the matching cache under ``cache_dir`` or compute the missing epochs (resumable per epoch)."""
        train_hash = hashlib.sha256(np.ascontiguousarray(train_x).tobytes()).hexdigest()
        meta = cls.describe(teachers, data_hash, len(train_x), aug, seed, epochs, train_hash, tta)
        root = Path(cache_dir) / cls.key(meta)
        root.mkdir(parents=True, exist_ok=True)
        if not (root / "meta.json").exists():
            write_json_atomic(root / "meta.json", meta)
        cache = cls.open(root, meta)
        missing = [e for e in range(epochs) if not cache._epoch_file(e).exists()]
        if missing:
            models = [(m, Preprocess.from_dict(card["preprocessing"]))
                      for m, card in (checkpoint.load_model(t.path) for t in teachers)]
            t0 = time.time()
            for e in tqdm(missing, desc="cache teacher logits", unit="epoch"):
                params = augment.sample_params(len(train_x), aug, augment.epoch_generator(seed + 7919, e))
                logits = _teacher_forward(models, train_x, params, tta=tta, bf16=bf16)
                with atomic_path(cache._epoch_file(e)) as tmp:
                    save_file({"params": params.contiguous(), "logits": logits.contiguous()}, str(tmp))
            log.info("distill: cached %d epoch(s) of teacher logits for %d images in %.0f s -> %s", len(missing),
                     len(train_x), time.time() - t0, root)
        return cache

    # ------------------------------------------------------------------ access
    def _epoch_file(self, e: int) -> Path:
        return self.root / f"epoch_{e:04d}.safetensors"

    def _get(self, epoch: int) -> tuple[torch.Tensor, torch.Tensor]:
        e = epoch % self.epochs
        if e not in self._loaded:
            with safe_open(str(self._epoch_file(e)), framework="pt") as f:
                self._loaded = {e: (f.get_tensor("params"), f.get_tensor("logits"))}
        return self._loaded[e]

    def params(self, epoch: int) -> torch.Tensor:
        return self._get(epoch)[0]

    def logits(self, epoch: int) -> torch.Tensor:
        return self._get(epoch)[1]

    def loss_fn(self, temperature: float, alpha: float) -> trainer.LossFn:
        def fn(logits: torch.Tensor, y: torch.Tensor, idx: torch.Tensor, epoch: int, _p: torch.Tensor) -> torch.Tensor:
            return kd_loss(logits, self.logits(epoch)[idx], y, temperature, alpha)

        return fn


def online_loss_fn(teachers: list[Artifact], train_x: np.ndarray, temperature: float,
                   alpha: float, tta: str = "none") -> trainer.LossFn:
    """KD with the teacher run on every batch (the baseline the cache is measured against)."""
    models = [(m, Preprocess.from_dict(card["preprocessing"]))
              for m, card in (checkpoint.load_model(t.path) for t in teachers)]

    def fn(logits: torch.Tensor, y: torch.Tensor, idx: torch.Tensor, _epoch: int, p: torch.Tensor) -> torch.Tensor:
        t = _teacher_forward(models, train_x[idx.numpy()], p, tta=tta)
        return kd_loss(logits, t, y, temperature, alpha)

    return fn
