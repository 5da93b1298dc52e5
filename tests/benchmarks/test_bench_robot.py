"""bench_robot's crop-policy bookkeeping: the validation faces it chooses a policy on, and the face-by-face pairing of
two bundles' runs (``--against``) that decides whether a new student's robot crops beat the old one's."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from benchmarks import bench_robot  # noqa: E402
from ferry.splits import DataConfig, prepare_source  # noqa: E402
from ferry_robot import LABELS  # noqa: E402
from tests.conftest import write_kaggle_folder  # noqa: E402


def _run(orig: str, policies: dict, faces=(3, 5, 8, 13), split: str = "test") -> dict:
    """A crop-policy result as bench_robot.crop_policy writes it: per found face 1 = right."""
    return {"split": split, "found_faces": list(faces), "correct_original": orig,
            "policies": [{"margin": m, "shift_y": s, "acc": c.count("1") / len(c), "correct": c}
                         for (m, s), c in policies.items()]}


def test_val_faces_are_the_held_out_slice(tmp_path: Path) -> None:
    kaggle_folder = write_kaggle_folder(tmp_path / "fer", per_class={c: 20 for c in LABELS})  # 2 per class in val
    faces = bench_robot.selection_faces(str(kaggle_folder), "val", per_class=None, seed=3)
    p = prepare_source(DataConfig(source=str(kaggle_folder)))
    assert len(faces) == len(p.val_y) > 0
    for img, label, key in faces:
        assert key.startswith("val/{}/".format(LABELS[label]))
        i = int(key.rsplit("/", 1)[1])
        assert p.val_y[i] == label and np.array_equal(p.val_x[i], img) and img.shape == (48, 48)
        # held out: no training face carries these pixels
        assert not any(np.array_equal(img, t) for t in p.train_x)
    capped = bench_robot.selection_faces(str(kaggle_folder), "val", per_class=1, seed=3)
    assert len(capped) == len(LABELS) and sorted(f[1] for f in capped) == list(range(len(LABELS)))


def test_pairing_counts_the_discordant_faces() -> None:
    old = _run("1100", {(0.0, 0.0): "1000", (-0.05, 0.05): "1100"})
    new = _run("1110", {(0.0, 0.0): "1011", (-0.05, 0.05): "1111"})
    got = bench_robot.pair_runs(new, old)
    assert got["n"] == 4
    orig, default, framed = got["rows"]
    assert orig["crop"] == "original" and orig["delta"] == pytest.approx(0.25)
    assert (default["margin"], default["shift_y"]) == (0.0, 0.0)
    assert default["acc_new"] == 0.75 and default["acc_old"] == 0.25 and default["delta"] == pytest.approx(0.5)
    # 2 faces only the new one gets right, none the other way: exact McNemar p = 2 * 0.5**2
    assert default["mcnemar_p"] == pytest.approx(0.5)
    assert framed["delta_ci98"][0] <= framed["delta"] <= framed["delta_ci98"][1]
    # without a selection split each run picks its own best policy on these faces
    assert (got["chosen"]["margin"], got["chosen"]["margin_old"]) == (-0.05, -0.05)


def test_each_bundle_is_paired_at_its_own_chosen_policy() -> None:
    old = _run("1100", {(0.0, 0.0): "1000", (0.1, 0.0): "1100"})
    old["select"] = _run("10", {(0.0, 0.0): "11", (0.1, 0.0): "10"}, faces=(1, 2), split="val")
    new = _run("1100", {(0.0, 0.0): "1110", (0.1, 0.0): "0000"})
    new["select"] = _run("10", {(0.0, 0.0): "10", (0.1, 0.0): "11"}, faces=(1, 2), split="val")
    a = bench_robot.against({"crop_policy": new, "crop_model_name": "new"},
                            {"crop_policy": old, "crop_model_name": "old"})
    c = a["test"]["chosen"]
    # the old bundle's validation faces chose margin 0, the new one's margin 0.1: each is scored at its own
    assert (c["margin"], c["margin_old"]) == (0.1, 0.0)
    assert c["acc_new"] == 0.0 and c["acc_old"] == 0.25
    assert a["select"]["n"] == 2 and a["model"] == "old"
    text = "\n".join(bench_robot._against_section(a, "new"))
    assert "Against `old`" in text and "test faces (n=4)" in text and "selection faces (n=2)" in text
    assert "**chosen** (new +0.10/+0.00, old +0.00/+0.00)" in text


def test_runs_on_other_faces_are_refused() -> None:
    old = _run("1100", {(0.0, 0.0): "1000"})
    new = _run("1100", {(0.0, 0.0): "1000"}, faces=(3, 5, 8, 21))
    with pytest.raises(ValueError, match="not on the same faces.*--per-class"):
        bench_robot.pair_runs(new, old)
    with pytest.raises(ValueError, match="not on the same faces"):
        bench_robot.pair_runs(_run("1100", {}, split="val"), _run("1100", {}))


def test_against_without_a_crop_policy_run_fails_before_measuring(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "latency_only.json"
    bad.write_text(json.dumps({"latency": []}))
    with pytest.raises(SystemExit) as e:
        bench_robot.main(["--crop-policy", "--against", str(bad)])
    assert e.value.code == 2 and "no crop-policy run" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench_robot.main(["--against", str(bad)])
    assert "add --crop-policy" in capsys.readouterr().err
