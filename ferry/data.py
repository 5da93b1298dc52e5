"""FER2013 data layer: the Kaggle image-folder layout and the original CSV, decoded once into a cache.

Both layouts become a :class:`FerData`: uint8 images (N, 48, 48), canonical labels (0 angry, 1 disgust, 2 fear,
3 happy, 4 sad, 5 surprise, 6 neutral), the FER2013 split of each image (from the file-name prefix or the CSV's
``Usage``) and a key per image (``<folder>/<class>/<file>`` or ``csv:<row>``; file names alone are not unique).

The decoded arrays are cached as ``.npz`` keyed by the sha256 of the source bytes (every file's class, name and
bytes, or the CSV's bytes), so a later stage pays for reading and hashing, not for decoding 32k JPEGs.
"""

from __future__ import annotations

import csv
import hashlib
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ferry.io import atomic_path
from ferry_robot import LABELS

log = logging.getLogger(__name__)

SPLITS = ("Training", "PublicTest", "PrivateTest")
CACHE_VERSION = 1
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


class DataError(ValueError):
    """The dataset cannot be read as FER2013; the message names the file/row/column and what to fix."""


@dataclass
class FerData:
    images: np.ndarray  # uint8 (N, H, W)
    labels: np.ndarray  # int64 (N,), canonical order
    splits: np.ndarray  # int8 (N,), index into SPLITS
    keys: np.ndarray  # str (N,)
    content_hash: str
    source: str
    skipped: int = 0  # unreadable images skipped while decoding

    def __len__(self) -> int:
        return int(self.labels.size)

    def subset(self, mask_or_idx: np.ndarray) -> "FerData":
        return FerData(self.images[mask_or_idx], self.labels[mask_or_idx], self.splits[mask_or_idx],
                       self.keys[mask_or_idx], self.content_hash, self.source, 0)

    def split(self, *names: str) -> "FerData":
        bad = [n for n in names if n not in SPLITS]
        if bad:
            raise DataError(f"unknown split {bad}; FER2013 splits are {list(SPLITS)}")
        ids = [SPLITS.index(n) for n in names]
        return self.subset(np.isin(self.splits, ids))

    def class_counts(self) -> dict[str, int]:
        return {LABELS[i]: int((self.labels == i).sum()) for i in range(len(LABELS))}


# ---------------------------------------------------------------------------------------------------------- paths
def default_cache_dir() -> Path:
    return Path(os.environ.get("FERRY_CACHE_DIR", Path.home() / ".cache" / "ferry"))


def resolve_data_dir(explicit: str | os.PathLike | None = None) -> Path | None:
    """The dataset the user configured: ``explicit`` (a flag) or ``FER2013_DIR``; None when neither is set."""
    chosen = explicit or os.environ.get("FER2013_DIR")
    if not chosen:
        return None
    p = Path(chosen)
    if not p.exists():
        raise DataError(f"dataset {p} does not exist; point --data or FER2013_DIR at a FER2013 folder or CSV")
    return p


# ---------------------------------------------------------------------------------------------------------- folder
def _split_of(name: str) -> int | None:
    for i, s in enumerate(SPLITS):
        if name.startswith(s + "_"):
            return i
    return None


MAX_IMAGE_BYTES = 16 << 20  # a 48x48 FER2013 face is ~1-2 KB; anything this large is not a face crop


def scan_folder(root: Path, subdirs: tuple[str, ...] = ("train", "test")) -> list[tuple[str, int, int, Path]]:
    """(key, label, split, path) for every image under ``root/<subdir>/<class>/``, sorted by key."""
    root = Path(root)
    entries = []
    found_any = False
    for sub in subdirs:
        d = root / sub
        if not d.is_dir():
            continue
        found_any = True
        for cls_dir in sorted(p for p in d.iterdir() if p.is_dir()):
            if cls_dir.name not in LABELS:
                raise DataError(f"{cls_dir}: unknown class folder {cls_dir.name!r}; expected one of {list(LABELS)}")
            label = LABELS.index(cls_dir.name)
            for f in sorted(cls_dir.iterdir()):
                if f.suffix.lower() not in IMAGE_SUFFIXES:
                    continue
                if not f.is_file():  # a FIFO, device or folder named *.jpg (a symlink to one too) would hang
                    raise DataError(f"{f}: not a regular file; a data folder holds image files only — remove it")
                if f.stat().st_size > MAX_IMAGE_BYTES:
                    raise DataError(f"{f}: {f.stat().st_size} bytes, over the {MAX_IMAGE_BYTES >> 20} MiB an image "
                                    f"may have; a face crop is a few KB — remove or re-encode it")
                split = _split_of(f.name)
                if split is None:  # a folder of faces without FER2013 prefixes: the folder decides
                    split = 0 if sub == "train" else 1
                entries.append((f"{sub}/{cls_dir.name}/{f.name}", label, split, f))
    if not found_any:
        raise DataError(f"{root}: no {'/'.join(subdirs)} folders; expected the Kaggle layout train|test/<class>/*.jpg")
    if not entries:
        raise DataError(f"{root}: no images found under {subdirs}")
    return entries


def _decode(buf: bytes, size: tuple[int, int]) -> np.ndarray | None:
    img = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None:
        return None
    if img.shape != size:
        img = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_AREA)
    return img


def load_folder(root: str | os.PathLike, *, subdirs: tuple[str, ...] = ("train", "test"),
                cache_dir: Path | None = None, max_bad_fraction: float = 0.01, size: tuple[int, int] = (48, 48),
                progress: bool = True) -> FerData:
    """Read a Kaggle-layout FER2013 folder (cached by content hash)."""
    root = Path(root)
    entries = scan_folder(root, subdirs)
    h = hashlib.sha256(f"ferry-folder-v{CACHE_VERSION}:{size}".encode())
    blobs = []
    for key, label, split, path in tqdm(entries, desc="read", unit="img", disable=not progress, leave=False):
        b = path.read_bytes()
        blobs.append(b)
        h.update(f"{key}\0{label}\0{len(b)}\0".encode())
        h.update(b)
    digest = h.hexdigest()
    cached = _cache_get(cache_dir, digest)
    if cached is not None:
        log.info("data: %s: %d images from cache %s", root, len(cached), digest[:12])
        cached.source = str(root)  # same bytes may have been cached from another copy of the data
        return cached
    with ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1))) as pool:
        decoded = list(tqdm(pool.map(lambda b: _decode(b, size), blobs, chunksize=256), total=len(blobs),
                            desc="decode", unit="img", disable=not progress, leave=False))
    ok = [i for i, im in enumerate(decoded) if im is not None]
    bad = [entries[i][0] for i, im in enumerate(decoded) if im is None]
    if bad:
        log.warning("data: skipped %d unreadable image(s), e.g. %s", len(bad), bad[:3])
        if len(bad) > max_bad_fraction * len(entries):
            raise DataError(f"{root}: {len(bad)} of {len(entries)} images are unreadable "
                            f"(> max_bad_fraction={max_bad_fraction}); first: {bad[:5]}")
    data = FerData(
        images=np.stack([decoded[i] for i in ok]) if ok else np.zeros((0, *size), np.uint8),
        labels=np.array([entries[i][1] for i in ok], np.int64),
        splits=np.array([entries[i][2] for i in ok], np.int8),
        keys=np.array([entries[i][0] for i in ok]),
        content_hash=digest,
        source=str(root),
        skipped=len(bad),
    )
    _cache_put(cache_dir, data)
    return data


# ---------------------------------------------------------------------------------------------------------- csv
MAX_CSV_BYTES = 1 << 30


def load_csv(path: str | os.PathLike, *, cache_dir: Path | None = None, size: tuple[int, int] = (48, 48)) -> FerData:
    """Read the original Kaggle ``fer2013.csv`` (``emotion,pixels,Usage``); errors name the row and column."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: not a regular file; give FER2013's fer2013.csv or its image folder")
    if path.stat().st_size > MAX_CSV_BYTES:
        raise DataError(f"{path}: {path.stat().st_size} bytes, more than any FER2013 CSV (fer2013.csv is 301 MB; "
                        f"limit {MAX_CSV_BYTES})")
    raw = path.read_bytes()
    digest = hashlib.sha256(f"ferry-csv-v{CACHE_VERSION}:{size}".encode() + raw).hexdigest()
    cached = _cache_get(cache_dir, digest)
    if cached is not None:
        cached.source = str(path)
        return cached
    n_pix = size[0] * size[1]
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw[:e.start].count(b"\n") + 1
        raise DataError(f"{path}: row {line}: byte {raw[e.start]:#04x} is not UTF-8 (FER2013's CSV is ASCII: "
                        f"digits, spaces, commas and the Usage words); re-save it as UTF-8") from None
    try:
        rows_in = list(csv.reader(text.splitlines()))
    except csv.Error as e:  # e.g. a field over csv.field_size_limit(): a row that is not FER2013's
        raise DataError(f"{path}: not a FER2013 CSV ({e}; a pixels field is 2,304 numbers, < 10 kB)") from None
    reader = iter(rows_in)
    header = next(reader, None)
    if header is None:
        raise DataError(f"{path}: empty CSV; expected header emotion,pixels,Usage")
    header = [c.strip() for c in header]
    missing = [c for c in ("emotion", "pixels") if c not in header]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing}; header is {header}, expected emotion,pixels,Usage")
    if "Usage" not in header:
        raise DataError(f"{path}: no 'Usage' column; header is {header}. ferry takes Training from PublicTest faces "
                        "by it (Training, PublicTest, PrivateTest): use the original fer2013.csv")
    ie, ip = header.index("emotion"), header.index("pixels")
    iu = header.index("Usage")
    images, labels, splits, keys = [], [], [], []
    for row_no, row in enumerate(reader, start=2):  # row 1 is the header
        if not row:
            continue
        try:
            label = int(row[ie])
        except (ValueError, IndexError):
            raise DataError(f"{path}: row {row_no}, column 'emotion': {row[ie] if ie < len(row) else '<missing>'!r} "
                            f"is not an integer 0-6") from None
        if not 0 <= label < len(LABELS):
            raise DataError(f"{path}: row {row_no}, column 'emotion': {label} is outside 0-6")
        try:
            pix = np.array(row[ip].split(), dtype=np.int64)
        except (ValueError, IndexError, OverflowError):
            raise DataError(f"{path}: row {row_no}, column 'pixels': not a list of space-separated integers "
                            "in 0-255") from None
        if pix.size != n_pix or pix.min(initial=0) < 0 or pix.max(initial=0) > 255:
            raise DataError(f"{path}: row {row_no}, column 'pixels': expected {n_pix} integers in 0-255, "
                            f"got {pix.size} values in [{pix.min(initial=0)}, {pix.max(initial=0)}]")
        usage = row[iu].strip() if iu < len(row) else "<missing>"
        if usage not in SPLITS:
            raise DataError(f"{path}: row {row_no}, column 'Usage': {usage!r} is not one of {list(SPLITS)}")
        images.append(pix.astype(np.uint8).reshape(size))
        labels.append(label)
        splits.append(SPLITS.index(usage))
        keys.append(f"csv:{row_no}")
    if not images:
        raise DataError(f"{path}: no data rows")
    data = FerData(np.stack(images), np.array(labels, np.int64), np.array(splits, np.int8), np.array(keys),
                   digest, str(path))
    _cache_put(cache_dir, data)
    return data


def load(source: str | os.PathLike, **kw) -> FerData:
    """Load FER2013 from a Kaggle folder or a CSV file."""
    p = Path(source)
    if p.is_file() and p.suffix.lower() == ".csv":
        return load_csv(p, cache_dir=kw.get("cache_dir"))
    if p.is_dir():
        return load_folder(p, **kw)
    raise DataError(f"{p}: neither a FER2013 folder (train|test/<class>/*.jpg) nor a .csv file")


# ---------------------------------------------------------------------------------------------------------- cache
def _cache_file(cache_dir: Path | None, digest: str) -> Path:
    return Path(cache_dir or default_cache_dir()) / f"fer-{digest[:32]}.npz"


def _cache_get(cache_dir: Path | None, digest: str) -> FerData | None:
    f = _cache_file(cache_dir, digest)
    if not f.exists():
        return None
    try:
        with np.load(f, allow_pickle=False) as z:
            if str(z["content_hash"]) != digest:
                return None
            return FerData(z["images"], z["labels"], z["splits"], z["keys"], digest, str(z["source"]),
                           int(z["skipped"]))
    except (OSError, KeyError, ValueError) as e:
        log.warning("data: ignoring unreadable cache %s (%s)", f, e)
        return None


def _cache_put(cache_dir: Path | None, data: FerData) -> None:
    f = _cache_file(cache_dir, data.content_hash)
    with atomic_path(f) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, images=data.images, labels=data.labels, splits=data.splits, keys=data.keys,
                     content_hash=np.array(data.content_hash), source=np.array(data.source),
                     skipped=np.array(data.skipped))


# ---------------------------------------------------------------------------------------------------------- helpers
def stratified_holdout(labels: np.ndarray, fraction: float, seed: int = 0) -> np.ndarray:
    """Boolean mask selecting ``fraction`` of each class (the validation slice of Training)."""
    rng = np.random.default_rng(seed)
    mask = np.zeros(labels.size, bool)
    for c in np.unique(labels):
        idx = np.flatnonzero(labels == c)
        k = int(round(fraction * idx.size))
        mask[rng.choice(idx, size=k, replace=False)] = True
    return mask
