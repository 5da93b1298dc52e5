"""Distillation stage: Hinton knowledge distillation from one teacher or an ensemble card into a small student.

The teacher is the stage's input artifact, or ``teacher`` = an ensemble card (``*.ensemble.json``: members
verified by sha256, weights chosen on the validation slice) or another checkpoint. The KD loss, the teacher signal
and the FKD-style cache of teacher logits live in ``optimize/kd.py`` (pruning recovery uses them too): the cache is
keyed on the 48-px source faces and the augmentation, so every student size reuses it; the teacher runs once per
cached epoch and a student epoch costs what a plain student epoch costs. ``init_checkpoint`` starts the student
from trained weights — e.g. the released pruned net, to distil the ensemble into it — at the checkpoint's input
size or at ``[student] input_size`` (a smaller input is a compression axis: MACs scale with its square).

``python -m optimize.distill --config recipes/....toml --teacher T.safetensors --out artifacts/student``
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from ferry import config as cfgio
from ferry.hostinfo import hardware
from ferry.splits import DataConfig, Prepared, prepare_source, resized
from ferry_robot.preprocess import Preprocess
from models import checkpoint, registry
from models import ensemble as ensemble_card
from models.artifact import Artifact
from optimize import augment, trainer
from optimize.kd import (MERGES, RUNNERS, TEACHER_TTA, CacheMismatch, LogitCache, Shifted, TeacherError,
                         TeacherSignal, online_loss_fn)
from optimize.teacher import ModelConfig, card_for, evaluate_split, reported_tta, summary_json
from optimize.trainer import ResumeError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistillConfig:
    name: str = "fer_vgg_w16.fer2013"
    student: ModelConfig = field(default_factory=lambda: ModelConfig(
        arch="fer_vgg", model_kwargs={"widths": [16, 32, 64, 128], "depth": 2, "dropout": 0.2}))
    teacher: str = ""  # "" = the stage's input; else an ensemble card (*.ensemble.json) or a checkpoint
    merge: str = "prob"  # ensemble signal: "prob" (log of the weighted mean of softmax) | "logit" (weighted mean)
    extra_teachers: tuple[str, ...] = ()  # more teacher artifacts, equal weights (mean logits)
    # start the student from these weights (pruned nets replay); "" = fresh [student]. With a checkpoint, [student]
    # is not read except student.input_size: nonzero, the started net runs at that input size (its convs and global
    # pool take any size; MACs scale with its square), 0 = the checkpoint's own
    init_checkpoint: str = ""
    mode: str = "cached"  # "cached" | "online" | "none" (plain student, no teacher)
    temperature: float = 4.0
    alpha: float = 0.9
    teacher_tta: str = ""  # views per augmented face: "none" | "flip" | "tencrop"; "" = a card's own, else none
    cache_dir: str = ""  # "" = $FERRY_CACHE_DIR/logits (default ~/.cache/ferry/logits)
    cache_epochs: int = 0  # augmentations cached; 0 = loop.epochs (cycled when fewer)
    # KD epoch e reads cached epoch (cache_first + e) mod cache_epochs: a student started from a checkpoint that was
    # distilled over cached epochs 0..k-1 reads the k-th and later first (0 = from the first)
    cache_first: int = 0
    cache_runner: str = "torch"  # "torch" (bf16 with loop.bf16) | "onnx" (fp32 ONNX Runtime: fastest without AMX)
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
        if self.teacher_tta not in ("",) + TEACHER_TTA:
            errs.append(f"teacher_tta must be one of {list(TEACHER_TTA)} (or \"\" for the card's), "
                        f"got {self.teacher_tta!r}")
        if self.merge not in MERGES:
            errs.append(f"merge must be one of {list(MERGES)}, got {self.merge!r}")
        if self.cache_runner not in RUNNERS:
            errs.append(f"cache_runner must be one of {list(RUNNERS)}, got {self.cache_runner!r}")
        if self.cache_epochs < 0:
            errs.append(f"cache_epochs must be >= 0, got {self.cache_epochs}")
        if self.cache_first < 0:
            errs.append(f"cache_first must be >= 0, got {self.cache_first}")
        elif self.cache_first and self.cache_first >= (self.cache_epochs or self.loop.epochs):
            errs.append(f"cache_first must be below the cached epochs ({self.cache_epochs or self.loop.epochs}), "
                        f"got {self.cache_first}: raise cache_epochs to cache the epochs it should start at")
        if self.teacher and self.extra_teachers:
            errs.append("give either teacher (a card or checkpoint) or extra_teachers, not both")
        if errs:
            raise ValueError("DistillConfig: " + "; ".join(errs))


def default_cache_dir(cfg: DistillConfig) -> Path:
    from ferry.data import default_cache_dir as base

    return Path(cfg.cache_dir) if cfg.cache_dir else base() / "logits"


def teacher_signal(src: Artifact | str | None, cfg: DistillConfig) -> TeacherSignal:
    """The KD teacher of ``cfg``: an ensemble card, a checkpoint, or ``src`` (plus ``extra_teachers``)."""
    if isinstance(src, (str, Path)):  # the CLI's --teacher NAME.ensemble.json
        cfg = replace(cfg, teacher=str(src))
        src = None
    if cfg.teacher and ensemble_card.is_card(cfg.teacher):
        return TeacherSignal.from_card(cfg.teacher, cfg.teacher_tta, cfg.merge)
    if cfg.teacher:
        src = Artifact.load(cfg.teacher)
    if src is None:
        raise TeacherError("distill: no teacher: pass --teacher or set teacher in the config")
    return TeacherSignal.of([src] + [Artifact.load(p) for p in cfg.extra_teachers], cfg.teacher_tta or "none")


def distill(src: Artifact | str | None, cfg: DistillConfig, out_dir: Path, prepared: Prepared | None = None,
            max_epochs_this_run: int | None = None) -> Artifact:
    """Distil the teacher (``src``, or ``cfg.teacher``: an ensemble card or checkpoint) into the student; returns
    the student Artifact. ``prepared``: the splits at the source resolution (``ferry.splits.prepare_source``)."""
    out_dir = Path(out_dir)
    signal = teacher_signal(src, cfg)
    parent = src if isinstance(src, Artifact) else signal.members[0]  # a card's lineage runs through member 0
    if cfg.init_checkpoint:
        model, init_card = checkpoint.load_model(cfg.init_checkpoint)
        model.train()
        pre = Preprocess.from_dict(init_card["preprocessing"])
        size = cfg.student.input_size
        if size and (size, size) != pre.size:
            log.info("distill: %s runs at %d x %d px (its checkpoint's input: %d x %d)", cfg.init_checkpoint, size,
                     size, *pre.size)
            pre = replace(pre, size=(size, size))
    else:
        model, init_card = cfg.student.build(), None
        pre = cfg.student.preprocess()
    source = prepared or prepare_source(cfg.data)
    data = resized(source, pre)

    def card(m: torch.nn.Module, extra: dict) -> dict:
        if init_card is None:
            return card_for(cfg.student, m, pre, extra)
        keep = {k: v for k, v in init_card.items() if k in ("arch", "model_kwargs", "num_classes", "in_chans",
                                                          "preprocessing", "labels", checkpoint.PRUNING_KEY)}
        return {**keep, "preprocessing": pre.to_dict(), "params": registry.count_params(m),
                "macs": registry.count_macs(m, (1, pre.channels, *pre.size)), "init_checkpoint": cfg.init_checkpoint,
                **extra}

    loss_fn = params_fn = None
    t_cache = 0.0
    cache_info = None
    if cfg.mode == "cached":
        t0 = time.time()
        trainer.init_distributed()  # under torchrun the ranks shard the cache's faces
        cache = LogitCache.build(signal, source.train_x, cfg.aug, cfg.loop.seed, cfg.cache_epochs or cfg.loop.epochs,
                                 default_cache_dir(cfg), cfg.cache_runner, cfg.loop.bf16, cfg.loop.threads,
                                 str(trainer.resolve_device(cfg.loop.device)))
        t_cache = time.time() - t0
        cache_info = {**cache.describe(), "first": cfg.cache_first}
        read = Shifted(cache, cfg.cache_first)  # offset 0 reads the cache as it is
        loss_fn, params_fn = read.loss_fn(cfg.temperature, cfg.alpha), read.params
    elif cfg.mode == "online":
        loss_fn = online_loss_fn(signal, source.train_x, cfg.temperature, cfg.alpha, cfg.loop.bf16)
    best_tmp = out_dir / "work" / "best.safetensors"

    def on_best(m: torch.nn.Module, st: trainer.TrainState) -> None:
        checkpoint.save_model(best_tmp, m, card(m, {"epoch": st.epoch, "val_acc": st.best_acc}))

    teachers = [m.sha256 for m in signal.members]
    fingerprint = {"config": asdict(cfg), "data": data.content_hash, "teachers": teachers,
                   "teacher": signal.describe()}
    state = trainer.fit(model, data.train_x, data.train_y, data.val_x, data.val_y, pre, cfg.loop, cfg.aug,
                        out_dir / "work", loss_fn=loss_fn, params_fn=params_fn, on_best=on_best,
                        fingerprint=fingerprint, desc=f"distill[{cfg.mode}]",
                        max_epochs_this_run=max_epochs_this_run, stage="student")
    if trainer._rank() != 0:
        return None  # type: ignore[return-value]
    best, _ = checkpoint.load_model(best_tmp)
    test = evaluate_split(best, data.test_x, data.test_y, pre, tta=reported_tta(cfg.loop))
    final_card = card(best, {"epoch": state.best_epoch, "val_acc": state.best_acc, "config": asdict(cfg),
                             "data_hash": data.content_hash, "teachers": teachers, "teacher": signal.describe()})
    final = out_dir / f"{cfg.name}.safetensors"
    checkpoint.save_model(final, best, final_card)
    train_s = sum(h["epoch_s"] for h in state.history)
    art = Artifact.create(
        name=cfg.name, stage="student", path=final, config=asdict(cfg), preprocessing=pre.to_dict(), parent=parent,
        metrics={"params": final_card["params"], "macs": final_card["macs"], "val_acc": state.best_acc,
                 "best_epoch": state.best_epoch, "epochs_run": state.epoch, "train_wall_s": train_s,
                 "cache_wall_s": t_cache, "cache": cache_info, "teacher": signal.describe(), "test": test,
                 "data_hash": data.content_hash, "embedded_default": data.embedded, "history": state.history,
                 "hardware": hardware(), "teacher_test_accuracy":
                     signal.members[0].metrics.get("test", {}).get("accuracy")},
    )
    art.save()
    log.info("distill: %s params %.2fM MACs %.1fM, val %.4f, PublicTest %.4f [98%% CI %.4f, %.4f] n=%d; "
             "train %.0f s + cache %.0f s", cfg.name, final_card["params"] / 1e6, final_card["macs"] / 1e6,
             state.best_acc, test["accuracy"], test["ci98_low"], test["ci98_high"], test["n"], train_s, t_cache)
    return art


def _load_teacher(path: str) -> Artifact | str:
    if ensemble_card.is_card(path):
        ensemble_card.read(path)  # a bad card is bad input: said before anything trains
        return path
    return Artifact.load(path)


def main(argv: list[str] | None = None) -> int:
    return cfgio.stage_main(DistillConfig, distill, argv, prog="ferry-distill",
                            description="Distil a teacher artifact into a student.", out="artifacts/student",
                            load=_load_teacher,
                            inputs=[cfgio.Input("--teacher", "teacher artifact (.safetensors with its .artifact.json) "
                                                             "or ensemble card (NAME.ensemble.json)")],
                            config_help="TOML with DistillConfig fields and [student] [data] [loop] [aug] tables",
                            set_example="loop.epochs=3", summary=summary_json,
                            errors=(ResumeError, CacheMismatch, TeacherError, FloatingPointError), trains=True)


if __name__ == "__main__":
    raise SystemExit(main())
