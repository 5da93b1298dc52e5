from __future__ import annotations

import pytest
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from models import predict as predict_mod
from ferry_robot.preprocess import Preprocess
from models import checkpoint, registry
from ferry import stats
from tests.conftest import write_kaggle_folder

REPO = Path(__file__).resolve().parents[2]


def _tiny(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    m = registry.build("fer_vgg", widths=(4, 8), depth=1).eval()
    return checkpoint.save_model(tmp_path / "tiny.safetensors", m, {
        "arch": "fer_vgg", "model_kwargs": {"widths": [4, 8], "depth": 1}, "num_classes": 7, "in_chans": 1,
        "preprocessing": Preprocess().to_dict(), "labels": ["angry", "disgust", "fear", "happy", "sad",
                                                            "surprise", "neutral"]})


@pytest.mark.slow
def test_evaluate_cli_last_line_is_the_json_summary(tmp_path: Path) -> None:
    root = write_kaggle_folder(tmp_path / "fer", test_per_class=3)
    # a test image without a FER2013 prefix is evaluated too
    first = sorted((root / "test" / "happy").iterdir())[0]
    first.rename(first.with_name("my_face.jpg"))
    ck = _tiny(tmp_path)
    out = subprocess.run([sys.executable, "-m", "profiles.evaluate", str(ck), "--data", str(root)], cwd=REPO,
                         capture_output=True, text=True, timeout=300,
                         env={"PATH": "/usr/bin:/bin", "FERRY_CACHE_DIR": str(tmp_path / "c")})
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["n"] == 21
    for k in ("accuracy", "ci98_low", "ci98_high", "ci95_low", "ci95_high", "per_class_recall", "confusion"):
        assert k in r
    assert r["ci98_low"] <= r["ci95_low"] <= r["accuracy"] <= r["ci95_high"] <= r["ci98_high"]
    cm = np.array(r["confusion"])
    assert cm.shape == (7, 7) and cm.sum() == 21 and np.trace(cm) == round(r["accuracy"] * 21)
    # the figures are what the predictor gives, recomputed here independently
    pred = predict_mod.load_predictor(ck)
    from ferry.data import load_folder

    d = load_folder(root, subdirs=("test",), progress=False)
    acc = float((pred.predict_logits(d.images).argmax(1) == d.labels).mean())
    assert r["accuracy"] == acc
    lo, hi = stats.wilson_ci(int(round(acc * 21)), 21, 2.33)
    assert (r["ci98_low"], r["ci98_high"]) == (lo, hi)
