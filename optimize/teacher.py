"""Teacher stage: fine-tune (or train from scratch) a registered backbone on FER2013 with a new 7-class head.

``python -m optimize.teacher --config recipes/teacher.toml --out artifacts/teacher [--set loop.epochs=5]``
Resumable: rerun the same command after a crash and it continues from the last finished epoch.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from ferry import config as cfgio
from ferry.hostinfo import hardware
from ferry.splits import DataConfig, Prepared, prepare
from ferry_robot import LABELS
from ferry_robot.preprocess import Preprocess
from models import checkpoint, registry
from models import pretrained as pretrained_io
from models.artifact import Artifact
from models.predict import TorchPredictor, predict
from optimize import augment, trainer
from optimize.trainer import ResumeError
from ferry import stats

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ModelConfig:
    arch: str = "fer_vgg"
    model_kwargs: dict[str, Any] = field(default_factory=dict)
    input_size: int = 0  # 0 = the registry's default for the arch
    color: str = ""  # "" = the registry's default ("gray" | "gray3")
    interpolation: str = ""  # "" = the registry's default for the arch
    mean: float | None = None  # None = the registry's default for the arch (timm's pretrained cfg for timm nets)
    std: float | None = None
    pretrained: str = ""  # package weight "efficientnet-lite0".."-lite2", or a local .safetensors/.pth state_dict

    # a recipe that changes arch without giving model_kwargs gets {} (the new arch's own), not the old arch's kwargs
    RESET_WITH: ClassVar[dict[str, tuple[str, ...]]] = cfgio.RESET_WITH  # a file's `extends` follows it too

    def __post_init__(self) -> None:
        registry.spec(self.arch)  # raises KeyError listing the registered names

    def preprocess(self) -> Preprocess:
        s = registry.spec(self.arch)
        size = self.input_size or s.input_size
        color = self.color or s.color
        c = 1 if color == "gray" else 3
        mean = s.mean if self.mean is None else self.mean
        std = s.std if self.std is None else self.std
        return Preprocess(size=(size, size), color=color, interpolation=self.interpolation or s.interpolation,
                          mean=(mean,) * c, std=(std,) * c)

    def build(self) -> torch.nn.Module:
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in self.model_kwargs.items()}
        return registry.build(self.arch, in_chans=self.preprocess().channels, **kw)


@dataclass(frozen=True)
class TeacherConfig:
    name: str = "fer_vgg.fer2013"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    loop: trainer.LoopConfig = field(default_factory=trainer.LoopConfig)
    aug: augment.AugConfig = field(default_factory=augment.AugConfig)


def evaluate_split(model: torch.nn.Module, x: np.ndarray, y: np.ndarray, pre: Preprocess,
                   tta: tuple[str, ...] = ("flip",)) -> dict[str, Any]:
    """Accuracy (Wilson CIs), per-class recall and macro-F1 without TTA; ``tta`` adds the same figures under
    each listed mode (``models.predict``: the robot's views and merge) in ``out["tta"]``."""
    def summary(logits: np.ndarray) -> dict[str, Any]:
        return stats.classification_summary(y, logits.argmax(1), LABELS)

    pred = TorchPredictor(model, pre, channels_last=True)
    result = summary(predict(pred, x, "none", desc="test"))
    result["tta"] = {mode: summary(predict(pred, x, mode, desc=f"test {mode}")) for mode in tta}
    return result


def reported_tta(loop: trainer.LoopConfig) -> tuple[str, ...]:
    """The TTA modes a stage's end-of-run PublicTest reports beside no TTA: flip (the robot's views) and the run's
    ``loop.val_tta`` when it is a third mode (ten-crop for a crop-trained net: the TTA its epoch was picked under)."""
    return ("flip",) + (() if loop.val_tta in ("none", "flip") else (loop.val_tta,))


def card_for(cfg_model: ModelConfig, model: torch.nn.Module, pre: Preprocess, extra: dict[str, Any]) -> dict:
    return {"arch": cfg_model.arch, "model_kwargs": dict(cfg_model.model_kwargs), "num_classes": len(LABELS),
            "in_chans": pre.channels, "preprocessing": pre.to_dict(), "labels": list(LABELS),
            "params": registry.count_params(model),
            "macs": registry.count_macs(model, (1, pre.channels, *pre.size)), **extra}


def train_teacher(cfg: TeacherConfig, out_dir: Path, src: Artifact | None = None,
                  prepared: Prepared | None = None, max_epochs_this_run: int | None = None) -> Artifact:
    """Train the teacher; writes ``out_dir/<name>.safetensors`` (best by validation) and its Artifact record."""
    out_dir = Path(out_dir)
    pre = cfg.model.preprocess()
    data = prepared or prepare(cfg.data, pre)
    model = cfg.model.build()
    pretrained = str(src.path) if src is not None else cfg.model.pretrained
    pretrained_rec = pretrained_io.load_pretrained(model, pretrained, cfg.model.arch) if pretrained else None
    final = out_dir / f"{cfg.name}.safetensors"
    best_tmp = out_dir / "work" / "best.safetensors"
    fingerprint = {"config": asdict(cfg), "data": data.content_hash}
    t0 = time.time()

    def on_best(m: torch.nn.Module, st: trainer.TrainState) -> None:
        checkpoint.save_model(best_tmp, m, card_for(cfg.model, m, pre, {"epoch": st.epoch, "val_acc": st.best_acc,
                                                                   "pretrained": pretrained_rec}))

    state = trainer.fit(model, data.train_x, data.train_y, data.val_x, data.val_y, pre, cfg.loop, cfg.aug,
                        out_dir / "work", on_best=on_best, fingerprint=fingerprint, desc="teacher",
                        max_epochs_this_run=max_epochs_this_run, stage="teacher")
    if trainer._rank() != 0:
        return None  # type: ignore[return-value]
    best, _ = checkpoint.load_model(best_tmp)
    # PublicTest on the device the run trained on (a GPU when it had one), then the CPU again for the save
    test = evaluate_split(best.to(trainer.resolve_device(cfg.loop.device)), data.test_x, data.test_y, pre,
                          tta=reported_tta(cfg.loop))
    best = best.to("cpu")
    train_s = sum(h["epoch_s"] for h in state.history)
    card = card_for(cfg.model, best, pre, {"epoch": state.best_epoch, "val_acc": state.best_acc,
                                           "pretrained": pretrained_rec,
                                           "config": asdict(cfg), "data_hash": data.content_hash})
    checkpoint.save_model(final, best, card)
    art = Artifact.create(
        name=cfg.name, stage="teacher", path=final, config=asdict(cfg), preprocessing=pre.to_dict(), parent=src,
        metrics={"params": card["params"], "macs": card["macs"], "val_acc": state.best_acc,
                 "pretrained": pretrained_rec,
                 "best_epoch": state.best_epoch, "epochs_run": state.epoch, "train_wall_s": train_s,
                 "test": test, "data_hash": data.content_hash, "embedded_default": data.embedded,
                 "history": state.history, "hardware": hardware()},
    )
    art.save()
    log.info("teacher: %s params %.2fM MACs %.0fM, val %.4f, PublicTest %.4f [98%% CI %.4f, %.4f] n=%d "
             "(%s), %.0f s (%d epochs, this run %.0f s)", cfg.name, card["params"] / 1e6,
             card["macs"] / 1e6, state.best_acc, test["accuracy"], test["ci98_low"], test["ci98_high"], test["n"],
             ", ".join(f"{m} TTA {r['accuracy']:.4f}" for m, r in test["tta"].items()), train_s, state.epoch,
             time.time() - t0)
    return art


def summary_json(art: Artifact) -> str:
    """The stage's last stdout line: the record's path and its PublicTest accuracy with the 98 % CI."""
    return json.dumps({"artifact": str(art.record_path),
                       "test": {k: art.metrics["test"][k] for k in ("n", "accuracy", "ci98_low", "ci98_high")}})


def main(argv: list[str] | None = None) -> int:
    return cfgio.stage_main(TeacherConfig, train_teacher, argv, prog="ferry-teacher",
                            description="Train a FER2013 teacher (resumable).", out="artifacts/teacher",
                            config_help="TOML with [model] [data] [loop] [aug] tables (see recipes/)",
                            set_example="loop.epochs=5", summary=summary_json,
                            errors=(ResumeError, FloatingPointError), trains=True)


if __name__ == "__main__":
    raise SystemExit(main())
