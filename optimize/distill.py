"""Distillation stage: Hinton knowledge distillation from one teacher (or an ensemble) into a small student.

The KD loss and the FKD-style cache of teacher logits per augmentation live in ``optimize/kd.py`` (pruning
recovery uses them too): the teacher runs once per cached epoch, a student epoch costs what a plain student epoch
costs, and a cache built for another teacher, data set, augmentation, seed or teacher TTA is refused.

``python -m optimize.distill --config recipes/....toml --teacher T.safetensors --out artifacts/student``
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from ferry import config as cfgio
from ferry.hostinfo import hardware
from ferry.splits import DataConfig, Prepared, prepare
from models import checkpoint
from models.artifact import Artifact
from optimize import augment, trainer
from optimize.kd import TEACHER_TTA, CacheMismatch, LogitCache, kd_loss, online_loss_fn  # noqa: F401 (re-exported)
from optimize.teacher import ModelConfig, card_for, evaluate_split, summary_json

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistillConfig:
    name: str = "fer_vgg_w16.fer2013"
    student: ModelConfig = field(default_factory=lambda: ModelConfig(
        arch="fer_vgg", model_kwargs={"widths": [16, 32, 64, 128], "depth": 2, "dropout": 0.2}))
    extra_teachers: tuple[str, ...] = ()  # more teacher artifacts for an ensemble (mean logits)
    mode: str = "cached"  # "cached" | "online" | "none" (plain student, no teacher)
    temperature: float = 4.0
    alpha: float = 0.9
    teacher_tta: str = "none"  # "none" | "flip": teacher logits averaged over the face and its mirror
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
        if self.teacher_tta not in TEACHER_TTA:
            errs.append(f"teacher_tta must be one of {list(TEACHER_TTA)}, got {self.teacher_tta!r}")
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
                                     cfg.cache_epochs or cfg.loop.epochs, default_cache_dir(cfg), cfg.teacher_tta,
                                     cfg.loop.bf16)
        trainer.init_distributed()
        if trainer._world() > 1:
            torch.distributed.barrier()
            if trainer._rank() != 0:
                cache = LogitCache.build(teachers, data.train_x, data.content_hash, cfg.aug, cfg.loop.seed,
                                         cfg.cache_epochs or cfg.loop.epochs, default_cache_dir(cfg),
                                         cfg.teacher_tta, cfg.loop.bf16)
        t_cache = time.time() - t0
        loss_fn, params_fn = cache.loss_fn(cfg.temperature, cfg.alpha), cache.params
    elif cfg.mode == "online":
        loss_fn = online_loss_fn(teachers, data.train_x, cfg.temperature, cfg.alpha, cfg.teacher_tta)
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
    return cfgio.stage_main(DistillConfig, distill, argv, prog="ferry-distill",
                            description="Distil a teacher artifact into a student.", out="artifacts/student",
                            load=Artifact.load,
                            inputs=[cfgio.Input("--teacher", "teacher artifact (.safetensors with its .artifact.json)")],
                            config_help="TOML with DistillConfig fields and [student] [data] [loop] [aug] tables",
                            set_example="loop.epochs=3", summary=summary_json)


if __name__ == "__main__":
    raise SystemExit(main())
