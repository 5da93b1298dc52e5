"""Knowledge distillation's pieces, used by distillation and by pruning recovery: the Hinton KD loss, the teacher
signal (one teacher, or an ensemble card's weighted members) and the FKD-style cache of teacher logits.

The cache is keyed on the **source faces** (FER2013's 48 x 48 crops, before any resize) and on the augmentation
(config, seed, epoch), never on a student's input size: for cached epoch ``e`` the augmentation rows are
``augment.sample_params(n, aug, epoch_generator(seed + 7919, e))``, each member resizes the source faces to its
own size, applies the rows and runs its TTA views (``ferry_robot.tta``; view logits merged by their mean). So every
student size, every pruning recovery and every ensemble weighting reads the same files. Each member's logits are
stored on their own (``members/<key>/epoch_NNNN.safetensors``: the logits alone, with the sha256 of the rows that
made them, which are recomputed from the seed; 0.7 MB per member-epoch of FER2013, small enough to commit, so a
fresh machine need not rerun the teachers: ``models/reference/logits`` holds the release chain's); the ensemble's
signal is combined when read:

- ``merge = "prob"``: the log of the weighted mean of the members' softmax probabilities (the ensemble card's own
  rule, what evaluation scores);
- ``merge = "logit"``: the weighted mean of the members' logits.

A cached epoch is built once (resumable per epoch and member) and verified when read: the hash of its augmentation
rows must equal the recomputed rows', its logits must be finite and of the right shape, and its content hash must
match; a file that fails is recomputed. The rows are the same bits on every CPU (``augment.exp_exact``), so a cache
built on one host verifies on another; files from before that (2026-12-22) are carried over by
``python -m pipeline.rekey`` (``optimize.rekey``).
Under ``torchrun --nproc_per_node N`` the ranks shard the faces of each epoch and rank 0 joins the shards, so a user
with a large backbone builds the cache on more cores or machines.

Runners: ``torch`` (fp32, or bf16 autocast with ``bf16=True``: fastest on AMX-BF16 hosts) or ``onnx`` (each member
exported to fp32 ONNX and run by ONNX Runtime: 1.6-2x torch fp32 on CPUs without bf16 units, same logits to
~1e-5). ``parity`` measures a runner against torch fp32 on held-out faces; the distill stage records it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import save_file
from tqdm import tqdm

from ferry.io import atomic_path, write_json_atomic
from ferry.splits import resize_all
from ferry_robot import tta as tta_mod
from ferry_robot.preprocess import Preprocess
from models import checkpoint
from models import ensemble as ensemble_card
from models.artifact import Artifact, record_path_for
from optimize import augment, trainer

log = logging.getLogger(__name__)

TEACHER_TTA = tta_mod.MODES  # views the teacher logits are averaged over on each augmented face
MERGES = ("prob", "logit")
RUNNERS = ("torch", "onnx")
FORMAT = "ferry.teacher_logits/3"  # /2 stored the rows themselves (2.4 MB a file); /3 their hash
SEED_OFFSET = 7919  # the cache's augmentation stream: (loop.seed + SEED_OFFSET, epoch)


def kd_loss(student_logits: torch.Tensor, teacher_logits: torch.Tensor, labels: torch.Tensor,
            temperature: float = 4.0, alpha: float = 0.9) -> torch.Tensor:
    """alpha · T² · KL(softmax(t/T) ‖ softmax(s/T)) + (1 − alpha) · CE(s, y)   (Hinton et al., 2015)."""
    t = temperature
    teacher_logits = teacher_logits.to(student_logits.device)  # the cache lives on the CPU; the student may not
    soft = F.kl_div(F.log_softmax(student_logits / t, dim=1), F.log_softmax(teacher_logits / t, dim=1),
                    reduction="batchmean", log_target=True) * (t * t)
    hard = F.cross_entropy(student_logits, labels)
    return alpha * soft + (1 - alpha) * hard


class CacheMismatch(ValueError):
    """A logit cache on disk was built for another teacher, data set or augmentation."""


class TeacherError(ValueError):
    """A teacher source (checkpoint or ensemble card) cannot be used; the message says why and what to do."""


# ---------------------------------------------------------------------------------------------- the teacher
@dataclass(frozen=True)
class TeacherSignal:
    """What a student learns from: members (Artifacts), a weight and a TTA mode each, and how they merge."""

    members: tuple[Artifact, ...]
    weights: tuple[float, ...]
    tta: tuple[str, ...]
    merge: str = "prob"
    card: str = ""  # the ensemble card it came from, if any

    def __post_init__(self) -> None:
        errs = ensemble_card.check_weights(list(self.weights), len(self.members))
        if len(self.tta) != len(self.members):
            errs.append(f"{len(self.tta)} TTA modes for {len(self.members)} members")
        errs += [f"tta {t!r} is not one of {list(TEACHER_TTA)}" for t in self.tta if t not in TEACHER_TTA]
        if self.merge not in MERGES:
            errs.append(f"merge must be one of {list(MERGES)}, got {self.merge!r}")
        if not self.members:
            errs.append("no teacher")
        if errs:
            raise TeacherError("teacher: " + "; ".join(errs))

    @classmethod
    def of(cls, teachers: Sequence[Artifact], tta: str = "none", merge: str = "logit") -> "TeacherSignal":
        """Equal-weight teachers, each under ``tta`` (mean logits by default: the historical plain ensemble)."""
        return cls(tuple(teachers), (1.0,) * len(teachers), (tta,) * len(teachers), merge)

    @classmethod
    def from_card(cls, path: str | Path, tta: str = "", merge: str = "prob") -> "TeacherSignal":
        """An ensemble card's members (verified by sha256), its weights, and its members' TTA unless ``tta``
        names one mode for all of them (ten-crop on every augmented view costs 5x flip)."""
        try:
            card = ensemble_card.read(path)
        except ensemble_card.CardError as e:
            raise TeacherError(str(e)) from e
        members = tuple(Artifact.load(p) for p in card.members)
        ttas = (tta,) * len(members) if tta else card.member_tta
        return cls(members, card.weights, ttas, merge, str(path))

    def describe(self) -> dict[str, Any]:
        return {"card": self.card or None, "merge": self.merge,
                "members": [{"name": m.name, "sha256": m.sha256, "weight": w, "tta": t}
                            for m, w, t in zip(self.members, self.weights, self.tta)]}

    def combine(self, logits: Sequence[torch.Tensor]) -> torch.Tensor:
        """The ensemble's teacher logits from each member's (N, K) logits."""
        if len(logits) == 1:
            return logits[0]
        w = torch.tensor(self.weights, dtype=torch.float32)
        w = w / w.sum()
        stack = torch.stack([x.float() for x in logits])  # (M, N, K)
        if self.merge == "logit":
            return torch.einsum("m,mnk->nk", w, stack)
        logp = torch.log_softmax(stack, dim=2) + torch.log(w.clamp_min(1e-30)).view(-1, 1, 1)
        return torch.logsumexp(logp, dim=0)


# ---------------------------------------------------------------------------------------------- runners
class _Runner:
    """One member on augmented faces: resize the source faces to its size, augment, TTA views, mean logits."""

    def __init__(self, member: Artifact, tta: str, runner: str = "torch", bf16: bool = False,
                 work_dir: Path | None = None, threads: int = 0, device: str = "cpu"):
        self.model, card = checkpoint.load_model(member.path)
        self.pre = Preprocess.from_dict(card["preprocessing"])
        self.tta, self.runner, self.bf16 = tta, runner, bf16
        self.device = torch.device(device)
        self.session = None
        if runner == "onnx":
            self.session = _onnx_session(self.model, self.pre, member, work_dir, threads)
        elif runner == "torch":
            self.model = self.model.to(device=self.device, memory_format=torch.channels_last)

    def views(self, pixels: torch.Tensor) -> torch.Tensor:
        """Augmented float pixels (N, 1, h, w) -> the TTA views stacked view-major (V*N, 1, h, w)."""
        if self.tta == "none":
            return pixels
        if self.tta == "flip":
            return torch.cat([pixels, pixels.flip(-1)])
        v = tta_mod.views(pixels[:, 0].numpy(), self.tta)  # the robot's own crops (cv2 on float pixels)
        return torch.from_numpy(np.ascontiguousarray(v.reshape(-1, *v.shape[2:]))).unsqueeze(1)

    @torch.no_grad()
    def logits(self, source: np.ndarray, params: torch.Tensor, batch_size: int = 256) -> torch.Tensor:
        imgs = torch.from_numpy(np.ascontiguousarray(resize_all(source, self.pre)))
        n_views = tta_mod.N_VIEWS[self.tta]
        out = []
        for i in range(0, len(imgs), batch_size):
            x = trainer.to_input(self.views(augment.apply(imgs[i:i + batch_size], params[i:i + batch_size])), self.pre)
            if self.session is not None:
                y = torch.from_numpy(self.session.run(None, {"input": np.ascontiguousarray(x.numpy())})[0])
            else:
                with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
                    y = self.model(x.to(self.device)).float().cpu()
            out.append(torch.from_numpy(tta_mod.merge(y.numpy(), n_views)))
        return torch.cat(out) if out else torch.zeros((0, 7))


def _onnx_session(model: torch.nn.Module, pre: Preprocess, member: Artifact, work_dir: Path | None, threads: int):
    """fp32 ONNX of ``model`` (exported once into ``work_dir``, named by the member's sha256) under ORT."""
    import onnxruntime as ort

    from ferry.ort import session_options

    work_dir = Path(work_dir or ".")
    work_dir.mkdir(parents=True, exist_ok=True)
    path = work_dir / f"{member.sha256[:16]}.fp32.onnx"
    if not path.is_file():
        example = torch.zeros(2, pre.channels, *pre.size)
        with atomic_path(path) as tmp:
            torch.onnx.export(model.eval(), (example,), str(tmp), input_names=["input"], output_names=["logits"],
                              dynamic_axes={"input": {0: "n"}, "logits": {0: "n"}}, opset_version=17, dynamo=False)
    return ort.InferenceSession(str(path), session_options(threads or 2), providers=["CPUExecutionProvider"])


def parity(signal: TeacherSignal, faces: np.ndarray, runner: str, bf16: bool, aug: augment.AugConfig,
           seed: int = 0, work_dir: Path | None = None, threads: int = 0, device: str = "cpu") -> dict[str, Any]:
    """Each member's logits under ``runner`` (a torch runner on ``device``) against torch fp32 on the CPU on
    ``faces`` (augmented as cached epoch 0): max and mean |Δlogit|, top-1 agreement, and the same for the combined
    signal."""
    params = augment.sample_params(len(faces), aug, augment.epoch_generator(seed + SEED_OFFSET, 0))
    rows, ref_all, got_all = [], [], []
    for m, t in zip(signal.members, signal.tta):
        ref = _Runner(m, t, "torch", False).logits(faces, params)
        got = _Runner(m, t, runner, bf16, work_dir, threads, device).logits(faces, params)
        ref_all.append(ref)
        got_all.append(got)
        rows.append(_diff(ref, got) | {"member": m.name})
    out = {"runner": runner, "bf16": bf16, "device": str(device), "n": int(len(faces)), "members": rows,
           "ensemble": _diff(signal.combine(ref_all), signal.combine(got_all))}
    return out


def _diff(ref: torch.Tensor, got: torch.Tensor) -> dict[str, float]:
    d = (ref - got).abs()
    return {"max_abs": float(d.max()) if d.numel() else 0.0, "mean_abs": float(d.mean()) if d.numel() else 0.0,
            "top1_agreement": float((ref.argmax(1) == got.argmax(1)).float().mean()) if len(ref) else 1.0}


# ---------------------------------------------------------------------------------------------- the cache
def source_hash(source: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(source).tobytes()).hexdigest()


def _params(n: int, aug: augment.AugConfig, seed: int, epoch: int) -> torch.Tensor:
    return augment.sample_params(n, aug, augment.epoch_generator(seed + SEED_OFFSET, epoch))


def _rows_hash(params: torch.Tensor) -> str:
    return hashlib.sha256(params.contiguous().numpy().tobytes()).hexdigest()


def _content_hash(params: torch.Tensor, logits: torch.Tensor) -> str:
    h = hashlib.sha256(params.contiguous().numpy().tobytes())
    h.update(logits.contiguous().numpy().tobytes())
    return h.hexdigest()


class MemberLogits:
    """One member's logits on the cached epochs' augmented source faces: one verified file per epoch."""

    def __init__(self, root: Path, meta: dict[str, Any]):
        self.root, self.meta = Path(root), meta

    @staticmethod
    def describe(member: Artifact, tta: str, src_hash: str, n: int, aug: augment.AugConfig, seed: int,
                 runner: str, bf16: bool, device: str = "cpu") -> dict[str, Any]:
        name = runner + ("-bf16" if bf16 and runner == "torch" else "-fp32")
        if runner == "torch" and torch.device(device).type != "cpu":
            name += "@" + torch.device(device).type  # GPU logits are not bit-equal to the CPU's: their own files
        meta = {"format": FORMAT, "member": member.sha256, "name": member.name, "tta": tta, "source_hash": src_hash,
                "n": n, "aug": aug.to_dict(), "seed": seed, "runner": name}
        return json.loads(json.dumps(meta))

    @classmethod
    def open(cls, cache_dir: Path, meta: dict[str, Any]) -> "MemberLogits":
        key = hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:24]
        root = Path(cache_dir) / "members" / key
        meta_path = root / "meta.json"
        if meta_path.is_file():
            on_disk = json.loads(meta_path.read_text())
            diffs = sorted(k for k in set(on_disk) | set(meta) if on_disk.get(k) != meta.get(k))
            if diffs:
                raise CacheMismatch(f"{root}: logit cache was built for another run ({', '.join(diffs)} differ); "
                                    f"delete it or use another cache_dir")
        else:
            root.mkdir(parents=True, exist_ok=True)
            write_json_atomic(meta_path, meta)
        return cls(root, meta)

    def file(self, epoch: int) -> Path:
        return self.root / f"epoch_{epoch:04d}.safetensors"

    def _shard(self, epoch: int, rank: int, world: int) -> Path:
        return self.root / f"epoch_{epoch:04d}.shard{rank}of{world}.safetensors"

    def read(self, epoch: int, params: torch.Tensor, remove: bool = True) -> torch.Tensor | None:
        """The epoch's logits, or None when the file is missing or fails verification (it is then removed, unless
        ``remove`` is False: a check that must leave the files as it found them)."""
        f = self.file(epoch)
        if not f.is_file():
            return None
        why = ""
        try:
            with safe_open(str(f), framework="pt") as fh:
                meta = fh.metadata() or {}
                logits = fh.get_tensor("logits")
            if meta.get("params_sha256") != _rows_hash(params):
                why = ("its augmentation rows are not this epoch's (built before the rows were bit-reproducible, "
                       "2026-12-22? `python -m pipeline.rekey CACHE_DIR --recipe RECIPE` keeps its logits)")
            elif logits.ndim != 2 or len(logits) != self.meta["n"] or not bool(torch.isfinite(logits).all()):
                why = f"its logits have shape {tuple(logits.shape)} or are not finite"
            elif meta.get("sha256") != _content_hash(params, logits):
                why = "its content hash does not match"
        except Exception as e:  # a truncated or foreign file
            why = f"unreadable ({type(e).__name__}: {e})"
        if why:
            log.warning("kd: cached teacher logits %s rejected (%s)%s", f, why, "; recomputing" if remove else "")
            if remove:
                f.unlink(missing_ok=True)
                record_path_for(f).unlink(missing_ok=True)
            return None
        return logits

    def _write(self, path: Path, params: torch.Tensor, logits: torch.Tensor) -> None:
        with atomic_path(path) as tmp:
            save_file({"logits": logits.contiguous()}, str(tmp),
                      metadata={"params_sha256": _rows_hash(params), "sha256": _content_hash(params, logits)})

    def record(self, epoch: int, member: Artifact, params: torch.Tensor, wall_s: float | None = None) -> None:
        """The epoch file's lineage record (``<file>.artifact.json``): the member that made it, the cache key."""
        Artifact.create(name=f"{member.name}.logits.e{epoch:04d}", stage="teacher_logits", path=self.file(epoch),
                        config={**self.meta, "epoch": epoch}, preprocessing=member.preprocessing, parent=member,
                        metrics={"n": self.meta["n"], "rows_sha256": _rows_hash(params), "wall_s": wall_s}).save()

    def compute(self, epoch: int, run: _Runner, source: np.ndarray, params: torch.Tensor) -> None:
        """Build this epoch's file; under torchrun every rank computes a contiguous shard and rank 0 joins them."""
        rank, world = trainer._rank(), trainer._world()
        n = len(source)
        lo, hi = n * rank // world, n * (rank + 1) // world
        shard = self._shard(epoch, rank, world) if world > 1 else self.file(epoch)
        if world == 1 or not shard.is_file():
            self._write(shard, params[lo:hi], run.logits(source[lo:hi], params[lo:hi]))
        if world > 1:
            torch.distributed.barrier()
            if rank == 0:
                parts = []
                for r in range(world):
                    with safe_open(str(self._shard(epoch, r, world)), framework="pt") as fh:
                        parts.append(fh.get_tensor("logits"))
                self._write(self.file(epoch), params, torch.cat(parts))
                for r in range(world):
                    self._shard(epoch, r, world).unlink(missing_ok=True)
            torch.distributed.barrier()


class LogitCache:
    """The teacher signal per (cached epoch, training face), with the augmentation rows that produced it."""

    def __init__(self, signal: TeacherSignal, members: list[MemberLogits], n: int, aug: augment.AugConfig,
                 seed: int, epochs: int):
        self.signal, self.members, self.n, self.aug, self.seed, self.epochs = signal, members, n, aug, seed, epochs
        self._loaded: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self._rows: dict[int, torch.Tensor] = {}  # augmentation rows per epoch while the cache is checked and built

    def rows(self, epoch: int) -> torch.Tensor:
        """The augmentation rows of ``epoch`` (drawn once per check-and-build, not again for every use)."""
        if epoch not in self._rows:
            self._rows[epoch] = _params(self.n, self.aug, self.seed, epoch)
        return self._rows[epoch]

    @property
    def roots(self) -> list[str]:
        return [str(m.root) for m in self.members]

    def describe(self) -> dict[str, Any]:
        return {"format": FORMAT, "epochs": self.epochs, "n": self.n, "seed": self.seed, "aug": self.aug.to_dict(),
                "teacher": self.signal.describe(), "runner": self.members[0].meta["runner"], "roots": self.roots}

    @classmethod
    def open(cls, signal: TeacherSignal, source: np.ndarray, aug: augment.AugConfig, seed: int, epochs: int,
             cache_dir: Path, runner: str = "torch", bf16: bool = False, device: str = "cpu") -> "LogitCache":
        """The cache for ``signal`` on the source faces as it stands on disk; nothing is computed (``missing``)."""
        if runner not in RUNNERS:
            raise TeacherError(f"cache runner must be one of {list(RUNNERS)}, got {runner!r}")
        if epochs < 1:
            raise TeacherError(f"cache epochs must be >= 1, got {epochs}")
        src_hash = source_hash(source)
        members = [MemberLogits.open(cache_dir, MemberLogits.describe(m, t, src_hash, len(source), aug, seed, runner,
                                                                      bf16, device))
                   for m, t in zip(signal.members, signal.tta)]
        return cls(signal, members, len(source), aug, seed, epochs)

    def missing(self, remove: bool = True) -> list[tuple[int, int]]:
        """The (member, epoch) pairs without a verified file, epoch by epoch; files that fail are removed unless
        ``remove`` is False."""
        pairs = [(i, e) for e in range(self.epochs) for i in range(len(self.members))]
        have = torch.tensor([int(self.members[i].read(e, self.rows(e), remove) is not None) for i, e in pairs])
        if trainer._world() > 1:  # every rank must walk the same list (each epoch ends in a barrier)
            torch.distributed.all_reduce(have, op=torch.distributed.ReduceOp.MIN)
        return [p for p, h in zip(pairs, have.tolist()) if not h]

    @classmethod
    def build(cls, signal: TeacherSignal, source: np.ndarray, aug: augment.AugConfig, seed: int, epochs: int,
              cache_dir: Path, runner: str = "torch", bf16: bool = False, threads: int = 0,
              device: str = "cpu") -> "LogitCache":
        """Open the cache for ``signal`` on the source faces, computing the missing (member, epoch) files."""
        cache = cls.open(signal, source, aug, seed, epochs, cache_dir, runner, bf16, device)
        members = cache.members
        todo = cache.missing()
        rows = cache.rows
        if trainer._rank() == 0:  # verified files from before records were kept get theirs (wall_s unknown)
            for i, e in sorted(set((i, e) for e in range(epochs) for i in range(len(members))) - set(todo)):
                if not record_path_for(members[i].file(e)).is_file():
                    members[i].record(e, signal.members[i], rows(e))
        if todo:
            runs: dict[int, _Runner] = {}
            t0 = time.time()
            for i, e in tqdm(todo, desc="cache teacher logits", unit="member-epoch", disable=trainer._rank() != 0):
                if i not in runs:
                    runs[i] = _Runner(signal.members[i], signal.tta[i], runner, bf16, Path(cache_dir) / "onnx",
                                      threads, device)
                t1 = time.time()
                members[i].compute(e, runs[i], source, rows(e))
                if trainer._rank() == 0:
                    members[i].record(e, signal.members[i], rows(e), time.time() - t1)
            log.info("kd: cached %d member-epoch(s) of teacher logits for %d faces in %.0f s (%s) -> %s", len(todo),
                     len(source), time.time() - t0, members[0].meta["runner"], Path(cache_dir) / "members")
        cache._rows.clear()  # training reads each epoch's rows with its logits (_get)
        return cache

    def _get(self, epoch: int) -> tuple[torch.Tensor, torch.Tensor]:
        e = epoch % self.epochs
        if e not in self._loaded:
            params = _params(self.n, self.aug, self.seed, e)
            logits = [m.read(e, params) for m in self.members]
            if any(x is None for x in logits):
                bad = [str(m.file(e)) for m, x in zip(self.members, logits) if x is None]
                raise CacheMismatch(f"cached teacher logits missing or rejected: {bad}; rerun the same command to "
                                    f"rebuild them")
            self._loaded = {e: (params, self.signal.combine(logits))}  # type: ignore[arg-type]
        return self._loaded[e]

    def params(self, epoch: int) -> torch.Tensor:
        return self._get(epoch)[0]

    def logits(self, epoch: int) -> torch.Tensor:
        return self._get(epoch)[1]

    def loss_fn(self, temperature: float, alpha: float) -> trainer.LossFn:
        def fn(logits: torch.Tensor, y: torch.Tensor, idx: torch.Tensor, epoch: int, _p: torch.Tensor) -> torch.Tensor:
            return kd_loss(logits, self.logits(epoch)[idx], y, temperature, alpha)

        return fn


class Shifted:
    """A LogitCache seen ``offset`` epochs on: the trainer's epoch e reads cached epoch e + offset (cycled over the
    cache's epochs). A pruning recovery step k trains on other augmentations than step k - 1, and a student started
    from a checkpoint that was distilled over cached epochs 0..k-1 reads the epochs it has not seen first."""

    def __init__(self, cache: LogitCache, offset: int):
        self.cache, self.offset = cache, offset

    def params(self, epoch: int) -> torch.Tensor:
        return self.cache.params(epoch + self.offset)

    def loss_fn(self, temperature: float, alpha: float) -> trainer.LossFn:
        base = self.cache.loss_fn(temperature, alpha)
        return lambda logits, y, idx, ep, p: base(logits, y, idx, ep + self.offset, p)


def online_loss_fn(signal: TeacherSignal, source: np.ndarray, temperature: float, alpha: float,
                   bf16: bool = False) -> trainer.LossFn:
    """KD with the teacher run on every batch (the baseline the cache is measured against)."""
    runs = [_Runner(m, t, "torch", bf16) for m, t in zip(signal.members, signal.tta)]

    def fn(logits: torch.Tensor, y: torch.Tensor, idx: torch.Tensor, _epoch: int, p: torch.Tensor) -> torch.Tensor:
        faces = source[idx.numpy()]
        t = signal.combine([r.logits(faces, p) for r in runs])
        return kd_loss(logits, t, y, temperature, alpha)

    return fn

