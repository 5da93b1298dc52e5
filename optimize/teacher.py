"""Teacher stage: fine-tune (or train from scratch) a registered backbone on FER2013 with a new 7-class head.

``python -m optimize.teacher --config recipes/teacher.toml --out artifacts/teacher [--set loop.epochs=5]``
Resumable: rerun the same command after a crash and it continues from the last finished epoch.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ferry import config as cfgio
from ferry.splits import DataConfig, Prepared, prepare
from ferry_robot import LABELS
from ferry_robot.preprocess import Preprocess
from models import checkpoint, registry
from models.artifact import Artifact
from optimize import augment, trainer
from profiles import stats

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ModelConfig:
    arch: str = "fer_vgg"
    model_kwargs: dict[str, Any] = field(default_factory=dict)
    input_size: int = 0  # 0 = the registry's default for the arch
    color: str = ""  # "" = the registry's default ("gray" | "gray3")
    interpolation: str = "area"
    mean: float = 0.5
    std: float = 0.25
    pretrained: str = ""  # local .safetensors/.pth state_dict; its classifier head is replaced

    def __post_init__(self) -> None:
        registry.spec(self.arch)  # raises KeyError listing the registered names

    def preprocess(self) -> Preprocess:
        s = registry.spec(self.arch)
        size = self.input_size or s.input_size
        color = self.color or s.color
        c = 1 if color == "gray" else 3
        return Preprocess(size=(size, size), color=color, interpolation=self.interpolation,
                          mean=(self.mean,) * c, std=(self.std,) * c)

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


def load_pretrained(model: torch.nn.Module, path: str) -> list[str]:
    """Load a local state_dict, skipping tensors whose shape differs (the classifier head); returns skipped keys."""
    state = checkpoint.load_state(path)
    own = model.state_dict()
    fit = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    skipped = sorted(set(own) - set(fit))
    model.load_state_dict(fit, strict=False)
    log.info("teacher: loaded %d tensors from %s; re-initialised %d (head): %s", len(fit), path, len(skipped),
             skipped[:6])
    return skipped


def evaluate_split(model: torch.nn.Module, x: np.ndarray, y: np.ndarray, pre: Preprocess) -> dict[str, Any]:
    logits = trainer.predict_logits(model, x, pre, progress=True, desc="test")
    pred = logits.argmax(1)
    cm = stats.confusion_matrix(y, pred, len(LABELS))
    out = stats.accuracy_summary(pred == y)
    out["per_class_recall"] = dict(zip(LABELS, [float(r) for r in stats.per_class_recall(cm)]))
    out["macro_f1"] = stats.macro_f1(cm)
    return out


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
    if pretrained:
        load_pretrained(model, pretrained)
    final = out_dir / f"{cfg.name}.safetensors"
    best_tmp = out_dir / "work" / "best.safetensors"
    fingerprint = {"config": asdict(cfg), "data": data.content_hash}
    t0 = time.time()

    def on_best(m: torch.nn.Module, st: trainer.TrainState) -> None:
        checkpoint.save_model(best_tmp, m, card_for(cfg.model, m, pre, {"epoch": st.epoch, "val_acc": st.best_acc}))

    state = trainer.fit(model, data.train_x, data.train_y, data.val_x, data.val_y, pre, cfg.loop, cfg.aug,
                        out_dir / "work", on_best=on_best, fingerprint=fingerprint, desc="teacher",
                        max_epochs_this_run=max_epochs_this_run)
    if trainer._rank() != 0:
        return None  # type: ignore[return-value]
    best, _ = checkpoint.load_model(best_tmp)
    test = evaluate_split(best, data.test_x, data.test_y, pre)
    train_s = sum(h["epoch_s"] for h in state.history)
    card = card_for(cfg.model, best, pre, {"epoch": state.best_epoch, "val_acc": state.best_acc,
                                           "config": asdict(cfg), "data_hash": data.content_hash})
    checkpoint.save_model(final, best, card)
    art = Artifact.create(
        name=cfg.name, stage="teacher", path=final, config=asdict(cfg), preprocessing=pre.to_dict(), parent=src,
        metrics={"params": card["params"], "macs": card["macs"], "val_acc": state.best_acc,
                 "best_epoch": state.best_epoch, "epochs_run": state.epoch, "train_wall_s": train_s,
                 "test": test, "data_hash": data.content_hash, "embedded_default": data.embedded,
                 "history": state.history, "hardware": hardware()},
    )
    art.save()
    log.info("teacher: %s params %.2fM MACs %.0fM, val %.4f, PublicTest %.4f [98%% CI %.4f, %.4f] n=%d, %.0f s "
             "(%d epochs, this run %.0f s)", cfg.name, card["params"] / 1e6, card["macs"] / 1e6, state.best_acc,
             test["accuracy"], test["ci98_low"], test["ci98_high"], test["n"], train_s, state.epoch, time.time() - t0)
    return art


def hardware() -> dict[str, Any]:
    import os
    import platform

    from ferry.hostinfo import cpu_model_and_flags

    model_name, flags = cpu_model_and_flags()
    isa = [f for f in ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8", "avx512_bf16") if f in flags]
    return {"cpu": model_name, "isa": isa, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "machine": platform.machine()}


def setup_logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S", stream=sys.stderr)


def config_from_args(cls: type, path: str | None, overrides: list[str]) -> Any:
    import tomllib

    d = tomllib.loads(Path(path).read_text()) if path else {}
    return cfgio.from_dict(cls, cfgio.apply_overrides(d, overrides), path or "defaults")


def summary_json(art: Artifact) -> str:
    """The stage's last stdout line: the record's path and its PublicTest accuracy with the 98 % CI."""
    return json.dumps({"artifact": str(art.record_path),
                       "test": {k: art.metrics["test"][k] for k in ("n", "accuracy", "ci98_low", "ci98_high")}})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ferry-teacher", description="Train a FER2013 teacher (resumable).")
    ap.add_argument("--config", help="TOML with [model] [data] [loop] [aug] tables (see recipes/)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override, e.g. loop.epochs=5")
    ap.add_argument("--out", default="artifacts/teacher", help="output folder")
    args = ap.parse_args(argv)
    setup_logging()
    cfg = config_from_args(TeacherConfig, args.config, args.set)
    art = train_teacher(cfg, Path(args.out))
    if art is not None:
        print(summary_json(art))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
