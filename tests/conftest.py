from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from ferry_robot import LABELS

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every test gets its own data cache; FER2013_DIR stays as the environment set it."""
    monkeypatch.setenv("FERRY_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))


@pytest.fixture(scope="session")
def fer2013_dir() -> Path:
    d = os.environ.get("FER2013_DIR")
    if not d or not Path(d).is_dir():
        pytest.skip("real FER2013 not available: set FER2013_DIR (CI: ../shared/data/fer2013)")
    return Path(d)


def write_kaggle_folder(root: Path, per_class: dict[str, int] | None = None, test_per_class: int = 2,
                        seed: int = 0) -> Path:
    """A tiny Kaggle-layout folder of random 48x48 JPEGs, with FER2013 file-name prefixes."""
    rng = np.random.default_rng(seed)
    per_class = per_class or {c: 3 for c in LABELS}
    k = 0
    for sub, split, counts in (("train", "Training", per_class), ("test", "PublicTest",
                                                                  {c: test_per_class for c in LABELS})):
        for c, n in counts.items():
            d = root / sub / c
            d.mkdir(parents=True, exist_ok=True)
            for _ in range(n):
                img = rng.integers(0, 256, (48, 48), dtype=np.uint8)
                cv2.imwrite(str(d / f"{split}_{1000 + k}.jpg"), img)
                k += 1
    return root


@pytest.fixture
def kaggle_folder(tmp_path: Path) -> Path:
    return write_kaggle_folder(tmp_path / "fer")


@pytest.fixture(scope="session")
def fer2013_data(fer2013_dir: Path, tmp_path_factory: pytest.TempPathFactory):
    """Real FER2013 decoded once per test session."""
    from ferry import data

    return data.load_folder(fer2013_dir, progress=False, cache_dir=tmp_path_factory.mktemp("fercache"))
