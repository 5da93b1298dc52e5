from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from ferry import data
from ferry_robot import LABELS
from tests.conftest import write_kaggle_folder


def test_folder_layout_labels_splits_and_keys(kaggle_folder: Path) -> None:
    d = data.load_folder(kaggle_folder, progress=False)
    assert len(d) == 7 * 3 + 7 * 2
    assert d.images.shape == (35, 48, 48) and d.images.dtype == np.uint8
    assert set(d.split("Training").labels.tolist()) == set(range(7))
    assert len(d.split("PublicTest")) == 14
    # canonical order: the folder "neutral" is class 6, "sad" is 4
    k = next(i for i, key in enumerate(d.keys) if "/neutral/" in key)
    assert d.labels[k] == LABELS.index("neutral") == 6
    assert all(key.startswith(("train/", "test/")) for key in d.keys)


def test_same_file_name_in_two_classes_is_kept_twice(tmp_path: Path) -> None:
    root = write_kaggle_folder(tmp_path / "fer")
    src = next((root / "train" / "angry").iterdir())
    shutil.copy(src, root / "train" / "surprise" / src.name)
    d = data.load_folder(root, progress=False)
    hits = [k for k in d.keys if k.endswith("/" + src.name)]
    assert sorted(hits) == [f"train/angry/{src.name}", f"train/surprise/{src.name}"]


def test_split_comes_from_file_name_prefix(tmp_path: Path) -> None:
    root = write_kaggle_folder(tmp_path / "fer")
    f = next((root / "test" / "happy").iterdir())
    f.rename(f.with_name("PrivateTest_77.jpg"))
    d = data.load_folder(root, progress=False)
    i = list(d.keys).index("test/happy/PrivateTest_77.jpg")
    assert data.SPLITS[d.splits[i]] == "PrivateTest"


def test_one_definition_of_the_test_split_for_training_and_evaluation(tmp_path: Path) -> None:
    """PublicTest by file prefix for prepare() and for evaluation alike; a PrivateTest face under test/ is in neither
    (it is --split private); a folder of only PrivateTest faces is refused with the split it holds, not scored as
    zero images."""
    from ferry.splits import DataConfig, pick_test_split, prepare
    from ferry_robot.preprocess import Preprocess
    from profiles.evaluate import EvaluateError, load_test_split

    root = write_kaggle_folder(tmp_path / "fer")
    f = next((root / "test" / "happy").iterdir())
    f.rename(f.with_name("PrivateTest_77.jpg"))
    public = load_test_split(root)
    prep = prepare(DataConfig(source=str(root)), Preprocess())
    assert sorted(public.keys) == sorted(prep.test_keys) and "test/happy/PrivateTest_77.jpg" not in public.keys
    assert list(load_test_split(root, "private").keys) == ["test/happy/PrivateTest_77.jpg"]
    only_private = tmp_path / "private"
    write_kaggle_folder(only_private, per_class={c: 0 for c in LABELS})
    for g in sorted((only_private / "test").rglob("*.jpg")):
        g.rename(g.with_name(g.name.replace("PublicTest_", "PrivateTest_")))
    with pytest.raises(EvaluateError, match=r"no PublicTest faces.*PrivateTest.*pass --split private"):
        load_test_split(only_private)
    with pytest.raises(data.DataError, match="one of"):
        pick_test_split(public, "val")


def test_corrupt_image_is_skipped_and_counted_then_an_error_past_the_limit(tmp_path: Path) -> None:
    root = write_kaggle_folder(tmp_path / "fer")
    (root / "train" / "fear" / "Training_999999.jpg").write_bytes(b"not a jpeg")
    d = data.load_folder(root, progress=False, max_bad_fraction=0.1)
    assert d.skipped == 1 and len(d) == 35
    with pytest.raises(data.DataError, match="unreadable"):
        data.load_folder(root, progress=False, max_bad_fraction=0.0, cache_dir=tmp_path / "other")


def test_unknown_class_folder_is_an_error(kaggle_folder: Path) -> None:
    (kaggle_folder / "train" / "contempt").mkdir()
    with pytest.raises(data.DataError, match="contempt"):
        data.load_folder(kaggle_folder, progress=False)


def _csv(path: Path, rows: list[str], header: str = "emotion,pixels,Usage") -> Path:
    path.write_text("\n".join([header, *rows]) + "\n")
    return path


def test_csv_layout(tmp_path: Path) -> None:
    px = " ".join(str(i % 256) for i in range(48 * 48))
    f = _csv(tmp_path / "fer2013.csv", [f"3,{px},Training", f"6,{px},PublicTest", f"0,{px},PrivateTest"])
    d = data.load(f)
    assert d.labels.tolist() == [3, 6, 0]
    assert [data.SPLITS[s] for s in d.splits] == ["Training", "PublicTest", "PrivateTest"]
    assert d.images[0, 0, :3].tolist() == [0, 1, 2]


@pytest.mark.parametrize(
    "rows,header,match",
    [
        (["3,1 2 3,Training"], "emotion,pixels,Usage", r"row 2, column 'pixels': expected 2304"),
        (["x,{px},Training"], "emotion,pixels,Usage", r"row 2, column 'emotion'"),
        (["9,{px},Training"], "emotion,pixels,Usage", r"row 2, column 'emotion': 9 is outside"),
        (["3,{px},Training", "3,{bad},Training"], "emotion,pixels,Usage", r"row 3, column 'pixels'"),
        (["3,{px},Validation"], "emotion,pixels,Usage", r"row 2, column 'Usage'"),
        (["{px},Training"], "pixels,Usage", r"missing column\(s\) \['emotion'\]"),
        (["3,{px}"], "emotion,pixels", r"no 'Usage' column; header is \['emotion', 'pixels'\]"),
        (["3,{px}"], "emotion,pixels,Usage", r"row 2, column 'Usage': '<missing>'"),
        (["3,{big},Training"], "emotion,pixels,Usage", r"row 2, column 'pixels': not a list of .* integers"),
        (["3,{huge},Training"], "emotion,pixels,Usage", r"not a FER2013 CSV \(field larger than field limit"),
        (["3,{px},Training", "3,{px},Tr\xe4ining"], "emotion,pixels,Usage", r"row 3: byte 0xe4 is not UTF-8"),
    ],
    ids=["short pixels", "emotion text", "emotion 9", "pixels text", "usage unknown", "no emotion column",
         "no usage column", "usage missing", "pixel over 2^64", "field over 131072", "latin-1"],
)
def test_bad_csv_names_row_and_column(tmp_path: Path, rows: list[str], header: str, match: str) -> None:
    px = " ".join(["7"] * 2304)
    bad = " ".join(["7"] * 2303 + ["abc"])
    big = " ".join(["7"] * 2303 + [str(2 ** 70)])
    huge = "7 " * 70_000
    f = tmp_path / "bad.csv"
    f.write_bytes("\n".join([header, *[r.format(px=px, bad=bad, big=big, huge=huge) for r in rows]]).encode("latin-1")
                  + b"\n")
    with pytest.raises(data.DataError, match=match) as e:
        data.load_csv(f)
    assert "\n" not in str(e.value) and str(f) in str(e.value)


@pytest.mark.parametrize("kind", ["fifo", "folder named .csv"])
def test_a_csv_that_is_not_a_regular_file_is_refused_at_once(tmp_path: Path, kind: str) -> None:
    f = tmp_path / "fer2013.csv"
    os.mkfifo(f) if kind == "fifo" else f.mkdir()
    with pytest.raises(data.DataError, match="not a regular file"):
        data.load_csv(f)


def test_cache_hit_and_miss_on_changed_data(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = write_kaggle_folder(tmp_path / "fer")
    cache = tmp_path / "cache"
    first = data.load_folder(root, cache_dir=cache, progress=False)
    assert len(list(cache.glob("fer-*.npz"))) == 1
    calls = []
    real = data._decode
    monkeypatch.setattr(data, "_decode", lambda b, s: calls.append(1) or real(b, s))
    again = data.load_folder(root, cache_dir=cache, progress=False)
    assert calls == [] and again.content_hash == first.content_hash
    np.testing.assert_array_equal(again.images, first.images)
    # same file name and size, different pixels: a miss, decoded afresh
    f = next((root / "train" / "happy").iterdir())
    img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(f), 255 - img)
    changed = data.load_folder(root, cache_dir=cache, progress=False)
    assert calls and changed.content_hash != first.content_hash
    assert len(list(cache.glob("fer-*.npz"))) == 2


def test_stratified_holdout_keeps_class_proportions() -> None:
    labels = np.repeat(np.arange(7), [100, 10, 100, 200, 100, 80, 120])
    m = data.stratified_holdout(labels, 0.1, seed=3)
    assert [int(m[labels == c].sum()) for c in range(7)] == [10, 1, 10, 20, 10, 8, 12]


def test_real_fer2013_counts(fer2013_data: data.FerData) -> None:
    d = fer2013_data
    assert len(d.split("Training")) == 28709 and len(d.split("PublicTest")) == 3589
    assert d.split("PublicTest").class_counts() == {"angry": 467, "disgust": 56, "fear": 496, "happy": 895,
                                                    "sad": 653, "surprise": 415, "neutral": 607}
    assert d.skipped == 0


@pytest.mark.parametrize("kind", ["fifo", "dev-zero-link", "huge"])
def test_special_or_huge_files_in_a_data_folder_are_refused_not_read(tmp_path, kind) -> None:
    """A FIFO or a /dev/zero symlink named *.jpg used to block forever or read 2 GB; both are refused at once."""
    from ferry import synthetic
    from ferry.data import MAX_IMAGE_BYTES, DataError, load_folder

    root = synthetic.generate(tmp_path / "emb", train_per_class=2, test_per_class=1)
    bad = root / "train" / "happy" / "Training_99999.jpg"
    if kind == "fifo":
        os.mkfifo(bad)
    elif kind == "dev-zero-link":
        os.symlink("/dev/zero", bad)
    else:
        with open(bad, "wb") as f:
            f.truncate(MAX_IMAGE_BYTES + 1)  # sparse: no disk used
    with pytest.raises(DataError, match="not a regular file|over the"):
        load_folder(root, progress=False)
