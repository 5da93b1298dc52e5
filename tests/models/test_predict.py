"""Test-time augmentation: the robot's views/merge, evaluation under TTA and ensembles, computed by hand."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from models import predict as predict_mod
from models.predict import PredictError
from profiles import ensemble as ens
from profiles import evaluate
from ferry.data import load_folder
from ferry_robot import tta
from ferry_robot.preprocess import Preprocess
from models import checkpoint, registry
from tests.conftest import write_kaggle_folder

REPO = Path(__file__).resolve().parents[2]
LABELS = ["angry", "disgust", "fear", "happy", "sad", "surprise", "neutral"]


def _tiny(tmp_path: Path, seed: int = 0, name: str = "tiny") -> Path:
    torch.manual_seed(seed)
    m = registry.build("fer_vgg", widths=(4, 8), depth=1).eval()
    return checkpoint.save_model(tmp_path / f"{name}.safetensors", m, {
        "arch": "fer_vgg", "model_kwargs": {"widths": [4, 8], "depth": 1}, "num_classes": 7, "in_chans": 1,
        "preprocessing": Preprocess().to_dict(), "labels": LABELS})


def test_views_flip_and_tencrop_by_hand() -> None:
    x = np.random.default_rng(0).integers(0, 256, (3, 48, 48), dtype=np.uint8)
    v = tta.views(x, "none")
    assert v.shape == (1, 3, 48, 48) and np.array_equal(v[0], x)
    v = tta.views(x, "flip")
    assert v.shape == (2, 3, 48, 48) and np.array_equal(v[1, 2], x[2][:, ::-1])
    v = tta.views(x, "tencrop")
    assert v.shape == (10, 3, 48, 48) and v.dtype == np.uint8
    c = 43  # round(0.9 * 48)
    tl = cv2.resize(np.ascontiguousarray(x[1, :c, :c]), (48, 48), interpolation=cv2.INTER_AREA)
    br = cv2.resize(np.ascontiguousarray(x[1, 48 - c:, 48 - c:]), (48, 48), interpolation=cv2.INTER_AREA)
    ctr = cv2.resize(np.ascontiguousarray(x[1, 2:2 + c, 2:2 + c]), (48, 48), interpolation=cv2.INTER_AREA)
    assert np.array_equal(v[0, 1], tl) and np.array_equal(v[3, 1], br) and np.array_equal(v[4, 1], ctr)
    assert np.array_equal(v[5, 1], tl[:, ::-1]) and np.array_equal(v[9, 1], ctr[:, ::-1])


def test_merge_is_the_mean_over_views_and_rejects_bad_shapes() -> None:
    out = np.arange(2 * 3 * 7, dtype=np.float32).reshape(6, 7)  # 2 views x 3 faces
    np.testing.assert_allclose(tta.merge(out, 2), (out[:3] + out[3:]) / 2)
    with pytest.raises(tta.TTAError, match="V=4"):
        tta.merge(out, 4)
    with pytest.raises(tta.TTAError, match="tta must be one of"):
        tta.views(np.zeros((1, 48, 48), np.uint8), "mirror")


@pytest.mark.parametrize("mode", ["flip", "tencrop"])
def test_predict_under_tta_equals_the_hand_average_over_the_views(tmp_path: Path, mode: str) -> None:
    ck = _tiny(tmp_path)
    pred = predict_mod.load_predictor(ck)
    faces = np.random.default_rng(1).integers(0, 256, (5, 48, 48), dtype=np.uint8)
    model, _ = checkpoint.load_model(ck)
    pre = Preprocess()
    hand = []
    for f in faces:
        if mode == "flip":
            crops = [f, f[:, ::-1]]
        else:
            c, o = 43, 2
            boxes = [(0, 0), (0, 48 - c), (48 - c, 0), (48 - c, 48 - c), (o, o)]
            crops = [cv2.resize(np.ascontiguousarray(f[y:y + c, x:x + c]), (48, 48), interpolation=cv2.INTER_AREA)
                     for y, x in boxes]
            crops += [cr[:, ::-1] for cr in crops]
        with torch.no_grad():
            logits = model(torch.from_numpy(pre.normalize(np.stack(crops)))).numpy()
        hand.append(logits.mean(0))
    np.testing.assert_allclose(predict_mod.predict(pred, faces, mode), np.stack(hand), rtol=1e-5, atol=1e-5)
    # and TTA really changes the outputs (a check that could not fail would be worthless)
    assert not np.allclose(predict_mod.predict(pred, faces, mode), predict_mod.predict(pred, faces, "none"))


def test_ensemble_is_the_weighted_mean_of_probabilities(tmp_path: Path) -> None:
    a, b = _tiny(tmp_path, 0, "a"), _tiny(tmp_path, 1, "b")
    pa, pb = predict_mod.load_predictor(a), predict_mod.load_predictor(b)
    faces = np.random.default_rng(2).integers(0, 256, (6, 48, 48), dtype=np.uint8)

    def prob(p):
        s = p.predict_logits(faces)
        e = np.exp(s - s.max(1, keepdims=True))
        return e / e.sum(1, keepdims=True)

    want = np.log(0.75 * prob(pa) + 0.25 * prob(pb))
    got = ens.ensemble_scores([pa, pb], faces, "none", [3, 1])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_evaluate_cli_reports_every_tta_mode_and_ensembles(tmp_path: Path) -> None:
    root = write_kaggle_folder(tmp_path / "fer", test_per_class=3)
    a, b = _tiny(tmp_path, 0, "a"), _tiny(tmp_path, 1, "b")
    env = {"PATH": "/usr/bin:/bin", "FERRY_CACHE_DIR": str(tmp_path / "c")}
    out = subprocess.run([sys.executable, "-m", "profiles.evaluate", str(a), str(b), "--data", str(root),
                          "--tta", "flip,none", "--weights", "2,1"], cwd=REPO, capture_output=True, text=True,
                         timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["tta"] == "flip" and set(r["by_tta"]) == {"flip", "none"}
    assert r["ensemble"]["weights"] == pytest.approx([2 / 3, 1 / 3])
    d = load_folder(root, subdirs=("test",), progress=False)
    preds = [predict_mod.load_predictor(a), predict_mod.load_predictor(b)]
    for mode in ("flip", "none"):
        acc = float((ens.ensemble_scores(preds, d.images, mode, [2, 1]).argmax(1) == d.labels).mean())
        assert r["by_tta"][mode]["accuracy"] == pytest.approx(acc)
    assert r["accuracy"] == r["by_tta"]["flip"]["accuracy"]


@pytest.mark.slow
def test_evaluate_cli_bad_inputs_are_one_line_errors(tmp_path: Path) -> None:
    root = write_kaggle_folder(tmp_path / "fer", test_per_class=1)
    ck = _tiny(tmp_path)
    env = {"PATH": "/usr/bin:/bin", "FERRY_CACHE_DIR": str(tmp_path / "c")}

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "profiles.evaluate", *args], cwd=REPO, capture_output=True,
                              text=True, timeout=300, env=env)

    pth = tmp_path / "w.pth"
    torch.save({"w": torch.zeros(2)}, pth)
    cases = {
        "no such file": run(str(tmp_path / "missing.safetensors"), "--data", str(root)),
        "without ferry's card": run(str(pth), "--data", str(root)),
        "has no test/ folder": run(str(ck), "--data", str(tmp_path)),
        "unknown mode": run(str(ck), "--data", str(root), "--tta", "mirror"),
    }
    for needle, out in cases.items():
        assert out.returncode == 2, (needle, out.stderr[-1500:])
        assert needle in out.stderr and "Traceback" not in out.stderr, (needle, out.stderr[-1500:])


def test_a_bit_flipped_checkpoint_is_refused_against_its_record(tmp_path: Path) -> None:
    from models.artifact import Artifact

    ck = _tiny(tmp_path)
    Artifact.create(name="tiny", stage="teacher", path=ck, config={}, preprocessing=Preprocess().to_dict()).save()
    predict_mod.load_predictor(ck)  # intact: loads
    raw = bytearray(ck.read_bytes())
    raw[-3] ^= 0x01
    ck.write_bytes(bytes(raw))
    with pytest.raises(PredictError, match="does not match its record"):
        predict_mod.load_predictor(ck)


def test_evaluate_reads_the_kaggle_csv_publictest_rows(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    rows = ["emotion,pixels,Usage"]
    usages = ["Training"] * 4 + ["PublicTest"] * 5 + ["PrivateTest"] * 2
    for i, u in enumerate(usages):
        rows.append(f"{i % 7},{' '.join(map(str, rng.integers(0, 256, 48 * 48)))},{u}")
    csv = tmp_path / "fer2013.csv"
    csv.write_text("\n".join(rows) + "\n")
    import os

    os.environ.setdefault("FERRY_CACHE_DIR", str(tmp_path / "c"))
    r = evaluate.evaluate(_tiny(tmp_path), csv)
    assert r["n"] == 5


def test_evaluate_auto_tta_is_the_bundles_own(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A release bundle evaluates under the TTA its manifest declares unless --tta says otherwise."""
    root = write_kaggle_folder(tmp_path / "fer", test_per_class=2)
    ck = _tiny(tmp_path)
    pred = predict_mod.load_predictor(ck)

    class FakeBundlePredictor:
        preprocess, labels, output_kind, tta = pred.preprocess, pred.labels, "logits", "flip"

        def scores(self, x):
            return pred.scores(x)

    monkeypatch.setattr(evaluate, "load_predictor", lambda a, threads=2: FakeBundlePredictor())
    r = evaluate.evaluate(ck, root, tta="auto")
    assert r["tta"] == "flip" and list(r["by_tta"]) == ["flip"]
    assert evaluate.evaluate(ck, root, tta=["none", "auto"])["by_tta"].keys() == {"none", "flip"}
