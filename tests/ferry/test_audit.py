from __future__ import annotations

import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from ferry import audit, data
from tests.conftest import write_kaggle_folder


def _planted(tmp_path: Path) -> Path:
    root = write_kaggle_folder(tmp_path / "fer", seed=1)
    a = sorted((root / "train" / "happy").iterdir())
    # a byte-identical duplicate inside Training, same label
    shutil.copy(a[0], root / "train" / "happy" / "Training_500001.jpg")
    # a label conflict: the same image filed as sad too
    shutil.copy(a[1], root / "train" / "sad" / "Training_500002.jpg")
    # leakage: a Training image that is also in PublicTest
    shutil.copy(a[2], root / "test" / "happy" / "PublicTest_500003.jpg")
    # two blank images (one all black, one uniform gray with slight noise)
    cv2.imwrite(str(root / "train" / "angry" / "Training_500004.jpg"), np.zeros((48, 48), np.uint8))
    cv2.imwrite(str(root / "train" / "fear" / "Training_500005.png"), np.full((48, 48), 128, np.uint8))
    return root


def test_audit_finds_planted_duplicates_conflicts_leakage_and_blanks(tmp_path: Path) -> None:
    root = _planted(tmp_path)
    d = data.load_folder(root, progress=False)
    r = audit.audit(d, root)
    pd = r["pixel_duplicates"]
    assert pd["groups"] == 3 and pd["files"] == 6 and pd["redundant_copies"] == 3
    assert pd["conflicting_label_groups"] == 1 and pd["cross_split_groups"] == 1
    assert pd["leaked_training_images"] == 1
    assert r["blank_images"]["count"] == 2
    assert r["byte_duplicates"]["groups"] == 3 and r["byte_duplicates"]["same_as_pixel_groups"]
    conflict = next(g for g in r["groups"] if g["conflict"])
    assert sorted(conflict["labels"]) == ["happy", "sad"]
    md = audit.to_markdown(r)
    assert "| groups with conflicting labels | 1 |" in md


def test_training_drops(tmp_path: Path) -> None:
    from ferry.splits import DataConfig, prepare
    from ferry_robot.preprocess import Preprocess

    root = _planted(tmp_path)
    full = prepare(DataConfig(source=str(root), val_fraction=0.0, drop_leaked=False, drop_blank=False),
                   Preprocess())
    dropped = prepare(DataConfig(source=str(root), val_fraction=0.0, drop_conflicts=True), Preprocess())
    assert dropped.dropped == {"leaked": 1, "blank": 2, "conflicts": 2}
    assert len(full.train_y) - len(dropped.train_y) == 5


def _expected_from_duplicates_txt(path: Path) -> dict[str, int]:
    groups = [line.rstrip("\n") for line in path.read_text().splitlines() if not line.startswith("#")]
    files = sum(len(g[2:].split("\t")) for g in groups)
    cross = sum(1 for g in groups if len({m.split("/")[0] for m in g[2:].split("\t")}) > 1)
    return {"groups": len(groups), "files": files, "conflicting_label_groups": sum(g.startswith("*") for g in groups),
            "cross_split_groups": cross}


@pytest.mark.slow
def test_audit_reproduces_counts_txt_on_real_fer2013(fer2013_dir: Path, fer2013_data: data.FerData) -> None:
    r = audit.audit(fer2013_data, fer2013_dir)
    exp = _expected_from_duplicates_txt(fer2013_dir / "DUPLICATES.txt")
    pd = r["pixel_duplicates"]
    assert {k: pd[k] for k in exp} == exp
    assert r["byte_duplicates"]["same_as_pixel_groups"]  # byte-identical == pixel-identical here
    counts = (fer2013_dir / "COUNTS.txt").read_text()
    blanks = re.search(r"(\d+) near-constant images .*?: (.*)", counts)
    listed = {p.strip() for p in blanks.group(2).split(",")}
    assert {k for k in r["blank_images"]["keys"]} == listed and int(blanks.group(1)) == len(listed)
    per_class = r["per_class"]
    for line in counts.splitlines():
        m = re.match(r"(angry|disgust|fear|happy|neutral|sad|surprise)\s+(\d+)\s+(\d+)", line)
        if m:
            assert per_class["Training"][m.group(1)] == int(m.group(2))
            assert per_class["PublicTest"][m.group(1)] == int(m.group(3))
