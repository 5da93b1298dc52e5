"""The preprocessing contract: face crop (uint8 grayscale) -> model input tensor.

This module is the single source of truth. Training, calibration, evaluation and the robot all call
:class:`Preprocess`; the release manifest's ``input`` block is :meth:`Preprocess.to_manifest`.

Meaning (as in the manifest): resize the grayscale crop to ``size`` = (h, w) with ``interpolation``, then per
channel ``x = (pixel * scale - mean[c]) / std[c]``; ``color="gray3"`` replicates the gray channel three times.
Layout is NCHW float32.

Python 3.8 compatible: no torch, no 3.9+ syntax at runtime.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any, Dict, Sequence, Tuple

import cv2
import numpy as np

_INTERP = {
    "area": cv2.INTER_AREA,
    "linear": cv2.INTER_LINEAR,
    "cubic": cv2.INTER_CUBIC,
    "nearest": cv2.INTER_NEAREST,
}
_CHANNELS = {"gray": 1, "gray3": 3}


def _real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


class ContractError(ValueError):
    """A preprocessing contract is malformed (names the field and the allowed values)."""


@dataclass(frozen=True)
class Preprocess:
    size: Tuple[int, int] = (48, 48)  # (h, w) of the model input
    color: str = "gray"  # "gray" (1 channel) | "gray3" (gray replicated to 3 channels)
    interpolation: str = "area"  # cv2 resize: "area" | "linear" | "cubic" | "nearest"
    scale: float = 1.0 / 255.0
    mean: Tuple[float, ...] = (0.5,)
    std: Tuple[float, ...] = (0.25,)

    def __post_init__(self) -> None:
        errors = []
        if len(self.size) != 2 or any(int(s) <= 0 for s in self.size):
            errors.append("size must be two positive ints (h, w), got {!r}".format(self.size))
        if self.color not in _CHANNELS:
            errors.append("color must be one of {}, got {!r}".format(sorted(_CHANNELS), self.color))
        if self.interpolation not in _INTERP:
            errors.append("interpolation must be one of {}, got {!r}".format(sorted(_INTERP), self.interpolation))
        c = _CHANNELS.get(self.color, 1)
        for key in ("mean", "std"):
            v = getattr(self, key)
            if len(v) not in (1, c):
                errors.append("{} must have 1 or {} values for color={!r}, got {!r}".format(key, c, self.color, v))
        # finite and plausible: a NaN mean, an infinite std or a scale of 1e-300 gives every face one label
        if not all(_real(v) and math.isfinite(v) and 1e-3 <= v <= 1e3 for v in self.std):
            errors.append("std must be finite numbers in [1e-3, 1e3], got {!r}".format(self.std))
        if not all(_real(v) and math.isfinite(v) and abs(v) <= 1e3 for v in self.mean):
            errors.append("mean must be finite numbers in [-1e3, 1e3], got {!r}".format(self.mean))
        if not (_real(self.scale) and math.isfinite(self.scale) and 1e-6 <= self.scale <= 1e3):
            errors.append("scale must be a finite number in [1e-6, 1e3] (1/255 maps pixels to [0, 1]), got {!r}".format(
                self.scale))
        if errors:
            raise ContractError("; ".join(errors))
        object.__setattr__(self, "size", (int(self.size[0]), int(self.size[1])))
        object.__setattr__(self, "mean", tuple(float(m) for m in self.mean))
        object.__setattr__(self, "std", tuple(float(s) for s in self.std))

    # ------------------------------------------------------------------ properties
    @property
    def channels(self) -> int:
        return _CHANNELS[self.color]

    def _per_channel(self, values: Sequence[float]) -> np.ndarray:
        v = np.asarray(values, dtype=np.float32)
        if v.size == 1:
            v = np.repeat(v, self.channels)
        return v.reshape(1, self.channels, 1, 1)

    @property
    def channel_stats(self) -> Tuple[np.ndarray, np.ndarray]:
        """(mean, std) as float32 (1, C, 1, 1), one value per model input channel: what :meth:`normalize`
        subtracts and divides by after scaling (the training loop applies the same numbers as tensors)."""
        return self._per_channel(self.mean), self._per_channel(self.std)

    # ------------------------------------------------------------------ the contract
    def resize(self, crop: np.ndarray) -> np.ndarray:
        """uint8 grayscale crop (H, W) -> uint8 (h, w) at the model's size."""
        if crop.ndim == 3:
            if crop.shape[2] == 1:
                crop = crop[:, :, 0]
            else:
                crop = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY)
        if crop.dtype != np.uint8:
            raise ContractError("crop must be uint8, got {}".format(crop.dtype))
        h, w = self.size
        if crop.shape == (h, w):
            return crop
        return cv2.resize(crop, (w, h), interpolation=_INTERP[self.interpolation])

    def normalize(self, pixels: np.ndarray) -> np.ndarray:
        """Resized pixels (N, h, w) in [0, 255] (uint8 or float) -> float32 (N, C, h, w)."""
        x = np.asarray(pixels, dtype=np.float32)
        if x.ndim == 2:
            x = x[None]
        x = x[:, None, :, :] * np.float32(self.scale)
        if self.channels == 3:
            x = np.repeat(x, 3, axis=1)
        return (x - self._per_channel(self.mean)) / self._per_channel(self.std)

    def __call__(self, crops: Sequence[np.ndarray]) -> np.ndarray:
        """List of uint8 grayscale crops (any size) -> float32 NCHW batch."""
        if len(crops) == 0:
            h, w = self.size
            return np.zeros((0, self.channels, h, w), np.float32)
        return self.normalize(np.stack([self.resize(c) for c in crops]))

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> Dict[str, Any]:
        return {
            "size": list(self.size),
            "color": self.color,
            "interpolation": self.interpolation,
            "scale": self.scale,
            "mean": list(self.mean),
            "std": list(self.std),
        }

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "Preprocess":
        known = {"size", "color", "interpolation", "scale", "mean", "std"}
        ignored = {"name", "shape", "dtype", "layout"}  # manifest-only keys
        unknown = set(d) - known - ignored
        if unknown:
            raise ContractError("unknown preprocessing keys {}; allowed: {}".format(sorted(unknown), sorted(known)))
        missing = known - set(d)
        if missing:
            raise ContractError("preprocessing is missing keys {}".format(sorted(missing)))
        return cls(
            size=tuple(d["size"]),
            color=d["color"],
            interpolation=d["interpolation"],
            scale=float(d["scale"]),
            mean=tuple(d["mean"]),
            std=tuple(d["std"]),
        )

    def to_manifest(self, input_name: str = "input") -> Dict[str, Any]:
        """The release manifest's ``input`` block (batch dimension is dynamic: -1)."""
        d = self.to_dict()
        d["mean"] = [float(m) for m in self._per_channel(self.mean).ravel()]
        d["std"] = [float(s) for s in self._per_channel(self.std).ravel()]
        return dict(name=input_name, shape=[-1, self.channels, self.size[0], self.size[1]], dtype="float32",
                    layout="NCHW", **d)
