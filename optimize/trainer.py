"""The training loop shared by the teacher and distillation stages.

Reads top to bottom: per epoch, a seeded permutation and seeded augmentation parameters (so an epoch is
reproducible from (seed, epoch) alone), a loss over the batch, an evaluation on the validation slice, an atomic
checkpoint of everything needed to resume (model, optimizer, schedule, RNG, history) and the best model so far.
A kill -9 loses at most the epoch in flight; a deadline (``--stop-by``, :mod:`ferry.deadline`) stops the run
before an epoch that would not end by it, so a session's end loses nothing. With ``torchrun`` (gloo on CPU) each
rank trains on its shard and gradients are averaged by DistributedDataParallel; rank 0 evaluates and writes.
"""

from __future__ import annotations

import atexit
import json
import logging
import math
import os
import re
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn
from tqdm import tqdm

from ferry import deadline as stop_by
from ferry.hostinfo import CpuClock, bf16_pays, isa
from ferry.io import atomic_path, folder_lock
from ferry_robot import tta as tta_mod
from ferry_robot.preprocess import Preprocess
from models.predict import TorchPredictor, predict
from optimize import augment

log = logging.getLogger(__name__)

# A loss takes (logits, labels, sample indices, epoch, augmentation params) and returns a scalar.
LossFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, int, torch.Tensor], torch.Tensor]
ParamsFn = Callable[[int], torch.Tensor]  # epoch -> (N, N_PARAMS) augmentation rows for the whole train set


DEVICES = ("auto", "cpu", "cuda")
OPTIMIZERS = ("adam", "adamw", "sgd")


def resolve_device(name: str = "auto") -> torch.device:
    """The torch device a ``loop.device`` names: "auto" is CUDA when this torch sees a GPU, else the CPU; under
    torchrun each rank takes the GPU of its LOCAL_RANK. Asking for "cuda" without one is an error, not a fallback."""
    if name not in DEVICES:
        raise ValueError(f"device must be one of {list(DEVICES)}, got {name!r}")
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ValueError("loop.device = 'cuda', but this torch sees no CUDA GPU (torch.cuda.is_available() is "
                         "False); use device = 'auto' or 'cpu'")
    return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")) % torch.cuda.device_count())


@dataclass(frozen=True)
class LoopConfig:
    epochs: int = 30
    batch_size: int = 128
    optimizer: str = "adamw"  # "adam" (the paper) | "adamw" | "sgd" (with Nesterov momentum)
    lr: float = 2e-3
    weight_decay: float = 5e-4
    momentum: float = 0.9  # SGD only (Nesterov)
    schedule: str = "cosine"  # "cosine" (with linear warm-up) | "plateau" (ReduceLROnPlateau, the paper)
    warmup_epochs: float = 1.0
    plateau_factor: float = 0.5
    plateau_patience: int = 3
    patience: int = 10  # early stopping: epochs without a better validation accuracy
    # The TTA of the validation pass that picks the best epoch (and drives early stopping and the plateau schedule):
    # "none" | "flip" | "tencrop" (ferry_robot.tta). A crop-trained teacher (aug.crop) is meant for ten-crop
    # testing, and on plain faces it is judged at a scale it never trained on: pick its epoch as it will be tested.
    # Costs that TTA's views (10 for tencrop) on the validation slice each epoch.
    val_tta: str = "none"
    label_smoothing: float = 0.0
    # Batch mixing (issue 20): with probability mix_p a batch is mixed with a shuffled copy of itself, by mixup
    # (pixels blended with weight lam ~ Beta(mixup_alpha, mixup_alpha)) or CutMix (a box of area 1 - lam pasted,
    # lam ~ Beta(cutmix_alpha, cutmix_alpha) and then the box's exact area), one of the two per batch when both are
    # on. The loss is lam * loss(y) + (1 - lam) * loss(y[perm]); 0 turns each off.
    mixup_alpha: float = 0.0
    cutmix_alpha: float = 0.0
    mix_p: float = 1.0
    # bf16 autocast: 2.4-2.7x faster on a CPU with AMX-BF16, ~3x slower on one without (emulated), and the GPU's
    # usual mode. "auto" is resolved when the config is built: true on a CUDA device or an AMX-BF16 CPU, else false.
    bf16: bool | str = False
    threads: int = 0  # torch intra-op threads; 0 = leave torch's default
    seed: int = 0
    device: str = "auto"  # "auto" (CUDA when torch.cuda.is_available(), else the CPU) | "cpu" | "cuda"

    def __post_init__(self) -> None:
        errs = []
        if self.epochs < 1:
            errs.append(f"epochs must be >= 1, got {self.epochs}")
        if self.batch_size < 1:
            errs.append(f"batch_size must be >= 1, got {self.batch_size}")
        if self.optimizer not in OPTIMIZERS:
            errs.append(f"optimizer must be one of {list(OPTIMIZERS)}, got {self.optimizer!r}")
        if self.schedule not in ("cosine", "plateau"):
            errs.append(f"schedule must be 'cosine' or 'plateau', got {self.schedule!r}")
        if not self.lr > 0:
            errs.append(f"lr must be > 0, got {self.lr}")
        if not (math.isfinite(self.momentum) and 0 <= self.momentum < 1):
            errs.append(f"momentum must be in [0, 1), got {self.momentum}")
        for k in ("mixup_alpha", "cutmix_alpha"):
            if not (math.isfinite(getattr(self, k)) and 0 <= getattr(self, k) <= 10):
                errs.append(f"{k} must be in [0, 10] (0 = off), got {getattr(self, k)}")
        if not (math.isfinite(self.mix_p) and 0 <= self.mix_p <= 1):
            errs.append(f"mix_p must be in [0, 1], got {self.mix_p}")
        if not 0 <= self.label_smoothing < 1:
            errs.append(f"label_smoothing must be in [0, 1), got {self.label_smoothing}")
        if self.device not in DEVICES:
            errs.append(f"device must be one of {list(DEVICES)}, got {self.device!r}")
        if self.val_tta not in tta_mod.MODES:
            errs.append(f"val_tta must be one of {list(tta_mod.MODES)}, got {self.val_tta!r}")
        if self.bf16 == "auto" and not errs:
            object.__setattr__(self, "bf16", bf16_auto(self.device))
        elif not isinstance(self.bf16, bool):
            errs.append(f"bf16 must be true, false or \"auto\", got {self.bf16!r}")
        if errs:
            raise ValueError("LoopConfig: " + "; ".join(errs))


def bf16_auto(device: str = "auto", flags: list[str] | None = None) -> bool:
    """``loop.bf16 = "auto"``: bf16 where it pays — on a CUDA device (``device`` "cuda", or "auto" with a GPU
    visible) or a CPU with bf16 units, AMX-BF16 or AVX512-BF16 (``ferry.hostinfo.bf16_pays``); fp32 elsewhere."""
    on_gpu = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    return bool(on_gpu or (bf16_pays() if flags is None else bf16_pays(flags)))


@dataclass
class TrainState:
    epoch: int = 0  # epochs completed
    step: int = 0
    best_acc: float = -1.0
    best_epoch: int = -1
    lr_scale: float = 1.0  # plateau schedule's multiplier
    bad_epochs: int = 0  # plateau schedule's counter
    history: list[dict[str, float]] = field(default_factory=list)


# How a run executes, not what it computes: a run may resume on another machine with other values of these.
EXECUTION_KEYS = ("bf16", "threads", "device")


def _inert(loop: dict[str, Any], key: str) -> bool:
    """A loop setting that changes nothing in this run (SGD's momentum under Adam, mixing settings with mixing
    off, the validation's TTA left at "none"): left out of the fingerprint, so runs started before the setting
    existed still resume."""
    if key == "momentum":
        return loop.get("optimizer") != "sgd"
    if key == "val_tta":
        return loop.get("val_tta", "none") == "none"
    if key in ("mixup_alpha", "cutmix_alpha", "mix_p"):
        return not (loop.get("mix_p", 1.0) > 0 and (loop.get("mixup_alpha", 0) > 0 or loop.get("cutmix_alpha", 0) > 0))
    return False


def _semantic(fingerprint: Any) -> Any:
    """The fingerprint without execution-only settings (any ``loop`` table's EXECUTION_KEYS), so that a run
    started with bf16 on an AMX machine can resume in fp32 on an AVX2 one, and without settings that change nothing
    (inert loop keys, augmentations left off: ``augment.without_unused``), so that a run started before such a setting
    existed still resumes."""
    if isinstance(fingerprint, dict):
        out = {}
        for k, v in fingerprint.items():
            if k == "loop" and isinstance(v, dict):
                out[k] = {kk: _semantic(vv) for kk, vv in v.items() if kk not in EXECUTION_KEYS and not _inert(v, kk)}
            elif k == "aug" and isinstance(v, dict):
                out[k] = _semantic(augment.without_unused(v))
            else:
                out[k] = _semantic(v)
        return out
    if isinstance(fingerprint, list):
        return [_semantic(v) for v in fingerprint]
    return fingerprint


def _rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def _world() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def init_distributed(device: torch.device | None = None) -> None:
    """Join the process group when launched by torchrun: nccl when training on GPUs, gloo on CPUs. The group is
    destroyed when the process exits: left to the interpreter's teardown, a gloo rank could abort after its work
    was done ("terminate called without an active exception", exit -6), failing a finished run."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device is not None and device.type == "cuda" else "gloo")
        atexit.register(_leave_group)


def _leave_group() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def to_input(pixels: torch.Tensor, pre: Preprocess,
             memory_format: torch.memory_format = torch.channels_last) -> torch.Tensor:
    """Float pixels (N, 1, h, w) in [0, 255] -> model input per the contract (same formula as Preprocess.normalize),
    in ``memory_format`` (training's: ``train_memory_format``)."""
    x = pixels * pre.scale
    if pre.channels == 3:
        x = x.expand(-1, 3, -1, -1)
    mean, std = (torch.from_numpy(v).to(x.device) for v in pre.channel_stats)
    return ((x - mean) / std).contiguous(memory_format=memory_format)


NHWC_MIN_STRIDED_1X1_IN = 16  # oneDNN's ic block on AVX-512 (8 on AVX2): a strided 1x1 conv below it is unsafe


def nhwc_unsafe_convs(model: nn.Module) -> list[str]:
    """The convolutions whose channels-last (nhwc) backward oneDNN gets wrong on x86 CPUs: a strided 1x1 convolution
    with fewer input channels (per group) than the kernel's input-channel block (8 on AVX2, 16 on AVX-512) writes
    past its workspace, giving wrong weight gradients, a hang or a segfault (uxlfoundation/oneDNN#6035). Under torch
    2.14.1 it segfaults: a ``fer_resnet`` shortcut (1x1, stride 2) from a 4- or 8-channel stage at 48 px on the AVX2
    and the AVX-512 EPYC; ``Conv2d(c, 16, 1, 2)`` at 48 px for c = 3…15 on the AVX-512 EPYC (2026-12-24); contiguous
    and with oneDNN off it runs. ferry's own nets have ≥ 32 channels there; narrow ones come from tests, pruning or
    a user's widths."""
    return [name for name, m in model.named_modules()
            if isinstance(m, nn.Conv2d) and tuple(m.kernel_size) == (1, 1) and max(m.stride) > 1
            and m.in_channels // m.groups < NHWC_MIN_STRIDED_1X1_IN]


def train_memory_format(model: nn.Module, device: torch.device) -> torch.memory_format:
    """channels_last (faster convolutions: NCHW trains the w48 at 0.84× its speed on CPU, BENCHMARKS "Training
    throughput"), except on a CPU for a model with an ``nhwc_unsafe_convs`` convolution, which trains in the
    contiguous format (the same training up to float rounding, without the oneDNN bug)."""
    if device.type == "cpu" and nhwc_unsafe_convs(model):
        return torch.contiguous_format
    return torch.channels_last


@torch.no_grad()
def predict_logits(model: nn.Module, images: np.ndarray, pre: Preprocess, batch_size: int = 256,
                   progress: bool = False, desc: str = "eval", tta: str = "none") -> np.ndarray:
    """Logits for uint8 face crops through the contract, no TTA unless ``tta`` names one (``models.predict``: its
    views merged as the robot merges them; on the model's device, in the channels-last format training uses)."""
    return predict(TorchPredictor(model, pre, channels_last=True), images, tta, batch_size,
                   desc if progress else None)


def make_optimizer(groups: list[dict[str, Any]], cfg: LoopConfig) -> torch.optim.Optimizer:
    """The optimizer a ``loop.optimizer`` names, over parameter groups that carry their own weight decay."""
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(groups, lr=cfg.lr, momentum=cfg.momentum, nesterov=cfg.momentum > 0)
    return (torch.optim.AdamW if cfg.optimizer == "adamw" else torch.optim.Adam)(groups, lr=cfg.lr)


def mixing_on(cfg: LoopConfig) -> bool:
    return cfg.mix_p > 0 and (cfg.mixup_alpha > 0 or cfg.cutmix_alpha > 0)


def mix_batch(x: torch.Tensor, cfg: LoopConfig, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Mixup or CutMix of a batch of model inputs (N, C, H, W) with a permutation of itself. Every draw comes from
    one seed taken from ``gen`` (seeded per epoch), so a resumed run mixes as the uninterrupted one would. Returns
    (mixed x, perm, lam): the loss is lam * loss(y) + (1 - lam) * loss(y[perm]). Unmixed: (x, identity, 1.0)."""
    n = x.shape[0]
    rng = np.random.default_rng(int(torch.randint(0, 2 ** 62, (1,), generator=gen)))
    if rng.random() >= cfg.mix_p or n < 2:
        return x, torch.arange(n), 1.0
    use_cutmix = cfg.cutmix_alpha > 0 and (cfg.mixup_alpha <= 0 or rng.random() < 0.5)
    alpha = cfg.cutmix_alpha if use_cutmix else cfg.mixup_alpha
    lam = float(rng.beta(alpha, alpha))
    perm = torch.from_numpy(rng.permutation(n))
    partner = x[perm.to(x.device)]
    if not use_cutmix:
        return lam * x + (1 - lam) * partner, perm, lam
    h, w = x.shape[-2:]  # a box of area ~(1 - lam) centred anywhere, clipped to the image; lam = what is left
    ch, cw = int(round(h * math.sqrt(1 - lam))), int(round(w * math.sqrt(1 - lam)))
    cy, cx = int(rng.integers(h)), int(rng.integers(w))
    y0, y1 = max(cy - ch // 2, 0), min(cy - ch // 2 + ch, h)
    x0, x1 = max(cx - cw // 2, 0), min(cx - cw // 2 + cw, w)
    out = x.clone()
    out[..., y0:y1, x0:x1] = partner[..., y0:y1, x0:x1]
    return out, perm, 1.0 - (y1 - y0) * (x1 - x0) / float(h * w)


def _lr_at(cfg: LoopConfig, state: TrainState, step: int, steps_per_epoch: int) -> float:
    if cfg.schedule == "plateau":
        warm = cfg.warmup_epochs * steps_per_epoch
        return cfg.lr * state.lr_scale * (min(1.0, (step + 1) / warm) if warm > 0 else 1.0)
    total = cfg.epochs * steps_per_epoch
    warm = cfg.warmup_epochs * steps_per_epoch
    if step < warm:
        return cfg.lr * (step + 1) / warm
    t = (step - warm) / max(1, total - warm)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))


# -------------------------------------------------------------------------------------------- checkpoint (resume)
def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"opt.{pid}.{k}"] = v.detach().contiguous().cpu()
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _unflatten_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        _, pid, k = key.split(".", 2)
        state.setdefault(int(pid), {})[k] = v
    for key, v in meta["scalars"].items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


# Each file of a resume state stays under this many bytes of tensors, so a run's work/ folder can be committed
# (the project keeps every committed file <= 25 MB) and continued in the next session: an AdamW state is 3x the
# model (weights + two moments), 34 MB for a 2.8 M-parameter net. The rest goes into part files beside it.
RESUME_PART_BYTES = 24_000_000


def _stem(path: Path) -> str:
    return path.name[: -len(".safetensors")] if path.name.endswith(".safetensors") else path.name


def _part_names(path: Path, state: TrainState, n: int) -> list[str]:
    return [f"{_stem(path)}.e{state.epoch:04d}.part{i + 1}.safetensors" for i in range(n)]


def save_resume(path: Path, model: nn.Module, opt: torch.optim.Optimizer, state: TrainState,
                extra: dict[str, Any], part_bytes: int | None = None) -> None:
    """Write the resume state: ``path`` (metadata, RNG, the model and as many optimizer tensors as fit) plus, when
    it would pass ``part_bytes`` (default ``RESUME_PART_BYTES``), part files ``<stem>.e<epoch>.partN.safetensors``
    beside it. Parts are written first and ``path`` last, each atomically, so a crash leaves the previous state
    whole; parts of earlier epochs are removed once the new ``path`` is in place."""
    path = Path(path)
    limit = part_bytes or RESUME_PART_BYTES
    tensors = {"rng.torch": torch.get_rng_state()}
    tensors.update({f"model.{k}": v.detach().contiguous().cpu() for k, v in model.state_dict().items()})
    opt_t, opt_meta = _flatten_optimizer(opt)
    tensors.update(opt_t)
    groups: list[list[str]] = [[]]
    size = 0
    for k, v in tensors.items():
        nbytes = v.numel() * v.element_size()
        if groups[-1] and size + nbytes > limit:
            groups.append([])
            size = 0
        groups[-1].append(k)
        size += nbytes
    names = _part_names(path, state, len(groups) - 1)
    for name, keys in zip(names, groups[1:]):
        with atomic_path(path.parent / name) as tmp:
            save_file({k: tensors[k] for k in keys}, str(tmp))
    meta = {"state": state.__dict__, "optimizer": opt_meta, "extra": extra, "parts": names}
    with atomic_path(path) as tmp:
        save_file({k: tensors[k] for k in groups[0]}, str(tmp), metadata={"ferry_resume": json.dumps(meta)})
    for old in path.parent.glob(f"{_stem(path)}.e*.part*.safetensors"):
        if old.name not in names:
            old.unlink(missing_ok=True)


class ResumeError(ValueError):
    """A resume state that cannot be continued: unreadable, incomplete, out of range, or another run's."""


RESUME_MAX_BYTES = 1 << 30  # one file of a resume state (the main file or a part); ours stay under 25 MB


def _safetensors_file(path: Path, whole: Path) -> "safe_open":
    fresh = f"delete {whole.parent} (or just {whole.name} and its parts) to start afresh"
    if path.is_symlink() or not path.is_file():
        raise ResumeError(f"{path}: not a regular file; a resume state is plain files in its work/ folder; {fresh}")
    size = path.stat().st_size
    if size > RESUME_MAX_BYTES:
        raise ResumeError(f"{path}: {size} bytes, more than any resume file ferry writes; {fresh}")
    try:
        return safe_open(str(path), framework="pt")
    except Exception as e:  # safetensors raises its own error types for empty, truncated and garbage files
        raise ResumeError(f"{path}: not a readable resume state ({type(e).__name__}: {str(e)[:120]}); "
                          f"{fresh}") from None


def read_resume_meta(path: Path) -> dict[str, Any]:
    """The metadata of a resume state, checked: its keys, its state's fields and its parts (plain names of files
    beside it, never a path that leaves the folder)."""
    path = Path(path)
    fresh = f"delete {path.parent} (or just {path.name} and its parts) to start afresh"
    with _safetensors_file(path, path) as f:
        raw = (f.metadata() or {}).get("ferry_resume")
    try:
        meta = json.loads(raw) if raw is not None else None
    except ValueError:
        meta = None
    if not isinstance(meta, dict) or not {"state", "optimizer", "extra", "parts"} <= set(meta):
        raise ResumeError(f"{path}: a safetensors file without ferry's resume metadata (state, optimizer, extra, "
                          f"parts); {fresh}")
    parts, state = meta["parts"], meta["state"]
    pattern = re.compile(re.escape(_stem(path)) + r"\.e\d{4,}\.part\d+\.safetensors")
    if not isinstance(parts, list) or not all(isinstance(n, str) and pattern.fullmatch(n) for n in parts):
        raise ResumeError(f"{path}: its parts must be files named {_stem(path)}.eNNNN.partN.safetensors beside it, "
                          f"got {str(parts)[:160]}; {fresh}")
    names = {f.name for f in fields(TrainState)}
    if not isinstance(state, dict) or set(state) != names:
        raise ResumeError(f"{path}: its training state must have exactly {sorted(names)}; {fresh}")
    ints = ("epoch", "step", "best_epoch", "bad_epochs")
    if not all(isinstance(state[k], int) and not isinstance(state[k], bool) for k in ints) or \
            not all(isinstance(state[k], (int, float)) and math.isfinite(state[k]) for k in ("best_acc", "lr_scale")) \
            or state["epoch"] < 0 or state["step"] < 0 or not -1 <= state["best_epoch"] <= state["epoch"] \
            or not isinstance(state["history"], list) or len(state["history"]) > state["epoch"]:
        raise ResumeError(f"{path}: its training state is out of range (epoch {state.get('epoch')!r}, best epoch "
                          f"{state.get('best_epoch')!r}, step {state.get('step')!r}); {fresh}")
    return meta


def record_state(work: Path, name: str, stage: str, **about: Any) -> list[Path]:
    """Write an Artifact record beside each file of an unfinished run's state in ``work`` (best so far, resume state,
    its parts) so a committed state says what it is: the run's config and data hash (from the resume fingerprint),
    how far it got, its validation curve, the host, and that it is unfinished, not a result."""
    from ferry.hostinfo import hardware
    from models import checkpoint
    from models.artifact import Artifact

    meta = read_resume_meta(work / "resume.safetensors")
    st, fp = meta["state"], meta["extra"].get("fingerprint", {})
    best = work / "best.safetensors"  # a prune step's recovery keeps its best in memory: no file, no preprocessing
    pre = checkpoint.read_card(best)["preprocessing"] if best.is_file() else {}
    progress = {"unfinished": True, **about, "epochs_run": st["epoch"], "best_epoch": st["best_epoch"],
                "val_acc": st["best_acc"], "history": st["history"], "data_hash": fp.get("data"),
                "train_wall_s": sum(h["epoch_s"] for h in st["history"]), "hardware": hardware()}
    roles = [(best, "the best checkpoint so far (by validation)")] if best.is_file() else []
    roles += [(work / "resume.safetensors", "the resume state (model, optimizer, RNG, history) of the last epoch")]
    roles += [(part, "a part of the resume state") for part in sorted(work.glob("resume.e*.part*.safetensors"))]
    return [Artifact.create(name=name, stage=stage, path=f, config=fp.get("config", {}), preprocessing=pre,
                            metrics={**progress, "role": role}).save() for f, role in roles]


def read_resume_tensors(path: Path, meta: dict[str, Any] | None = None) -> dict[str, torch.Tensor]:
    """Every tensor of a resume state: ``path`` and each part its metadata names (``model.*``, ``opt.*``, RNG)."""
    path = Path(path)
    meta = meta if meta is not None else read_resume_meta(path)
    with _safetensors_file(path, path) as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    for name in meta["parts"]:
        part = path.parent / name
        if not part.exists():
            raise ResumeError(f"{path}: its part {name} is missing (a resume state is {path.name} and every "
                              f"part it names: {meta['parts']}); copy them all into {path.parent}, or delete "
                              f"{path.name} to start afresh")
        with _safetensors_file(part, path) as f:
            tensors.update({k: f.get_tensor(k) for k in f.keys()})
    return tensors


def load_resume(path: Path, model: nn.Module, opt: torch.optim.Optimizer,
                meta: dict[str, Any] | None = None) -> tuple[TrainState, dict[str, Any]]:
    path = Path(path)
    meta = meta if meta is not None else read_resume_meta(path)
    tensors = read_resume_tensors(path, meta)
    try:
        model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        _unflatten_optimizer(opt, {k: v for k, v in tensors.items() if k.startswith("opt.")}, meta["optimizer"])
        torch.set_rng_state(tensors["rng.torch"])
    except (RuntimeError, KeyError, ValueError, TypeError, IndexError) as e:
        raise ResumeError(f"{path}: its tensors do not fit this model and optimizer ({type(e).__name__}: "
                          f"{str(e).splitlines()[0][:160]}); delete {path.parent} to start afresh") from None
    return TrainState(**meta["state"]), meta["extra"]


# -------------------------------------------------------------------------------------------------------- the loop
def fit(
    model: nn.Module,
    train_images: np.ndarray,
    train_labels: np.ndarray,
    val_images: np.ndarray,
    val_labels: np.ndarray,
    pre: Preprocess,
    cfg: LoopConfig,
    aug_cfg: augment.AugConfig,
    work_dir: Path,
    *,
    loss_fn: LossFn | None = None,
    params_fn: ParamsFn | None = None,
    on_best: Callable[[nn.Module, TrainState], None] | None = None,
    fingerprint: dict[str, Any] | None = None,
    desc: str = "train",
    max_epochs_this_run: int | None = None,
    stage: str | None = None,
) -> TrainState:
    """Train ``model`` in place; resumes from ``work_dir/resume.safetensors`` if it exists and matches.

    ``fingerprint`` (config, data hash) is stored in the resume file; a resume file with another fingerprint is an
    error, so a changed recipe never silently continues an old run. ``stage`` (the Artifact stage the run trains:
    teacher, student, pruned) is stored beside it, outside the fingerprint, so a kept state's records say what it
    is. ``on_best`` is called (rank 0) whenever the validation accuracy improves; the model is left with the *last*
    epoch's weights.
    """
    init_distributed(resolve_device(cfg.device))
    work_dir = Path(work_dir)
    if _rank() != 0:  # rank 0 holds the folder's lock for every rank (only it writes there)
        return _fit(model, train_images, train_labels, val_images, val_labels, pre, cfg, aug_cfg, work_dir,
                    loss_fn, params_fn, on_best, fingerprint, desc, max_epochs_this_run, stage)
    with folder_lock(work_dir, "training"):
        return _fit(model, train_images, train_labels, val_images, val_labels, pre, cfg, aug_cfg, work_dir,
                    loss_fn, params_fn, on_best, fingerprint, desc, max_epochs_this_run, stage)


def _fit(model, train_images, train_labels, val_images, val_labels, pre, cfg, aug_cfg, work_dir, loss_fn,
         params_fn, on_best, fingerprint, desc, max_epochs_this_run, stage=None) -> TrainState:
    rank, world = _rank(), _world()
    device = resolve_device(cfg.device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    work_dir.mkdir(parents=True, exist_ok=True)
    resume_path = work_dir / "resume.safetensors"
    fingerprint = _semantic(json.loads(json.dumps(fingerprint or {})))
    torch.manual_seed(cfg.seed)
    torch.set_flush_denormal(True)  # denormals in late-training gradients cost 10x on x86

    fmt = train_memory_format(model, device)
    model = model.to(device=device, memory_format=fmt)
    if fmt != torch.channels_last and rank == 0:
        log.warning("%s: training in the contiguous memory format, not channels_last: %s is a strided 1x1 "
                    "convolution with < %d input channels, whose channels-last backward oneDNN gets wrong on CPUs "
                    "(uxlfoundation/oneDNN#6035: wrong gradients or a segfault)", desc,
                    ", ".join(nhwc_unsafe_convs(model)[:3]), NHWC_MIN_STRIDED_1X1_IN)
    if device.type != "cpu":
        log.info("%s: training on %s (%s)", desc, device, torch.cuda.get_device_name(device))
    elif cfg.bf16 and rank == 0 and not bf16_pays():
        log.warning("%s: loop.bf16 = true on a CPU without bf16 units (AMX-BF16 or AVX512-BF16; ISA: %s): bf16 "
                    "autocast is slower than fp32 here; it is a per-host switch outside the resume fingerprint, so "
                    "set loop.bf16 = \"auto\" or false (e.g. nox -s distill -- --set distill.loop.bf16=false) and "
                    "resume", desc, " ".join(isa()) or "unknown")
    decay = [p for n, p in model.named_parameters() if p.ndim > 1]
    no_decay = [p for n, p in model.named_parameters() if p.ndim <= 1]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    opt = make_optimizer(groups, cfg)
    state = TrainState()
    if resume_path.exists() or resume_path.is_symlink():
        meta = read_resume_meta(resume_path)
        # both sides through _semantic: a state saved before a key became inert or existed compares equal
        if not isinstance(meta["extra"], dict) or _semantic(meta["extra"].get("fingerprint")) != fingerprint:
            raise ResumeError(f"{resume_path} belongs to another run (config or data differ); delete {work_dir} "
                              f"or pick another out_dir to start afresh")
        if meta["state"]["epoch"] > cfg.epochs:
            raise ResumeError(f"{resume_path} has run {meta['state']['epoch']} epochs, more than this run's "
                              f"{cfg.epochs}; delete {work_dir} or pick another out_dir to start afresh")
        state, extra = load_resume(resume_path, model, opt, meta)
        log.info("%s: resumed from %s at epoch %d (best %.4f @ %d)", desc, resume_path, state.epoch,
                 state.best_acc, state.best_epoch)
    net: nn.Module = model
    if world > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    n = len(train_labels)
    images_t = torch.from_numpy(np.ascontiguousarray(train_images))
    labels_t = torch.from_numpy(np.asarray(train_labels, np.int64))
    # On a GPU the faces (uint8: 25,523 x 48 x 48 is 59 MB) and each epoch's augmentation rows live there, so the
    # augmentation runs on the device too, not on the host's cores; on the CPU nothing moves.
    on_gpu = device.type != "cpu"
    images_d = images_t.to(device) if on_gpu else images_t
    steps_per_epoch = math.ceil(n / (cfg.batch_size * world))
    loss_fn = loss_fn or (lambda logits, y, idx, ep, prm: F.cross_entropy(logits, y,
                                                                             label_smoothing=cfg.label_smoothing))
    stop_at = cfg.epochs if max_epochs_this_run is None else min(cfg.epochs, state.epoch + max_epochs_this_run)
    deadline = stop_by.from_env()  # --stop-by / FERRY_STOP_BY: stop at an epoch boundary before it
    timed: list[float] = []  # this process's whole epochs (training, validation, save), in seconds

    while state.epoch < stop_at:
        if state.best_epoch >= 0 and state.epoch - state.best_epoch > cfg.patience:
            log.info("%s: early stop at epoch %d, no better val_acc for %d epochs (best %.4f @ %d)", desc,
                     state.epoch, cfg.patience, state.best_acc, state.best_epoch)
            break
        if deadline is not None:  # rank 0 decides for every rank, so they stop together
            why = stop_by.check(deadline, timed, [h["epoch_s"] for h in state.history], desc=desc,
                                epoch=state.epoch, epochs=cfg.epochs, where=str(work_dir)) if rank == 0 else None
            if world > 1:
                box = [why]
                dist.broadcast_object_list(box, src=0)
                why = box[0]
            if why is not None:
                raise stop_by.StopBy(why)
        epoch_t0 = time.time()
        epoch = state.epoch
        gen = augment.epoch_generator(cfg.seed, epoch)
        order = torch.randperm(n, generator=gen)
        params = params_fn(epoch) if params_fn else augment.sample_params(n, aug_cfg, gen)
        params_d = params.to(device) if on_gpu else params  # the loss still gets the host's rows
        mix_gen = augment.epoch_generator(cfg.seed + 7_919, epoch) if mixing_on(cfg) else None
        shard = order[rank::world]
        net.train()
        t0, seen, loss_sum, correct = time.time(), 0, 0.0, 0
        # others' load on our CPUs (all CPUs where affinity is unknown): host noise vs code
        clock = CpuClock(sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None)
        bar = tqdm(range(steps_per_epoch), desc=f"{desc} {epoch + 1}/{cfg.epochs}", unit="step",
                   disable=rank != 0, leave=False)
        for i in bar:
            idx = shard[i * cfg.batch_size:(i + 1) * cfg.batch_size]
            if idx.numel() == 0:
                continue
            lr = _lr_at(cfg, state, state.step, steps_per_epoch)
            for g in opt.param_groups:
                g["lr"] = lr
            di = idx.to(device, non_blocking=True) if on_gpu else idx
            x = to_input(augment.apply(images_d[di], params_d[di]), pre, fmt).to(device, non_blocking=True)
            y = labels_t[idx].to(device, non_blocking=True)
            lam, perm = 1.0, None
            if mix_gen is not None:
                x, perm, lam = mix_batch(x, cfg, mix_gen)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
                logits = net(x)
            loss = loss_fn(logits.float(), y, idx, epoch, params[idx])
            if lam < 1.0:  # the mixed-in partner's targets (for KD: its teacher logits, an approximation)
                pd = perm.to(y.device)
                loss = lam * loss + (1 - lam) * loss_fn(logits.float(), y[pd], idx[perm], epoch, params[idx[perm]])
            if not torch.isfinite(loss):
                raise FloatingPointError(f"{desc}: loss became {loss.item()} at epoch {epoch + 1} step {i}; "
                                         f"lower lr (now {lr:.2e}) or disable bf16")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            state.step += 1
            seen += idx.numel()
            loss_sum += loss.item() * idx.numel()
            correct += int((logits.argmax(1) == y).sum())
            bar.set_postfix(loss=f"{loss_sum / seen:.3f}", acc=f"{correct / seen:.3f}",
                            ips=f"{seen * world / (time.time() - t0):.0f}", lr=f"{lr:.1e}")
        bar.close()
        train_time = time.time() - t0
        others = clock.others()
        state.epoch += 1
        if rank == 0:
            val_logits = predict_logits(model, val_images, pre, tta=cfg.val_tta)
            val_acc = float((val_logits.argmax(1) == val_labels).mean()) if len(val_labels) else 0.0
            row = {"epoch": state.epoch, "train_loss": loss_sum / max(seen, 1), "train_acc": correct / max(seen, 1),
                   "val_acc": val_acc, "lr": lr, "epoch_s": train_time, "img_per_s": seen * world / train_time,
                   "others_cpus": None if others is None else round(others, 3)}
            state.history.append(row)
            improved = val_acc > state.best_acc
            if improved:
                state.best_acc, state.best_epoch = val_acc, state.epoch
                state.bad_epochs = 0
            else:
                state.bad_epochs += 1
                if cfg.schedule == "plateau" and state.bad_epochs >= cfg.plateau_patience:
                    state.lr_scale *= cfg.plateau_factor
                    state.bad_epochs = 0
            if improved and on_best is not None:
                on_best(model, state)
            save_resume(resume_path, model, opt, state,
                        {"fingerprint": fingerprint, **({"stage": stage} if stage else {})})
            log.info("%s epoch %d/%d: loss %.4f train_acc %.4f val_acc %.4f (best %.4f @ %d) %.0f img/s %.0fs; "
                     "others' load on these CPUs %s", desc, state.epoch, cfg.epochs, row["train_loss"],
                     row["train_acc"], val_acc, state.best_acc, state.best_epoch, row["img_per_s"], train_time,
                     "unknown" if others is None else f"{others:.2f}")
        if world > 1:  # share rank 0's bookkeeping so every rank stops together
            box = [state.__dict__ if rank == 0 else None]
            dist.broadcast_object_list(box, src=0)
            state = TrainState(**box[0])
        timed.append(time.time() - epoch_t0)
    if device.type != "cpu":
        model.to("cpu")  # callers save, prune and evaluate on the CPU
    return state
