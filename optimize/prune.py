"""Prune stage: structured channel pruning with Torch-Pruning's DepGraph, recovered by distillation.

``python -m optimize.prune --src artifacts/student/x.safetensors --out artifacts/pruned [--set ratio=0.5]``

Each of ``steps`` iterations removes a share of the channels of every prunable group (the classifier is ignored,
widths are rounded to multiples of ``round_to`` so the int8 kernels stay SIMD-friendly), ranked by ``importance``
(L2 magnitude, or first-order Taylor from a few labelled batches), then fine-tunes for ``recovery_epochs`` with the
KD loss against the teacher's cached logits (``optimize.kd.LogitCache``), keeping the best epoch by
validation accuracy.

The output reloads without pickles: the safetensors file holds the pruned state_dict, and its card holds the
Torch-Pruning *pruning history* (root module, in/out, channel indices) as JSON; ``models.checkpoint.load_model``
rebuilds the original architecture from the card and replays the history on it before loading the weights.
Resumable: a finished step is checkpointed in ``out_dir/work/step<k>.safetensors``; rerunning continues after it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
import torch_pruning as tp
from torch import nn

from ferry import config as cfgio
from ferry.hostinfo import hardware
from ferry.splits import DataConfig, Prepared, prepare_source, resized
from ferry_robot import LABELS
from ferry_robot.preprocess import Preprocess
from models import checkpoint, registry
from models.artifact import Artifact
from models.checkpoint import PRUNING_FORMAT, PRUNING_KEY, history_json, layer_widths
from optimize import augment, trainer
from optimize.kd import RUNNERS, TEACHER_TTA, Shifted
from optimize.trainer import ResumeError
from ferry import stats

log = logging.getLogger(__name__)

IMPORTANCES = ("l2", "taylor")


class PruneError(ValueError):
    """Pruning could not be done or replayed (the message lists every problem)."""


def _recovery_loop() -> trainer.LoopConfig:
    return trainer.LoopConfig(epochs=1, lr=5e-4, warmup_epochs=0.1, weight_decay=5e-4, patience=100)


@dataclass(frozen=True)
class PruneConfig:
    name: str = ""  # output name; "" = "<src name>.pruned"
    ratio: float = 0.5  # fraction of channels removed per group after the last step
    importance: str = "l2"  # "l2" | "taylor"
    round_to: int = 8  # remaining widths are multiples of this (SIMD-friendly)
    steps: int = 2  # iterative pruning: the ratio is reached linearly over this many prune+recover steps
    recovery_epochs: int = 2  # fine-tuning epochs after each step (0 = none); replaces loop.epochs
    kd_T: float = 4.0  # distillation temperature
    kd_alpha: float = 0.9  # weight of the KD term; 0 = plain cross-entropy recovery, no teacher needed
    cache_dir: str = ""  # teacher-logit cache root; "" = the distill stage's ($FERRY_CACHE_DIR/logits)
    cache_epochs: int = 0  # cached augmentations; 0 = steps × recovery_epochs. Set to the distill recipe's
    #                        epoch count (with the same aug and loop.seed) to reuse its cache as is.
    teacher_tta: str = ""  # views the cached teacher logits average ("none" | "flip" | "tencrop"); "" = "none"
    #                        here, and the [distill] table's in a recipe (so its cache is reused)
    cache_runner: str = "torch"  # "torch" | "onnx": how the cache's teacher runs (optimize.kd)
    taylor_batches: int = 8  # labelled batches whose gradients feed the Taylor importance
    max_layer_ratio: float = 0.9  # no layer loses more than this fraction of its channels
    train_subset: int = 0  # recover on this many training images (seeded draw); 0 = all of them
    data: DataConfig = field(default_factory=DataConfig)
    loop: trainer.LoopConfig = field(default_factory=_recovery_loop)
    aug: augment.AugConfig = field(default_factory=augment.AugConfig)

    def __post_init__(self) -> None:
        errs = []
        if not 0.0 < self.ratio < 1.0:
            errs.append(f"ratio must be in (0, 1), got {self.ratio}")
        if self.importance not in IMPORTANCES:
            errs.append(f"importance must be one of {list(IMPORTANCES)}, got {self.importance!r}")
        if self.round_to < 1:
            errs.append(f"round_to must be >= 1, got {self.round_to}")
        if self.steps < 1:
            errs.append(f"steps must be >= 1, got {self.steps}")
        if self.recovery_epochs < 0:
            errs.append(f"recovery_epochs must be >= 0, got {self.recovery_epochs}")
        if not self.kd_T > 0:
            errs.append(f"kd_T must be > 0, got {self.kd_T}")
        if not 0.0 <= self.kd_alpha <= 1.0:
            errs.append(f"kd_alpha must be in [0, 1], got {self.kd_alpha}")
        if self.train_subset < 0:
            errs.append(f"train_subset must be >= 0, got {self.train_subset}")
        if self.cache_epochs < 0:
            errs.append(f"cache_epochs must be >= 0, got {self.cache_epochs}")
        if self.teacher_tta not in ("",) + TEACHER_TTA:
            errs.append(f"teacher_tta must be one of {list(TEACHER_TTA)} (or \"\" for none), "
                        f"got {self.teacher_tta!r}")
        if self.cache_runner not in RUNNERS:
            errs.append(f"cache_runner must be one of {list(RUNNERS)}, got {self.cache_runner!r}")
        if self.taylor_batches < 1:
            errs.append(f"taylor_batches must be >= 1, got {self.taylor_batches}")
        if not self.ratio <= self.max_layer_ratio < 1.0:
            errs.append(f"max_layer_ratio must be in [ratio={self.ratio}, 1), got {self.max_layer_ratio}")
        if errs:
            raise ValueError("PruneConfig: " + "; ".join(errs))


# ------------------------------------------------------------------------------------------------ model helpers
def classifier_layers(model: nn.Module, num_classes: int) -> list[nn.Module]:
    """The layers Torch-Pruning must leave alone: the classifier head (timm's ``get_classifier`` or every
    Linear/1×1-conv producing ``num_classes`` outputs)."""
    get = getattr(model, "get_classifier", None)
    head = get() if callable(get) else None
    if isinstance(head, nn.Module) and any(True for _ in head.parameters()):
        return [head]
    found = [m for m in model.modules()
             if (isinstance(m, nn.Linear) and m.out_features == num_classes)
             or (isinstance(m, nn.Conv2d) and m.out_channels == num_classes and m.kernel_size == (1, 1))]
    if not found:
        raise PruneError(f"{type(model).__name__}: no classifier layer with {num_classes} outputs found; "
                         f"pass a model whose head is a Linear(num_classes)")
    return found


def _input_shape(card: dict[str, Any]) -> list[int]:
    pre = Preprocess.from_dict(card["preprocessing"])
    return [1, pre.channels, *pre.size]


def pruned_card(base: dict[str, Any], model: nn.Module, history: list, example_shape: list[int],
                extra: dict[str, Any]) -> dict[str, Any]:
    keep = ("arch", "model_kwargs", "num_classes", "in_chans", "preprocessing", "labels")
    card = {k: base[k] for k in keep if k in base}
    card.setdefault("labels", list(LABELS))
    card[PRUNING_KEY] = {"format": PRUNING_FORMAT, "library": f"torch-pruning {getattr(tp, '__version__', '?')}",
                         "example_input_shape": list(example_shape), "history": history_json(history),
                         "widths": layer_widths(model)}
    card["params"] = registry.count_params(model)
    card["macs"] = registry.count_macs(model, tuple(example_shape))
    card.update(extra)
    return card


# ------------------------------------------------------------------------------------------------ the stage
def _importance(name: str) -> tp.importance.Importance:
    if name == "l2":
        return tp.importance.GroupMagnitudeImportance(p=2)
    return tp.importance.GroupTaylorImportance()


def _make_pruner(model: nn.Module, cfg: PruneConfig, example: torch.Tensor, num_classes: int) -> tp.pruner.BasePruner:
    return tp.pruner.BasePruner(
        model, example, importance=_importance(cfg.importance), pruning_ratio=cfg.ratio,
        iterative_steps=cfg.steps, ignored_layers=classifier_layers(model, num_classes), round_to=cfg.round_to,
        max_pruning_ratio=cfg.max_layer_ratio, global_pruning=False)


def _taylor_gradients(model: nn.Module, data: Prepared, pre: Preprocess, cfg: PruneConfig) -> None:
    """Accumulate cross-entropy gradients over ``taylor_batches`` labelled training batches (no augmentation)."""
    model.eval()  # BN statistics stay fixed; gradients still flow
    # the pruned net may now hold a strided 1x1 conv too narrow for oneDNN's channels-last backward (the last
    # recovery trained it channels-last): the format training would pick for it now
    model.to(memory_format=trainer.train_memory_format(model, torch.device("cpu")))
    model.zero_grad(set_to_none=True)
    gen = torch.Generator().manual_seed(cfg.loop.seed)
    n = len(data.train_y)
    bs = cfg.loop.batch_size
    for _ in range(cfg.taylor_batches):
        idx = torch.randint(0, n, (min(bs, n),), generator=gen).numpy()
        x = torch.from_numpy(pre.normalize(data.train_x[idx]))
        y = torch.from_numpy(np.asarray(data.train_y[idx], np.int64))
        F.cross_entropy(model(x), y).backward()


def _recover(model: nn.Module, data: Prepared, pre: Preprocess, cfg: PruneConfig, work_dir: Path,
             kd: Any, fingerprint: dict[str, Any], desc: str) -> trainer.TrainState:
    """Fine-tune in place with KD (or CE when ``kd`` is None); leaves the best-by-validation weights loaded."""
    loop = dataclasses.replace(cfg.loop, epochs=cfg.recovery_epochs)
    best: dict[str, torch.Tensor] = {}

    def on_best(m: nn.Module, _st: trainer.TrainState) -> None:
        best.clear()
        best.update({k: v.detach().clone() for k, v in m.state_dict().items()})

    kw: dict[str, Any] = {}
    if kd is not None:
        kw = {"params_fn": kd.params, "loss_fn": kd.loss_fn(cfg.kd_T, cfg.kd_alpha)}
    state = trainer.fit(model, data.train_x, data.train_y, data.val_x, data.val_y, pre, loop, cfg.aug, work_dir,
                        on_best=on_best, fingerprint=fingerprint, desc=desc, stage="pruned", **kw)
    if best:
        model.load_state_dict(best)
    return state


def _logit_cache(teacher: Artifact | Any, source: Prepared, cfg: PruneConfig) -> Any:
    """The teacher's logits on the recovery epochs' augmented faces: ``optimize.kd.LogitCache`` over the source
    faces, the distill stage's, so a cache built by the distill run (same teacher, faces, aug and seed) is reused.
    ``teacher``: an Artifact, or a ``kd.TeacherSignal`` (e.g. an ensemble card's)."""
    from ferry.data import default_cache_dir
    from optimize.kd import LogitCache, TeacherSignal

    signal = teacher if isinstance(teacher, TeacherSignal) else TeacherSignal.of([teacher], cfg.teacher_tta or "none")
    cache_dir = Path(cfg.cache_dir) if cfg.cache_dir else default_cache_dir() / "logits"
    return LogitCache.build(signal, source.train_x, cfg.aug, cfg.loop.seed,
                            cfg.cache_epochs or cfg.steps * cfg.recovery_epochs, cache_dir,
                            cfg.cache_runner, cfg.loop.bf16, cfg.loop.threads,
                            str(trainer.resolve_device(cfg.loop.device)))


def _agreement(parent_logits: np.ndarray, logits: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    a, b = parent_logits.argmax(1), logits.argmax(1)
    return {"top1_agreement": float((a == b).mean()), "n": int(len(y)),
            "test": stats.accuracy_summary(b == y), "parent_test": stats.accuracy_summary(a == y),
            "paired_vs_parent": stats.paired_test(a == y, b == y).to_dict()}


def prune(src: Artifact, cfg: PruneConfig, out_dir: str | Path, *, teacher: Any = None,
          prepared: Prepared | None = None) -> Artifact:
    """Structurally prune ``src`` (a teacher/student/pruned checkpoint) and recover by KD from ``teacher`` (an
    Artifact or a ``kd.TeacherSignal``; default: ``src`` itself, i.e. the unpruned model teaches its pruned self).
    ``prepared``: the splits at the source resolution. Returns the pruned Artifact."""
    out_dir = Path(out_dir)
    work = out_dir / "work"
    model, card = checkpoint.load_model(src.path)
    pre = Preprocess.from_dict(card["preprocessing"])
    num_classes = int(card["num_classes"])
    shape = _input_shape(card)
    example = torch.zeros(shape)
    base_history = list(card.get(PRUNING_KEY, {}).get("history", []))
    params0, macs0 = registry.count_params(model), registry.count_macs(model, tuple(shape))
    source = prepared or prepare_source(cfg.data)  # the source faces (the logit cache's key); resized for the model
    if 0 < cfg.train_subset < len(source.train_y):
        keep = np.sort(np.random.default_rng(cfg.loop.seed).permutation(len(source.train_y))[:cfg.train_subset])
        source = dataclasses.replace(source, train_x=source.train_x[keep], train_y=source.train_y[keep])
    data = resized(source, pre)
    parent_logits = trainer.predict_logits(model, data.test_x, pre, desc="parent test")

    # the pruner sees src as loaded (already pruned if src was); a resumed run replays its finished steps on it
    pruner = _make_pruner(model, cfg, example, num_classes)
    if base_history:  # src was already pruned: the pruner's DG must know it so new history extends it
        pruner.DG._pruning_history = [list(h) for h in history_json(base_history)]
    done = sorted(int(p.stem[4:]) for p in work.glob("step*.safetensors")) if work.exists() else []
    history_rows: list[dict[str, Any]] = []
    if done:
        k = done[-1]
        step_card = checkpoint.read_card(work / f"step{k}.safetensors")
        run_id = json.loads(json.dumps({"config": asdict(cfg), "src": src.sha256}))
        if step_card.get("run") != run_id:
            raise PruneError(f"{work}: step checkpoints belong to another run (config or source differ); delete "
                             f"{work} or pick another out_dir to start afresh")
        new = [list(h) for h in step_card[PRUNING_KEY]["history"][len(base_history):]]
        pruner.DG.load_pruning_history(new)  # replays only this run's steps (src's own history is applied)
        pruner.DG._pruning_history = [list(h) for h in history_json(base_history)] + new
        pruner.current_step = k
        model.load_state_dict(checkpoint.load_state(work / f"step{k}.safetensors"))
        history_rows = list(step_card.get("steps", []))
        log.info("prune: resumed after step %d/%d (%s)", k, cfg.steps, work / f"step{k}.safetensors")

    kd = None
    kd_teacher = None
    if cfg.recovery_epochs > 0 and cfg.kd_alpha > 0 and pruner.current_step < cfg.steps:
        t_art = teacher or src
        kd = _logit_cache(t_art, source, cfg)
        kd_teacher = (t_art.describe() if hasattr(t_art, "describe")
                      else {"name": t_art.name, "stage": t_art.stage, "sha256": t_art.sha256})

    while pruner.current_step < cfg.steps:
        k = pruner.current_step + 1
        if cfg.importance == "taylor":
            _taylor_gradients(model, data, pre, cfg)
        model.eval()
        pruner.step()
        model.zero_grad(set_to_none=True)
        params_k = registry.count_params(model)
        row: dict[str, Any] = {"step": k, "params": params_k, "macs": registry.count_macs(model, tuple(shape)),
                               "widths": layer_widths(model)}
        if cfg.recovery_epochs > 0:
            fp = {"config": asdict(cfg), "step": k, "src": src.sha256, "data": data.content_hash,
                  "widths": row["widths"]}
            step_kd = Shifted(kd, (k - 1) * cfg.recovery_epochs) if kd is not None else None
            st = _recover(model, data, pre, cfg, work / f"recover{k}", step_kd, fp, f"prune {k}/{cfg.steps}")
            row.update(val_acc=st.best_acc, best_epoch=st.best_epoch, history=st.history)
        else:
            logits = trainer.predict_logits(model, data.val_x, pre, tta=cfg.loop.val_tta)  # as recovery would
            row["val_acc"] = float((logits.argmax(1) == data.val_y).mean())
        history_rows.append(row)
        model = model.to(memory_format=torch.contiguous_format)
        checkpoint.save_model(work / f"step{k}.safetensors", model,
                              pruned_card(card, model, pruner.pruning_history(), shape,
                                          {"steps": history_rows, "run": {"config": asdict(cfg), "src": src.sha256}}))
        log.info("prune step %d/%d: params %d, val_acc %.4f", k, cfg.steps, params_k, row["val_acc"])

    model = model.to(memory_format=torch.contiguous_format).eval()
    logits = trainer.predict_logits(model, data.test_x, pre, desc="pruned test")
    agree = _agreement(parent_logits, logits, data.test_y)
    name = cfg.name or f"{src.name}.pruned"
    final = out_dir / f"{name}.safetensors"
    params1, macs1 = registry.count_params(model), registry.count_macs(model, tuple(shape))
    extra = {"steps": history_rows, "config": asdict(cfg), "parent_sha256": src.sha256, "kd_teacher": kd_teacher,
             "data_hash": data.content_hash}
    checkpoint.save_model(final, model, pruned_card(card, model, pruner.pruning_history(), shape, extra))
    # prove the file reloads through the pickle-free path before recording it
    again, _ = checkpoint.load_model(final)
    with torch.no_grad():
        x = torch.from_numpy(pre.normalize(data.test_x[:8]))
        diff = float((again(x) - model(x)).abs().max())
    if diff > 1e-4:
        raise PruneError(f"{final}: reloaded model differs from the pruned model (max |Δlogit| {diff:.2e})")
    art = Artifact.create(
        name=name, stage="pruned", path=final, config=asdict(cfg), preprocessing=pre.to_dict(), parent=src,
        metrics={"params": params1, "params_parent": params0, "macs": macs1, "macs_parent": macs0,
                 "params_ratio": params1 / params0, "macs_ratio": macs1 / macs0,
                 "file_bytes": final.stat().st_size, "widths": layer_widths(model),
                 "agreement_with_parent": agree["top1_agreement"], "test": agree["test"],
                 "parent_test": agree["parent_test"], "paired_vs_parent": agree["paired_vs_parent"],
                 "steps": [{k: v for k, v in r.items() if k != "history"} for r in history_rows],
                 "kd_teacher": kd_teacher, "reload_max_abs_diff": diff, "data_hash": data.content_hash,
                 "train_n": int(len(data.train_y)),
                 "hardware": hardware()})
    art.save()
    t = agree["test"]
    log.info("prune: %s params %.2fM → %.2fM, MACs %.1fM → %.1fM, PublicTest %.4f → %.4f [98%% CI %.4f, %.4f] "
             "n=%d, agreement %.4f, McNemar p=%.3g", name, params0 / 1e6, params1 / 1e6, macs0 / 1e6, macs1 / 1e6,
             agree["parent_test"]["accuracy"], t["accuracy"], t["ci98_low"], t["ci98_high"], t["n"],
             agree["top1_agreement"], agree["paired_vs_parent"]["mcnemar_p"])
    return art


# ------------------------------------------------------------------------------------------------ CLI
def main(argv: list[str] | None = None) -> int:
    return cfgio.stage_main(
        PruneConfig, prune, argv, prog="ferry-prune", description="Structurally prune a ferry model (resumable).",
        out="artifacts/pruned", load=Artifact.load,
        inputs=[cfgio.Input("--src", "model file (or its .artifact.json) to prune"),
                cfgio.Input("--teacher", "teacher artifact for KD recovery (default: the unpruned src)", False)],
        config_help="TOML with PruneConfig keys and [data] [loop] [aug] tables", set_example="ratio=0.6",
        errors=(PruneError, checkpoint.CheckpointError, ResumeError, FloatingPointError),
        summary=lambda art: {"artifact": str(art.record_path), "params": art.metrics["params"],
                             "macs": art.metrics["macs"], "agreement_with_parent": art.metrics["agreement_with_parent"],
                             "test_accuracy": art.metrics["test"]["accuracy"]}, trains=True)


if __name__ == "__main__":
    raise SystemExit(main())
