"""Ensembles in profiles.evaluate: weights chosen on the validation slice, the ensemble card, the val split."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from ferry.data import load
from ferry.splits import DataConfig, prepare
from ferry_robot.preprocess import Preprocess
from models import checkpoint, registry
from models import predict as predict_mod
from models.predict import PredictError
from profiles import cache as cache_mod
from profiles import ensemble as ens
from profiles import evaluate
from tests.conftest import write_kaggle_folder

LABELS = ["angry", "disgust", "fear", "happy", "sad", "surprise", "neutral"]


def _tiny(tmp_path: Path, seed: int, name: str, data: dict | None = None) -> Path:
    torch.manual_seed(seed)
    m = registry.build("fer_vgg", widths=(4, 8), depth=1).eval()
    card = {"arch": "fer_vgg", "model_kwargs": {"widths": [4, 8], "depth": 1}, "num_classes": 7, "in_chans": 1,
            "preprocessing": Preprocess().to_dict(), "labels": LABELS}
    if data is not None:
        card["config"] = {"data": data}
    return checkpoint.save_model(tmp_path / f"{name}.safetensors", m, card)


def test_simplex_grid_covers_the_simplex_once() -> None:
    np.testing.assert_allclose(ens.simplex_grid(2, 0.5), [[0, 1], [0.5, 0.5], [1, 0]])
    g = ens.simplex_grid(3, 0.05)
    assert g.shape == (math.comb(22, 2), 3) and len({tuple(r) for r in g.round(6)}) == len(g)
    np.testing.assert_allclose(g.sum(1), 1.0)
    assert (g >= 0).all()
    with pytest.raises(ValueError, match="1/step"):
        ens.simplex_grid(2, 0.3)


def test_choose_weights_by_hand() -> None:
    # labels (0, 1); member A is right on face 0 only, B on face 1 only. With weight a on A the mix is right on face 0
    # iff 0.85a + 0.4(1-a) > 0.5 (a > 2/9) and on face 1 iff 0.4a + 0.7(1-a) > 0.5 (a < 2/3): accuracy 1 on the
    # grid points 0.25 ... 0.65 (9 ties). NLL -[log(0.4 + 0.45a) + log(0.7 - 0.3a)]/2 falls until a = 0.72, so among
    # the ties a = 0.65 has the lowest NLL.
    a = np.array([[0.85, 0.15], [0.6, 0.4]])
    b = np.array([[0.4, 0.6], [0.3, 0.7]])
    r = ens.choose_weights([a, b], np.array([0, 1]), 0.05)
    assert r["weights"] == pytest.approx([0.65, 0.35]) and r["accuracy"] == 1.0 and r["ties_on_accuracy"] == 9
    assert r["nll"] == pytest.approx(-(math.log(0.4 + 0.45 * 0.65) + math.log(0.7 - 0.3 * 0.65)) / 2)
    assert r["n"] == 2
    # one member alone is never better than the mix here; a member that is always right takes all the weight
    r1 = ens.choose_weights([np.array([[0.8, 0.2], [0.3, 0.7]]), b], np.array([0, 1]), 0.05)
    assert r1["weights"] == pytest.approx([1.0, 0.0])
    with pytest.raises(ValueError, match="one probability row per label"):
        ens.choose_weights([a, b[:1]], np.array([0, 1]))


def test_val_split_is_the_training_slice_the_cards_name(tmp_path: Path) -> None:
    root = write_kaggle_folder(tmp_path / "fer", per_class={c: 10 for c in LABELS}, test_per_class=2)
    cfg = {"val_fraction": 0.2, "drop_leaked": False, "drop_blank": True, "drop_conflicts": False, "seed": 3}
    a, b = _tiny(tmp_path, 0, "a", cfg), _tiny(tmp_path, 1, "b", cfg)
    r = evaluate.evaluate([a], root, tta="none", split="val")
    want = prepare(DataConfig(**cfg), Preprocess(), load(root))
    assert r["split"] == "val" and r["n"] == len(want.val_y) == 14
    pred = predict_mod.load_predictor(a)
    assert r["accuracy"] == pytest.approx(float((pred.predict_logits(want.val_x).argmax(1) == want.val_y).mean()))
    # members trained beside different slices have no common held-out slice
    c = _tiny(tmp_path, 2, "c", {**cfg, "seed": 4})
    with pytest.raises(PredictError, match="different validation slices"):
        evaluate.evaluate([a, c], root, split="val")
    with pytest.raises(PredictError, match="needs an ensemble"):
        evaluate.evaluate([a], root, choose=True)
    with pytest.raises(PredictError, match="needs an ensemble"):
        evaluate.evaluate([a, b], root, weights=[1, 1], choose=True)
    with pytest.raises(PredictError, match="would report the slice it chose on"):
        evaluate.evaluate([a, b], root, split="val", choose=True)


def test_chosen_weights_card_round_trip(tmp_path: Path) -> None:
    root = write_kaggle_folder(tmp_path / "fer", per_class={c: 10 for c in LABELS}, test_per_class=3)
    cfg = {"val_fraction": 0.2, "drop_leaked": True, "drop_blank": True, "drop_conflicts": False, "seed": 0}
    a, b = _tiny(tmp_path, 0, "a", cfg), _tiny(tmp_path, 1, "b", cfg)
    r = evaluate.evaluate([a, b], root, tta=["flip", "none"], choose=True)
    # the weights are the validation slice's best, recomputed here from the members' own probabilities
    prep = prepare(DataConfig(**cfg), Preprocess(), load(root))
    preds = [predict_mod.load_predictor(a), predict_mod.load_predictor(b)]
    for mode in ("flip", "none"):
        want = ens.choose_weights(ens.member_probs(preds, prep.val_x, mode), prep.val_y)
        assert r["by_tta"][mode]["weights"] == pytest.approx(want["weights"])
        test_acc = float((ens.combine(ens.member_probs(preds, prep.test_x, mode), want["weights"])
                          .argmax(1) == prep.test_y).mean())
        assert r["by_tta"][mode]["accuracy"] == pytest.approx(test_acc)
    chosen = r["ensemble"]["chosen_on"]
    assert chosen["split"] == "val" and chosen["n"] == len(prep.val_y) and chosen["seed"] == 0
    assert r["ensemble"]["weights"] == pytest.approx(r["by_tta"]["flip"]["weights"])

    card = ens.write_ensemble_card(tmp_path / "cards" / "ab.ensemble.json", r, "cmd")
    d = json.loads(card.read_text())
    assert [m["path"] for m in d["members"]] == ["../a.safetensors", "../b.safetensors"]
    assert d["tta"] == "flip" and d["test"]["accuracy"] == r["accuracy"]
    again = evaluate.evaluate(card, root, tta="auto")  # the card's own weights and TTA
    assert again["tta"] == "flip" and again["accuracy"] == r["accuracy"]
    assert again["ensemble"]["weights"] == pytest.approx(d["weights"])

    with pytest.raises(PredictError, match="ends in .ensemble.json"):
        ens.write_ensemble_card(tmp_path / "ab.json", r)
    _tiny(tmp_path, 5, "b", cfg)  # member b is retrained in place: the card no longer describes it
    with pytest.raises(PredictError, match=r"member \.\./b\.safetensors has changed"):
        evaluate.evaluate(card, root)
    b.unlink()
    with pytest.raises(PredictError, match=r"member \.\./b\.safetensors is missing"):
        evaluate.evaluate(card, root)


def test_prob_cache_reuses_members_and_keys_on_model_tta_and_faces(tmp_path: Path, monkeypatch) -> None:
    a, b = _tiny(tmp_path, 0, "a"), _tiny(tmp_path, 1, "b")
    pa, pb = predict_mod.load_predictor(a), predict_mod.load_predictor(b)
    faces = np.random.default_rng(0).integers(0, 256, (5, 48, 48), dtype=np.uint8)
    cache = cache_mod.ProbCache(tmp_path / "probs")
    first = ens.member_probs([pa, pb], faces, "flip", cache=cache)
    assert len(list((tmp_path / "probs").glob("*.npy"))) == 2
    np.testing.assert_allclose(first[0], ens.member_probs([pa], faces, "flip")[0], rtol=1e-6)  # uncached

    calls = []
    real = predict_mod.predict
    monkeypatch.setattr(cache_mod, "predict", lambda *a, **k: calls.append(a[2]) or real(*a, **k))
    again = ens.member_probs([pa, pb], faces, "flip", cache=cache_mod.ProbCache(tmp_path / "probs"))
    assert calls == [] and all(np.array_equal(x, y) for x, y in zip(first, again))  # read back, not recomputed
    ens.member_probs([pa, pb], faces, ["flip", "none"], cache=cache)  # b under another mode: one new entry
    assert calls == ["none"]
    ens.member_probs([pa], faces[:4], "flip", cache=cache)  # other faces: another entry
    assert calls == ["none", "flip"]
    # a retrained member (other weights, same path) is a new model file, so a new entry
    pa2 = predict_mod.load_predictor(_tiny(tmp_path, 7, "a"))
    assert pa2.sha256 != pa.sha256
    assert not np.allclose(ens.member_probs([pa2], faces, "flip", cache=cache)[0], first[0])
    assert calls == ["none", "flip", "flip"]
    # a damaged entry is recomputed (and rewritten), never trusted
    where = cache.path(pb, faces, "flip")
    where.write_bytes(b"not a numpy file")
    np.testing.assert_array_equal(ens.member_probs([pb], faces, "flip", cache=cache)[0], first[1])
    assert calls[-1] == "flip" and np.load(where).shape == (5, 7)
    # a tampered entry (a valid .npy that says "one label for every face") is caught by its content hash
    n_calls = len(calls)
    forged = np.zeros((5, 7), np.float32)
    forged[:, 3] = 1.0
    np.save(where, forged)
    np.testing.assert_array_equal(ens.member_probs([pb], faces, "flip", cache=cache)[0], first[1])
    assert len(calls) == n_calls + 1
    # ... and so is one whose hash was forged too but whose rows are not probabilities
    import hashlib
    import io

    buf = io.BytesIO()
    np.save(buf, np.full((5, 7), np.nan, np.float32))
    where.write_bytes(buf.getvalue())
    where.with_suffix(".sha256").write_text(hashlib.sha256(buf.getvalue()).hexdigest())
    np.testing.assert_array_equal(ens.member_probs([pb], faces, "flip", cache=cache)[0], first[1])
    assert len(calls) == n_calls + 2
    with pytest.raises(PredictError, match="2 member TTA modes for 1 members"):
        ens.member_probs([pa], faces, ["flip", "none"])
    # one model through the cache scores its log-probabilities: the same predictions as its logits
    cached = ens.ensemble_scores([pb], faces, "flip", cache=cache)
    np.testing.assert_allclose(cached, cache_mod.log_softmax(predict_mod.predict(pb, faces, "flip")), atol=1e-5)


def test_choose_member_tta_by_hand() -> None:
    # labels (0, 1, 1). Under mode "x" member A is right on faces 0 and 1, B on none, and every mix of them fails
    # face 2 (class 0 gets >= 0.6); under "y" A is right on none and B on faces 1 and 2, and every mix fails face 0
    # (class 0 gets <= 0.45): both uniform modes top out at 2/3. A under x with B under y and weight a on A is right
    # on face 0 iff 0.9a + 0.4(1-a) > 0.5 (a > 0.2), on face 1 always, on face 2 iff 0.4a + 0.8(1-a) > 0.5 (a < 0.75).
    labels = np.array([0, 1, 1])
    a_x = np.array([[0.9, 0.1], [0.2, 0.8], [0.6, 0.4]])
    a_y = np.array([[0.45, 0.55], [0.7, 0.3], [0.7, 0.3]])
    b_x = np.array([[0.1, 0.9], [0.9, 0.1], [0.9, 0.1]])
    b_y = np.array([[0.4, 0.6], [0.3, 0.7], [0.2, 0.8]])
    r = ens.choose_member_tta({"x": [a_x, b_x], "y": [a_y, b_y]}, labels, 0.05)
    assert r["member_tta"] == ["x", "y"] and r["accuracy"] == 1.0
    assert 0.2 < r["weights"][0] <= 0.75 + 1e-9  # 0.75 sits on the boundary of face 2 (a float tie)
    assert [r["uniform"][m]["accuracy"] for m in ("x", "y")] == pytest.approx([2 / 3, 2 / 3])
    want = ens.choose_weights([a_x, b_y], labels, 0.05)
    assert r["weights"] == pytest.approx(want["weights"]) and r["nll"] == pytest.approx(want["nll"])
    assert r["steps"] and r["steps"][-1]["accuracy"] == 1.0
    # when no member gains from another mode the best uniform mode is kept
    same = ens.choose_member_tta({"x": [a_x, a_x], "y": [a_y, a_y]}, labels, 0.05)
    assert same["member_tta"] == ["x", "x"] and same["steps"] == []


def test_per_member_tta_evaluate_and_card(tmp_path: Path) -> None:
    root = write_kaggle_folder(tmp_path / "fer", per_class={c: 10 for c in LABELS}, test_per_class=3)
    cfg = {"val_fraction": 0.2, "drop_leaked": True, "drop_blank": True, "drop_conflicts": False, "seed": 0}
    a, b = _tiny(tmp_path, 0, "a", cfg), _tiny(tmp_path, 1, "b", cfg)
    prep = prepare(DataConfig(**cfg), Preprocess(), load(root))
    preds = [predict_mod.load_predictor(a), predict_mod.load_predictor(b)]
    # a fixed per-member TTA is each member under its own mode, equal weights
    r = evaluate.evaluate([a, b], root, member_tta=["flip", "none"])
    pa = ens.member_probs(preds[:1], prep.test_x, "flip")[0]
    pb = ens.member_probs(preds[1:], prep.test_x, "none")[0]
    want = float((np.log(0.5 * pa + 0.5 * pb).argmax(1) == prep.test_y).mean())
    assert r["tta"] == "per-member" and r["member_tta"] == ["flip", "none"] and r["accuracy"] == pytest.approx(want)
    assert set(r["by_tta"]) == {"per-member"}

    # chosen on the validation slice: the headline is never worse there than the best uniform mode
    c = evaluate.evaluate([a, b], root, tta=["flip", "none"], choose=True, member_tta="choose",
                          cache=cache_mod.ProbCache(tmp_path / "probs"))
    chosen = c["ensemble"]["chosen_on"]
    assert chosen["split"] == "val" and chosen["n"] == len(prep.val_y)
    assert chosen["accuracy"] >= max(chosen["uniform"][m]["accuracy"] for m in ("flip", "none"))
    assert (c["tta"] == "per-member") == (len(set(chosen["member_tta"])) > 1)
    assert {"flip", "none"} <= set(c["by_tta"])
    card = ens.write_ensemble_card(tmp_path / "ab.ensemble.json", c, "cmd")
    again = evaluate.evaluate(card, root, tta="auto")
    assert again["accuracy"] == c["accuracy"] and again["tta"] == c["tta"]

    # a hand-written per-member card round-trips and its modes reach the members
    d = json.loads(card.read_text())
    d["tta"] = "per-member"
    d["members"][0]["tta"], d["members"][1]["tta"] = "flip", "none"
    d["weights"] = [0.5, 0.5]
    card.write_text(json.dumps(d))
    assert ens.read_ensemble_card(card)[2] == ["flip", "none"]
    assert evaluate.evaluate(card, root, tta="auto")["accuracy"] == pytest.approx(want)
    del d["members"][1]["tta"]
    card.write_text(json.dumps(d))
    with pytest.raises(PredictError, match="each member's tta"):
        evaluate.evaluate(card, root)

    with pytest.raises(PredictError, match="needs --choose-weights"):
        evaluate.evaluate([a, b], root, member_tta="choose")
    with pytest.raises(PredictError, match="3 member TTA modes for 2 members"):
        evaluate.evaluate([a, b], root, member_tta=["flip", "none", "flip"])
