"""Distillation stage: Hinton knowledge distillation from one teacher (or an ensemble) into a small student.

Teacher logits are cached per augmentation, FKD-style: for each cached epoch the cache stores the augmentation
parameter rows of every training image and the teacher's logits on exactly those augmented faces. A student
epoch then costs what a plain student epoch costs; the teacher runs once per cached epoch, and the cache is
reused by later students and by pruning recovery. A cache built for another teacher, data set, augmentation or
seed is refused.

``python -m optimize.distill --config recipes/....toml --teacher T.safetensors --out artifacts/student``
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import save_file
from tqdm import tqdm

from ferry.io import atomic_path, write_json_atomic
from ferry.splits import DataConfig, Prepared, prepare, resize_all
from ferry_robot.preprocess import Preprocess
from models import checkpoint
from models.artifact import Artifact
from optimize import augment, trainer
from optimize.teacher import (ModelConfig, card_for, config_from_args, evaluate_split, hardware, setup_logging,
                              summary_json)

log = logging.getLogger(__name__)


def kd_loss(student_logits: torch.Tensor, teacher_logits: torch.Tensor, labels: torch.Tensor,
            temperature: float = 4.0, alpha: float = 0.9) -> torch.Tensor:
    """alpha · T² · KL(softmax(t/T) ‖ softmax(s/T)) + (1 − alpha) · CE(s, y)   (Hinton et al., 2015)."""
    t = temperature
    soft = F.kl_div(F.log_softmax(student_logits / t, dim=1), F.log_softmax(teacher_logits / t, dim=1),
                    reduction="batchmean", log_target=True) * (t * t)
    hard = F.cross_entropy(student_logits, labels)
    return alpha * soft + (1 - alpha) * hard


class CacheMismatch(ValueError):
    """A logit cache on disk was built for another teacher, data set or augmentation."""


def _teacher_forward(teachers: list[tuple[torch.nn.Module, Preprocess]], images: np.ndarray,
                     params: torch.Tensor, batch_size: int = 256) -> torch.Tensor:
    """Mean logits of the teachers on the augmented faces ``apply(images, params)`` (each at its own size)."""
    total = None
    for model, pre in teachers:
        imgs = torch.from_numpy(np.ascontiguousarray(resize_all(images, pre)))
        chunks = []
        with torch.no_grad():
            for i in range(0, len(imgs), batch_size):
                x = trainer.to_input(augment.apply(imgs[i:i + batch_size], params[i:i + batch_size]), pre)
                chunks.append(model(x).float())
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
                 epochs: int, train_hash: str) -> dict[str, Any]:
        meta = {"format": "ferry.logit_cache/1", "teachers": sorted(t.sha256 for t in teachers),
                "data_hash": data_hash, "train_hash": train_hash, "n": n, "aug": aug.to_dict(), "seed": seed,
                "epochs": epochs}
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
              seed: int, epochs: int, cache_dir: Path) -> "LogitCache":
        """Open the matching cache under ``cache_dir`` or compute the missing epochs (resumable per epoch)."""
        train_hash = hashlib.sha256(np.ascontiguousarray(train_x).tobytes()).hexdigest()
        meta = cls.describe(teachers, data_hash, len(train_x), aug, seed, epochs, train_hash)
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
                logits = _teacher_forward(models, train_x, params)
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
                   alpha: float) -> trainer.LossFn:
    """KD with the teacher run on every batch (the baseline the cache is measured against)."""
    models = [(m, Preprocess.from_dict(card["preprocessing"]))
              for m, card in (checkpoint.load_model(t.path) for t in teachers)]

    def fn(logits: torch.Tensor, y: torch.Tensor, idx: torch.Tensor, _epoch: int, p: torch.Tensor) -> torch.Tensor:
        t = _teacher_forward(models, train_x[idx.numpy()], p)
        return kd_loss(logits, t, y, temperature, alpha)

    return fn


@dataclass(frozen=True)
class DistillConfig:
    name: str = "fer_vgg_w16.fer2013"
    student: ModelConfig = field(default_factory=lambda: ModelConfig(
        arch="fer_vgg", model_kwargs={"widths": [16, 32, 64, 128], "depth": 2, "dropout": 0.2}))
    extra_teachers: tuple[str, ...] = ()  # more teacher artifacts for an ensemble (mean logits)
    mode: str = "cached"  # "cached" | "online" | "none" (plain student, no teacher)
    temperature: float = 4.0
    alpha: float = 0.9
    cache_dir: str = ""  # "" = $FERRY_CACHE_DIR/logits (default ~/.cache/ferry/logits)
    cache_epochs: int = 0  # augmentations cached; 0 = loop.epochs (cycled when fewer)
    data: DataConfig = field(default_factory=DataConfig)
    loop: trainer.LoopConfig = field(default_factory=lambda: trainer.LoopConfig(label_smoothing=0.0))
    aug: augment.AugConfig = field(default_factory=augment.AugConfig)

    def __post_init__(self) -> None:
        errs = []
        if self.mode not in ("cached", "online", "none"):
            errs.append(f"mode must be 'cached', 'online' or 'none', got {self.mode!r}")
        if not self.temperature > 0:
            errs.append(f"temperature must be > 0, got {self.temperature}")
        if not 0 <= self.alpha <= 1:
            errs.append(f"alpha must be in [0, 1], got {self.alpha}")
        if errs:
            raise ValueError("DistillConfig: " + "; ".join(errs))


def default_cache_dir(cfg: DistillConfig) -> Path:
    from ferry.data import default_cache_dir as base

    return Path(cfg.cache_dir) if cfg.cache_dir else base() / "logits"


def distill(src: Artifact, cfg: DistillConfig, out_dir: Path, prepared: Prepared | None = None,
            max_epochs_this_run: int | None = None) -> Artifact:
    """Distil teacher ``src`` (plus ``cfg.extra_teachers``) into ``cfg.student``; returns the student Artifact."""
    out_dir = Path(out_dir)
    pre = cfg.student.preprocess()
    data = prepared or prepare(cfg.data, pre)
    teachers = [src] + [Artifact.load(p) for p in cfg.extra_teachers]
    model = cfg.student.build()
    loss_fn = params_fn = None
    t_cache = 0.0
    if cfg.mode == "cached":
        t0 = time.time()
        if trainer._rank() == 0:
            cache = LogitCache.build(teachers, data.train_x, data.content_hash, cfg.aug, cfg.loop.seed,
                                     cfg.cache_epochs or cfg.loop.epochs, default_cache_dir(cfg))
        trainer.init_distributed()
        if trainer._world() > 1:
            torch.distributed.barrier()
            if trainer._rank() != 0:
                cache = LogitCache.build(teachers, data.train_x, data.content_hash, cfg.aug, cfg.loop.seed,
                                         cfg.cache_epochs or cfg.loop.epochs, default_cache_dir(cfg))
        t_cache = time.time() - t0
        loss_fn, params_fn = cache.loss_fn(cfg.temperature, cfg.alpha), cache.params
    elif cfg.mode == "online":
        loss_fn = online_loss_fn(teachers, data.train_x, cfg.temperature, cfg.alpha)
    best_tmp = out_dir / "work" / "best.safetensors"

    def on_best(m: torch.nn.Module, st: trainer.TrainState) -> None:
        checkpoint.save_model(best_tmp, m, card_for(cfg.student, m, pre, {"epoch": st.epoch, "val_acc": st.best_acc}))

    fingerprint = {"config": asdict(cfg), "data": data.content_hash, "teachers": [t.sha256 for t in teachers]}
    state = trainer.fit(model, data.train_x, data.train_y, data.val_x, data.val_y, pre, cfg.loop, cfg.aug,
                        out_dir / "work", loss_fn=loss_fn, params_fn=params_fn, on_best=on_best,
                        fingerprint=fingerprint, desc=f"distill[{cfg.mode}]",
                        max_epochs_this_run=max_epochs_this_run)
    if trainer._rank() != 0:
        return None  # type: ignore[return-value]
    best, _ = checkpoint.load_model(best_tmp)
    test = evaluate_split(best, data.test_x, data.test_y, pre)
    card = card_for(cfg.student, best, pre, {"epoch": state.best_epoch, "val_acc": state.best_acc,
                                             "config": asdict(cfg), "data_hash": data.content_hash,
                                             "teachers": [t.sha256 for t in teachers]})
    final = out_dir / f"{cfg.name}.safetensors"
    checkpoint.save_model(final, best, card)
    train_s = sum(h["epoch_s"] for h in state.history)
    art = Artifact.create(
        name=cfg.name, stage="student", path=final, config=asdict(cfg), preprocessing=pre.to_dict(), parent=src,
        metrics={"params": card["params"], "macs": card["macs"], "val_acc": state.best_acc,
                 "best_epoch": state.best_epoch, "epochs_run": state.epoch, "train_wall_s": train_s,
                 "cache_wall_s": t_cache, "test": test, "data_hash": data.content_hash,
                 "embedded_default": data.embedded, "history": state.history, "hardware": hardware(),
                 "teacher_test_accuracy": src.metrics.get("test", {}).get("accuracy")},
    )
    art.save()
    log.info("distill: %s params %.2fM MACs %.1fM, val %.4f, PublicTest %.4f [98%% CI %.4f, %.4f] n=%d; "
             "train %.0f s + cache %.0f s", cfg.name, card["params"] / 1e6, card["macs"] / 1e6, state.best_acc,
             test["accuracy"], test["ci98_low"], test["ci98_high"], test["n"], train_s, t_cache)
    return art


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ferry-distill", description="Distil a teacher artifact into a student.")
    ap.add_argument("--teacher", required=True, help="teacher artifact (.safetensors with its .artifact.json)")
    ap.add_argument("--config", help="TOML with DistillConfig fields and [student] [data] [loop] [aug] tables")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default="artifacts/student")
    args = ap.parse_args(argv)
    setup_logging()
    cfg = config_from_args(DistillConfig, args.config, args.set)
    art = distill(Artifact.load(args.teacher), cfg, Path(args.out))
    if art is not None:
        print(summary_json(art))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
