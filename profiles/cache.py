"""Members' softmax probabilities on disk (``ProbCache``), so an ensemble search re-scores its members without
running them again, and ``log_softmax``."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from models.predict import Predictor, predict

log = logging.getLogger(__name__)


def log_softmax(x: np.ndarray) -> np.ndarray:
    z = x - x.max(axis=1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=1, keepdims=True))


class ProbCache:
    """Members' softmax probabilities on disk, one ``.npy`` per (model file, preprocessing, TTA mode, images): an
    ensemble search re-scores its members without running them again. ``root=None`` disables it."""

    FORMAT = "ferry.probs/1"

    def __init__(self, root: str | Path | None):
        self.root = Path(root) if root is not None else None
        self._images: dict[int, tuple[object, str]] = {}  # id -> (the array, its hash): held so no id is reused

    def _images_key(self, crops: Sequence[np.ndarray] | np.ndarray) -> str:
        import hashlib

        if id(crops) not in self._images:  # one hash per array per run (the same faces are asked for per member)
            h = hashlib.sha256()
            for c in crops if not isinstance(crops, np.ndarray) else (crops,):
                a = np.ascontiguousarray(c)
                h.update(f"{a.shape}{a.dtype}".encode())
                h.update(a.tobytes())
            self._images[id(crops)] = (crops, h.hexdigest())
        return self._images[id(crops)][1]

    def path(self, pred: Predictor, crops: Sequence[np.ndarray] | np.ndarray, tta: str) -> Path | None:
        if self.root is None:
            return None
        model = getattr(pred, "sha256", None)  # a predictor without a model file is not cached
        if model is None:
            return None
        import hashlib

        meta = {"format": self.FORMAT, "model": model, "preprocessing": pred.preprocess.to_dict(), "tta": tta,
                "output_kind": getattr(pred, "output_kind", "logits"), "images": self._images_key(crops)}
        return self.root / (hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:32] + ".npy")

    def probs(self, pred: Predictor, crops: Sequence[np.ndarray] | np.ndarray, tta: str,
              desc: str | None = None) -> np.ndarray:
        """``pred``'s (N, K) probabilities under ``tta``: from disk when cached, else computed and stored."""
        import hashlib

        where = self.path(pred, crops, tta)
        if where is not None and (where.exists() or where.is_symlink()):
            got = self._read(where, (len(crops), len(pred.labels)))
            if got is not None:
                return got
            log.warning("evaluate: ignoring a damaged or altered probability cache entry %s (recomputed)", where)
        s = predict(pred, crops, tta, desc=desc)
        out = (np.exp(log_softmax(s)) if getattr(pred, "output_kind", "logits") == "logits" else s).astype(np.float32)
        if where is not None:
            import io

            from ferry.io import write_bytes_atomic

            buf = io.BytesIO()
            np.save(buf, out)
            data = buf.getvalue()
            write_bytes_atomic(where, data)  # the entry first, then its hash: an entry without one is not trusted
            write_bytes_atomic(where.with_suffix(".sha256"), hashlib.sha256(data).hexdigest().encode())
        return out

    @staticmethod
    def _read(where: Path, shape: tuple[int, int]) -> np.ndarray | None:
        """The cached probabilities when the entry is a regular file of the expected size whose content hash matches
        the one written beside it, and they are finite probabilities; else None."""
        import hashlib
        import io

        try:
            if where.is_symlink() or not where.is_file() or where.stat().st_size > 64 + 4 * shape[0] * shape[1] * 2:
                return None
            data = where.read_bytes()
            if where.with_suffix(".sha256").read_text().strip() != hashlib.sha256(data).hexdigest():
                return None
            got = np.load(io.BytesIO(data), allow_pickle=False)
        except (OSError, ValueError, UnicodeDecodeError):
            return None
        if got.shape != shape or got.dtype != np.float32 or not np.isfinite(got).all() or (got < 0).any() or \
                not np.allclose(got.sum(1), 1.0, atol=1e-3):
            return None
        return got
