"""Batch augmentation with explicit per-sample parameters (so teacher logits can be cached per augmentation).

The parameters of sample i in epoch e are a row of :func:`sample_params` drawn from a generator seeded by
(seed, e); :func:`apply` is a pure function of (uint8 images, parameters). The same row therefore reproduces the
same augmented face for the teacher (when its logits are cached) and for the student (when they are used).

The paper's recipe: rotation, shift, zoom, horizontal flip, brightness/contrast, random erasing.

The rows are bit-reproducible on every host: besides the generator they use only IEEE basic operations (+, -, x, /,
and a correctly rounded square root), so a teacher-logit cache built on one CPU verifies on another. ``torch.exp``
and ``torch.sqrt`` on CPU tensors are MKL VML calls whose bits depend on the CPU's code path (on the AVX-512 Xeon
they misround ~1 % and ~0.6 % of float32 values, ``MKL_CBWR=COMPATIBLE`` or ``AVX2`` round others, and the committed
cache, built on an AVX2 EPYC, did not verify there), so the rows use
:func:`exp_exact` and :func:`sqrt_exact`; :data:`HOST_MATH` draws the rows as they were before 2026-12-22 (with the
host's MKL), which only ``optimize.rekey`` needs.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

# columns of a parameter row
ANGLE, TX, TY, SCALE, FLIP, BRIGHT, CONTRAST, EX, EY, EW, EH, EFILL = range(12)
N_PARAMS = 12
# With context_p > 0 a row has CONTEXT_COLS more (after the 12 above, so the rest of the stream is unchanged): the
# flag, a 3 x 3 grid of the background's smooth light (0..1) and one flat block (x, y, w, h in face sides, grey).
CTX, CTX_GRID, CTX_BLOCK = N_PARAMS, N_PARAMS + 1, N_PARAMS + 10
CONTEXT_COLS = 15


@dataclass(frozen=True)
class AugConfig:
    rotation: float = 10.0  # degrees, uniform in ±rotation
    shift: float = 0.1  # fraction of the side, uniform in ±shift
    zoom: float = 0.1  # scale uniform in [1 - zoom, 1 + zoom]
    flip: bool = True  # horizontal flip with p = 0.5
    brightness: float = 0.2  # additive, fraction of 255, uniform in ±brightness
    contrast: float = 0.2  # multiplicative around the image mean, uniform in [1 - c, 1 + c]
    erase_p: float = 0.25  # probability of random erasing
    erase_area: tuple[float, float] = (0.02, 0.12)  # erased fraction of the area
    enabled: bool = True
    # Crop training (issue 20): crop > 0 takes each face as a random crop of crop x the side (anywhere inside the
    # face), resized back to the model's size, in place of the shift and zoom above: the training twin of ten-crop
    # testing (ferry_robot.tta.TENCROP_FRACTION = 0.9). Khaireddin & Chen train on 40 of 48 px (0.833).
    crop: float = 0.0
    # The robot's framing (issue 19): with probability framing_p a face's scale and shift are one YuNet box-to-crop
    # sample from ``framing`` (a JSON written by benchmarks/bench_framing.py: ``samples_k_dx_dy``) as SCALE = 1/k,
    # TX = -dx, TY = -dy, jittered by ±framing_jitter; otherwise they are uniform as above. framing_sha256 pins the
    # file's content (filled in when empty, refused when it differs), so a cache keyed on this config changes with it.
    framing: str = ""
    framing_p: float = 0.0
    framing_jitter: float = 0.02
    framing_sha256: str = ""
    # Frame context (issue 19): with probability context_p, what a view shows outside the face (zoomed out or
    # shifted, e.g. by the framing above) is a camera-frame-like background — the smooth light, gradient and flat
    # blocks of ``ferry_robot.compose.background`` at a face's scale, where the runtime's crop of a composed frame
    # shows them — instead of the face's replicated border pixels.
    context_p: float = 0.0

    def __post_init__(self) -> None:
        errs = []
        for k in ("rotation", "shift", "zoom", "brightness", "contrast"):
            if getattr(self, k) < 0:
                errs.append(f"{k} must be >= 0, got {getattr(self, k)}")
        if not 0 <= self.erase_p <= 1:
            errs.append(f"erase_p must be in [0, 1], got {self.erase_p}")
        lo, hi = self.erase_area
        if not 0 < lo <= hi < 1:
            errs.append(f"erase_area must satisfy 0 < lo <= hi < 1, got {self.erase_area}")
        if self.zoom >= 1:
            errs.append(f"zoom must be < 1, got {self.zoom}")
        if not (math.isfinite(self.crop) and (self.crop == 0 or 0.5 <= self.crop < 1)):
            errs.append(f"crop must be 0 (off) or a fraction of the side in [0.5, 1), got {self.crop}")
        if not (math.isfinite(self.framing_p) and 0 <= self.framing_p <= 1):
            errs.append(f"framing_p must be in [0, 1], got {self.framing_p}")
        if not (math.isfinite(self.framing_jitter) and 0 <= self.framing_jitter <= 0.2):
            errs.append(f"framing_jitter must be in [0, 0.2], got {self.framing_jitter}")
        if not (math.isfinite(self.context_p) and 0 <= self.context_p <= 1):
            errs.append(f"context_p must be in [0, 1], got {self.context_p}")
        if self.framing_p > 0 and not self.framing:
            errs.append("framing_p > 0 needs framing = a JSON from benchmarks/bench_framing.py")
        if errs:
            raise ValueError("AugConfig: " + "; ".join(errs))
        object.__setattr__(self, "erase_area", tuple(float(v) for v in self.erase_area))
        if self.framing:
            digest = framing_samples(self.framing)[1]
            if self.framing_sha256 and self.framing_sha256 != digest:
                raise ValueError(f"AugConfig: {self.framing} has sha256 {digest[:12]}…, the config pins "
                                 f"{self.framing_sha256[:12]}… (another framing measurement; drop framing_sha256 "
                                 "to take this one)")
            object.__setattr__(self, "framing_sha256", digest)

    def to_dict(self) -> dict:
        return without_unused(asdict(self))


def without_unused(d: dict) -> dict:
    """An AugConfig's dict without the augmentations it leaves off (crop training, frame context, framing), so that
    records, cache keys and resume fingerprints from before those fields existed stay as they were."""
    d = dict(d)
    for k in ("crop", "context_p"):
        if k in d and not d[k]:
            d.pop(k)
    if not d.get("framing"):
        for k in ("framing", "framing_p", "framing_jitter", "framing_sha256"):
            d.pop(k, None)
    return d


@functools.lru_cache(maxsize=8)
def _parse_framing(raw: bytes, path: str) -> torch.Tensor:
    try:
        rows = json.loads(raw)["samples_k_dx_dy"]
        a = torch.tensor(rows, dtype=torch.float64)
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"AugConfig: framing file {path} has no usable samples_k_dx_dy ({e}); write it with "
                         "benchmarks/bench_framing.py") from None
    if a.ndim != 2 or a.shape[1] != 3 or len(a) < 20:
        raise ValueError(f"AugConfig: framing file {path}: samples_k_dx_dy must be >= 20 rows of [k, dx, dy], "
                         f"got shape {tuple(a.shape)}")
    k, dx, dy = a[:, 0], a[:, 1], a[:, 2]
    if not (torch.isfinite(a).all() and (k > 0.3).all() and (k < 3).all() and (dx.abs() < 0.5).all()
            and (dy.abs() < 0.5).all()):
        raise ValueError(f"AugConfig: framing file {path}: samples must be finite with 0.3 < k < 3 and "
                         "|dx|, |dy| < 0.5")
    return torch.stack([1.0 / k, -dx, -dy], 1).float()


def framing_samples(path: str) -> tuple[torch.Tensor, str]:
    """(n, 3) rows of (SCALE, TX, TY) equivalent to the robot's measured framing, and the file's sha256 (the file
    is read on every call, so what is drawn is always what the hash says)."""
    if not os.path.isfile(path):
        raise ValueError(f"AugConfig: framing file {path!r} is not a regular file; write it with "
                         "benchmarks/bench_framing.py --out PATH")
    size = os.stat(path).st_size
    if size > 16 << 20:
        raise ValueError(f"AugConfig: framing file {path} is {size} bytes; a framing measurement is far smaller")
    with open(path, "rb") as f:
        raw = f.read()
    return _parse_framing(raw, path), hashlib.sha256(raw).hexdigest()


# exp by Cody-Waite reduction and a Taylor polynomial in float64 (fdlibm's split of ln 2; |r| <= ln2 / 2 so the
# degree-13 remainder is < 1e-17): only multiplications, additions and an exact power-of-two scaling, so every
# host computes the same bits (equal to float32-rounded math.exp on all of 1,000,000 values in the rows' range).
_LN2_HI, _LN2_LO, _INV_LN2 = 6.93147180369123816490e-01, 1.90821492927058770002e-10, 1.44269504088896338700e+00
_TAYLOR = tuple(1.0 / math.factorial(k) for k in range(14))


def exp_exact(x: torch.Tensor) -> torch.Tensor:
    """exp of a float32 tensor, the same bits on every CPU (see the module's note); |x| must be <= 80."""
    d = x.detach().to("cpu", torch.float64)
    if d.numel() and not bool((d.abs() <= 80).all()):
        raise ValueError("exp_exact: arguments must be finite with |x| <= 80 (float32's range)")
    k = torch.round(d * _INV_LN2)
    r = (d - k * _LN2_HI) - k * _LN2_LO
    poly = torch.full_like(r, _TAYLOR[-1])
    for c in reversed(_TAYLOR[:-1]):
        poly = poly * r + c
    two_k = ((k.to(torch.int64) + 1023) << 52).view(torch.float64)  # 2**k, built from its bits
    return (poly * two_k).to(torch.float32).to(x.device)


def sqrt_exact(x: torch.Tensor) -> torch.Tensor:
    """The correctly rounded square root of a float32 tensor, on every CPU: numpy's float64 sqrt is the IEEE
    instruction, and float64 -> float32 rounding of it is exact rounding for float32 inputs (53 >= 2 x 24 + 2)."""
    return torch.from_numpy(np.sqrt(x.detach().to("cpu", torch.float64).numpy())).to(torch.float32).to(x.device)


@dataclass(frozen=True)
class RowMath:
    """The two non-basic operations of a parameter row (the erase box's aspect and sides)."""
    exp: Callable[[torch.Tensor], torch.Tensor]
    sqrt: Callable[[torch.Tensor], torch.Tensor]


EXACT_MATH = RowMath(exp_exact, sqrt_exact)
HOST_MATH = RowMath(torch.exp, torch.sqrt)  # the rows before 2026-12-22: this host's MKL VML, host-dependent bits


def epoch_generator(seed: int, epoch: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed) * 1_000_003 + int(epoch))


def sample_params(n: int, cfg: AugConfig, gen: torch.Generator, math_: RowMath = EXACT_MATH) -> torch.Tensor:
    """(n, N_PARAMS) float32 parameter rows (the same bits on every host); identity rows when augmentation is
    disabled. ``math_`` is for ``optimize.rekey`` alone (the host-dependent rows of old caches)."""
    u = torch.rand(n, N_PARAMS, generator=gen)
    p = torch.zeros(n, N_PARAMS)
    p[:, SCALE] = 1.0
    p[:, CONTRAST] = 1.0
    if not cfg.enabled:
        return p
    p[:, ANGLE] = (u[:, ANGLE] * 2 - 1) * cfg.rotation
    p[:, TX] = (u[:, TX] * 2 - 1) * cfg.shift
    p[:, TY] = (u[:, TY] * 2 - 1) * cfg.shift
    p[:, SCALE] = 1 + (u[:, SCALE] * 2 - 1) * cfg.zoom
    if cfg.crop:  # a crop of side c centred within +-(1 - c) / 2 of the face's centre, from the same uniforms
        p[:, TX] = (u[:, TX] * 2 - 1) * (1 - cfg.crop) / 2
        p[:, TY] = (u[:, TY] * 2 - 1) * (1 - cfg.crop) / 2
        p[:, SCALE] = 1.0 / cfg.crop
    p[:, FLIP] = (u[:, FLIP] < 0.5).float() if cfg.flip else 0.0
    p[:, BRIGHT] = (u[:, BRIGHT] * 2 - 1) * cfg.brightness * 255.0
    p[:, CONTRAST] = 1 + (u[:, CONTRAST] * 2 - 1) * cfg.contrast
    erase = u[:, EFILL] < cfg.erase_p
    area = cfg.erase_area[0] + torch.rand(n, generator=gen) * (cfg.erase_area[1] - cfg.erase_area[0])
    aspect = math_.exp((torch.rand(n, generator=gen) * 2 - 1) * math.log(2.0))
    ew = math_.sqrt(area * aspect).clamp(max=0.9)
    eh = math_.sqrt(area / aspect).clamp(max=0.9)
    p[:, EW] = torch.where(erase, ew, torch.zeros_like(ew))
    p[:, EH] = torch.where(erase, eh, torch.zeros_like(eh))
    p[:, EX] = u[:, EX] * (1 - p[:, EW])
    p[:, EY] = u[:, EY] * (1 - p[:, EH])
    p[:, EFILL] = torch.rand(n, generator=gen) * 255.0
    if cfg.framing_p > 0:  # drawn after every other column, so the rest of the stream is unchanged
        samples = framing_samples(cfg.framing)[0]
        use = torch.rand(n, generator=gen) < cfg.framing_p
        pick = samples[torch.randint(len(samples), (n,), generator=gen)]
        pick = pick + (torch.rand(n, 3, generator=gen) * 2 - 1) * cfg.framing_jitter
        for j, col in enumerate((SCALE, TX, TY)):
            p[:, col] = torch.where(use, pick[:, j], p[:, col])
    if cfg.context_p > 0:  # drawn last, as the framing is
        ctx = torch.rand(n, CONTEXT_COLS, generator=gen)
        ctx[:, 0] = (ctx[:, 0] < cfg.context_p).float()
        side = 0.5 + ctx[:, 12:14]  # the block: 0.5 to 1.5 face sides, its corner anywhere around the face
        ctx[:, 10:12] = ctx[:, 10:12] * 3 - 1.5 - side / 2
        ctx[:, 12:14] = side
        ctx[:, 14] = 30 + ctx[:, 14] * 190
        p = torch.cat([p, ctx], 1)
    return p


def context(params: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(N, 1, h, w) frame-like backgrounds in [0, 255] from the context columns of ``params``, in the sampling grid's
    coordinates (the face spans [-1, 1]; the background reaches 2 face sides around it): smooth light over 3 x 3
    points (``ferry_robot.compose.background``'s 6 x 8 over a 640 x 480 frame whose faces are 100-150 px) and one
    flat block."""
    n = params.shape[0]
    grid = params[:, CTX_GRID:CTX_GRID + 9].reshape(n, 1, 3, 3) * 120 + 60
    bg = F.interpolate(grid, size=(3 * h, 3 * w), mode="bicubic", align_corners=False)  # 3 face sides across
    ys = torch.linspace(-1.5, 1.5, 3 * h, dtype=bg.dtype, device=bg.device)
    xs = torch.linspace(-1.5, 1.5, 3 * w, dtype=bg.dtype, device=bg.device)
    bx, by, bw, bh, grey = (params[:, CTX_BLOCK + i].view(n, 1) for i in range(5))
    inside = (((ys.view(1, -1) >= by) & (ys.view(1, -1) < by + bh)).unsqueeze(2)
              & ((xs.view(1, -1) >= bx) & (xs.view(1, -1) < bx + bw)).unsqueeze(1)).unsqueeze(1)
    return torch.where(inside, grey.view(n, 1, 1, 1), bg).clamp_(0, 255)


def pixel_centres(k: int, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> torch.Tensor:
    """The k pixel centres of a side in [0, 1] coordinates, where the erase box's thresholds are compared."""
    return (torch.arange(k, dtype=dtype, device=device) + 0.5) / k


def erase_spans(params: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The erase box of each row as (N, h) rows and (N, w) columns of pixel centres inside it (the box is their
    outer product; empty when the row erases nothing)."""
    p = params
    ys, xs = pixel_centres(h, p.dtype, p.device), pixel_centres(w, p.dtype, p.device)
    iny = (ys.view(1, h) >= p[:, EY:EY + 1]) & (ys.view(1, h) < p[:, EY:EY + 1] + p[:, EH:EH + 1])
    inx = (xs.view(1, w) >= p[:, EX:EX + 1]) & (xs.view(1, w) < p[:, EX:EX + 1] + p[:, EW:EW + 1])
    return iny, inx


def apply(images: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
    """uint8 (N, H, W) and (N, N_PARAMS) -> float32 (N, 1, H, W) pixels in [0, 255] (before normalisation), on the
    images' device (the trainer's GPU, or the CPU)."""
    x = images.float().unsqueeze(1)
    n, _, h, w = x.shape
    p = params.to(x.dtype)
    identity = bool(torch.all(p[:, ANGLE] == 0) and torch.all(p[:, SCALE] == 1) and torch.all(p[:, TX] == 0)
                    and torch.all(p[:, TY] == 0) and torch.all(p[:, FLIP] == 0))
    if not identity:
        a = torch.deg2rad(p[:, ANGLE])
        s = p[:, SCALE]
        flip = 1 - 2 * p[:, FLIP]
        cos, sin = torch.cos(a) / s, torch.sin(a) / s
        theta = torch.stack([torch.stack([cos * flip, -sin, -2 * p[:, TX]], 1),
                             torch.stack([sin * flip, cos, -2 * p[:, TY]], 1)], 1)
        grid = F.affine_grid(theta, (n, 1, h, w), align_corners=False)
        face = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
        if p.shape[1] > N_PARAMS and torch.any(p[:, CTX] > 0):  # frame context outside the face
            on = p[:, CTX].view(n, 1, 1, 1) > 0
            covered = F.grid_sample(torch.ones_like(x), grid, mode="bilinear", padding_mode="zeros",
                                    align_corners=False)
            bg = F.grid_sample(context(p, h, w), grid / 1.5, mode="bilinear", padding_mode="border",
                               align_corners=False)
            face = torch.where(on, face * covered + bg * (1 - covered), face)
        x = face
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * p[:, CONTRAST].view(n, 1, 1, 1) + mean + p[:, BRIGHT].view(n, 1, 1, 1)
    if torch.any(p[:, EW] > 0):
        iny, inx = erase_spans(p, h, w)
        box = (iny.unsqueeze(2) & inx.unsqueeze(1)).unsqueeze(1)
        x = torch.where(box, p[:, EFILL].view(n, 1, 1, 1), x)
    return x.clamp_(0, 255)
