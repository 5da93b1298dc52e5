"""From a FER2013 source to the arrays a stage trains on: Training minus a stratified validation slice, PublicTest
as the test split, optional drops from the audit, every image resized once by the preprocessing contract."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ferry import audit
from ferry.data import SPLITS, DataError, FerData, load, resolve_data_dir, stratified_holdout
from ferry_robot.preprocess import Preprocess

log = logging.getLogger(__name__)


# The test splits, by the one definition every stage and evaluation uses: FER2013's Usage (the Kaggle file-name
# prefix of a folder, the Usage column of the CSV); a face without a prefix under test/ counts as PublicTest.
TEST_SPLITS = {"public": "PublicTest", "private": "PrivateTest"}


def pick_test_split(data: FerData, name: str = "public") -> FerData:
    """The faces of test split ``name`` ("public" = PublicTest, the default everywhere; "private" = PrivateTest).
    None there is an error that says which splits the source does hold, instead of scoring zero images."""
    if name not in TEST_SPLITS:
        raise DataError(f"test split must be one of {list(TEST_SPLITS)}, got {name!r}")
    out = data.split(TEST_SPLITS[name])
    if len(out) == 0:
        held = {SPLITS[int(i)]: int((data.splits == i).sum()) for i in np.unique(data.splits)}
        other = [k for k, v in TEST_SPLITS.items() if v in held and k != name]
        raise DataError(f"{data.source}: no {TEST_SPLITS[name]} faces (files {TEST_SPLITS[name]}_*.jpg under test/, "
                        f"or CSV rows with that Usage); it holds {held or 'none'}"
                        + (f": pass --split {other[0]}" if other else ""))
    return out


def draw_faces(images: np.ndarray, n: int, seed: int = 0, exclude: np.ndarray | None = None) -> np.ndarray:
    """``n`` of ``images`` drawn without replacement by ``seed``, in their original order (``exclude``: indices to
    skip): the parity, calibration and agreement faces of export and quantize, from a split or a prepared slice."""
    idx = np.random.default_rng(seed).permutation(len(images))
    if exclude is not None:
        idx = idx[~np.isin(idx, exclude)]
    return images[np.sort(idx[:n])]


@dataclass(frozen=True)
class DataConfig:
    source: str = ""  # FER2013 folder or CSV; "" = $FER2013_DIR, else the embedded default
    val_fraction: float = 0.1  # stratified slice of Training used for model selection
    drop_leaked: bool = True  # drop Training images whose pixels occur in PublicTest/PrivateTest
    drop_blank: bool = True  # drop near-constant Training images
    drop_conflicts: bool = False  # drop Training images in duplicate groups with conflicting labels
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.val_fraction < 0.5:
            raise ValueError(f"DataConfig: val_fraction must be in [0, 0.5), got {self.val_fraction}")


@dataclass
class Prepared:
    train_x: np.ndarray
    train_y: np.ndarray
    val_x: np.ndarray
    val_y: np.ndarray
    test_x: np.ndarray
    test_y: np.ndarray
    test_keys: np.ndarray
    content_hash: str
    source: str
    embedded: bool
    dropped: dict[str, int]


def resolve_source(cfg: DataConfig) -> tuple[Path, bool]:
    """(dataset path, is_embedded_default). Says loudly when it falls back to the embedded default."""
    p = resolve_data_dir(cfg.source or None)
    if p is not None:
        return p, False
    from ferry import synthetic

    return synthetic.ensure_default(), True


def resize_all(images: np.ndarray, pre: Preprocess) -> np.ndarray:
    if images.shape[1:] == tuple(pre.size):
        return images
    return np.stack([pre.resize(im) for im in images]) if len(images) else np.zeros((0, *pre.size), np.uint8)


def prepare_source(cfg: DataConfig) -> Prepared:
    """The splits at the source's own resolution (FER2013: 48 x 48), unresized: the faces a teacher-logit cache is
    keyed on; each model resizes them itself (``resized``)."""
    src, embedded = resolve_source(cfg)
    data = load(src)
    return prepare(cfg, Preprocess(size=tuple(data.images.shape[1:3])), data, embedded=embedded)


def resized(p: Prepared, pre: Preprocess) -> Prepared:
    """``p`` with every split resized by the contract ``pre`` (the same images in the same order)."""
    return replace(p, train_x=resize_all(p.train_x, pre), val_x=resize_all(p.val_x, pre),
                   test_x=resize_all(p.test_x, pre))


def prepare(cfg: DataConfig, pre: Preprocess, data: FerData | None = None, embedded: bool = False) -> Prepared:
    if data is None:
        src, embedded = resolve_source(cfg)
        data = load(src)
    train_mask = data.splits == SPLITS.index("Training")
    drop = np.zeros(len(data), bool)
    dropped = {}
    groups = audit.pixel_groups(data) if (cfg.drop_leaked or cfg.drop_conflicts) else []
    if cfg.drop_leaked:
        idx = audit.leaked_training(data, groups)
        drop[idx] = True
        dropped["leaked"] = int(idx.size)
    if cfg.drop_blank:
        idx = audit.blank_images(data)
        idx = idx[train_mask[idx]]
        drop[idx] = True
        dropped["blank"] = int(idx.size)
    if cfg.drop_conflicts:
        idx = audit.conflicting(data, groups)
        idx = idx[train_mask[idx]]
        drop[idx] = True
        dropped["conflicts"] = int(idx.size)
    train = data.subset(train_mask & ~drop)
    test = pick_test_split(data, "public")
    val_mask = stratified_holdout(train.labels, cfg.val_fraction, cfg.seed)
    log.info("data: %s: train %d, val %d, test %d; dropped %s", data.source, int((~val_mask).sum()),
             int(val_mask.sum()), len(test), dropped)
    return Prepared(
        train_x=resize_all(train.images[~val_mask], pre), train_y=train.labels[~val_mask],
        val_x=resize_all(train.images[val_mask], pre), val_y=train.labels[val_mask],
        test_x=resize_all(test.images, pre), test_y=test.labels, test_keys=test.keys,
        content_hash=data.content_hash, source=data.source, embedded=embedded, dropped=dropped,
    )
