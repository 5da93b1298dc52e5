"""Robot runtime benchmark: end-to-end frame latency at 640x480 with 1, 2 and 4 faces on 2 cores per detector
(the frame budget: p95 <= 33 ms with 4 faces, detecting on every frame), Haar vs YuNet recall / false positives /
time on the same composed frames, the crop-policy accuracy comparison, and alignment's accuracy effect on upright and
rotated faces. Writes docs/bench/robot.md (and prints JSON on stdout).

    nice -n 15 .venv/bin/python benchmarks/bench_robot.py [--model BUNDLE] [--detectors yunet haar]
        [--detect-widths 320 640] [--detection] [--crop-policy] [--alignment] [--screenshot PNG]

Latency: frames are composed from real FER2013 test faces (``FER2013_DIR``) that the cascade finds, so every frame
carries exactly 1, 2 or 4 detected faces; the process is pinned to 2 cores (os.sched_setaffinity), ONNX Runtime
uses intra_op_num_threads=2 and OpenCV 2 threads. Each frame goes through the whole runtime (detect -> crop ->
preprocess -> one classifier batch -> smoothing -> render); medians and p95 over ``--frames`` frames after
``--warmup``. Peak RSS is the process's VmHWM (torch is never imported here).

Without ``--model`` the committed release bundle (models/release/current) is used; when there is none a
*timing-only* untrained CNN of student size is exported in a subprocess (torch) and every number is labelled so.

Detectors (``--detection``): the same composed frames (4 FER2013 test faces each, 100-150 px) through each detector
and detection width: recall and false positives against the pasted boxes (IoU >= 0.3), detection time median / p95.

Crop policy (``--crop-policy``, needs a trained model): faces are pasted 4 per frame, found by ``--crop-detector``
(default haar) and matched to their true boxes by IoU; for the faces found, accuracy on the original 48x48 crops is
compared (paired) with accuracy on the crops the runtime takes from the detector's box under each margin / shift.
The policy is chosen on the same experiment over ``--select-split`` faces (default ``val``: the validation slice of
Training that every stage holds out; ``train``: any Training faces, the rule before 2026-12-18) and reported on the
test faces. ``--json-out`` keeps the whole report; ``--against`` pairs this bundle's crops face by face with an
earlier report's bundle (McNemar, 98 % CI), on the test and on the selection faces.

Alignment (``--alignment``, needs a trained model): faces pasted upright and rotated by a random +-15..30 degrees,
found by YuNet; for the faces found, accuracy with alignment off vs on (paired bootstrap CI of the difference), and
the original crops' accuracy for reference. Alignment becomes the default only if this shows it helps.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from ferry import hostinfo  # noqa: E402  (stdlib only)
from ferry.io import atomic_path  # noqa: E402
from ferry.stats import paired_test  # noqa: E402
from ferry_robot import LABELS  # noqa: E402
from ferry_robot.bundle import load_bundle  # noqa: E402
from ferry_robot.compose import compose_frame, fer_dir, load_faces  # noqa: E402
from ferry_robot.crop import CropPolicy, eye_angle  # noqa: E402
from ferry_robot.detect import DetectConfig, FaceDetector, HaarDetector, iou, make_detector  # noqa: E402
from ferry_robot.pipeline import Pipeline, detect_config  # noqa: E402

BUDGET_MS = 33.0  # issue 11: p95 end to end at 640x480, 4 faces, detecting on every frame (30 FPS)

TIMING_MODEL = r'''
import sys, torch, hashlib, json, os
from torch import nn
sys.path.insert(0, sys.argv[2])
from ferry_robot import LABELS
from ferry_robot.preprocess import Preprocess
torch.manual_seed(0)
def block(i, o):
    return nn.Sequential(nn.Conv2d(i, o, 3, padding=1), nn.ReLU(), nn.Conv2d(o, o, 3, padding=1), nn.ReLU(),
                         nn.MaxPool2d(2))
m = nn.Sequential(block(1, 16), block(16, 32), block(32, 64), nn.AdaptiveAvgPool2d(1), nn.Flatten(),
                  nn.Linear(64, len(LABELS))).eval()  # ~21M MACs per face: student-sized
out = sys.argv[1]
os.makedirs(out, exist_ok=True)
torch.onnx.export(m, torch.zeros(1, 1, 48, 48), os.path.join(out, "model.onnx"), input_names=["input"],
                  output_names=["logits"], dynamic_axes={"input": {0: "batch"}, "logits": {0: "batch"}},
                  opset_version=17, dynamo=False)
data = open(os.path.join(out, "model.onnx"), "rb").read()
man = {"format": "ferry.release/1", "name": "timing-only-untrained-cnn",
       "model": {"file": "model.onnx", "sha256": hashlib.sha256(data).hexdigest(), "size_bytes": len(data)},
       "input": Preprocess().to_manifest("input"), "output": {"name": "logits", "kind": "logits"},
       "labels": list(LABELS), "metrics": {"note": "untrained: timing only"}, "profile": {}, "lineage": []}
json.dump(man, open(os.path.join(out, "manifest.json"), "w"), indent=2)
print(sum(p.numel() for p in m.parameters()))
'''


# ---------------------------------------------------------------------- helpers
def cpu_info() -> Dict[str, Any]:
    model, flags = hostinfo.cpu_model_and_flags()
    return {"model": model, "isa": hostinfo.isa(flags), "logical_cpus": os.cpu_count()}


def peak_rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def pct(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, np.float64), q)) if len(values) else float("nan")


def wilson(k: int, n: int, z: float = 1.96) -> Tuple[float, float]:
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    d = 1 + z * z / n
    c = p + z * z / (2 * n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (c - h) / d, (c + h) / d


def paired_ci(a: np.ndarray, b: np.ndarray, reps: int = 2000, seed: int = 0) -> Tuple[float, float]:
    """95 % bootstrap CI of mean(b - a) for paired 0/1 outcomes."""
    rng = np.random.RandomState(seed)
    d = b.astype(np.float64) - a.astype(np.float64)
    if len(d) == 0:
        return float("nan"), float("nan")
    means = d[rng.randint(0, len(d), (reps, len(d)))].mean(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def resolve_model(arg: Optional[str], tmp: str) -> Tuple[str, bool]:
    """(bundle dir, timing_only)."""
    if arg:
        return arg, False
    default = os.path.join(REPO, "models", "release", "current")
    if os.path.isdir(default):
        return default, False
    out = os.path.join(tmp, "timing_bundle")
    r = subprocess.run([sys.executable, "-c", TIMING_MODEL, out, REPO], stdout=subprocess.PIPE, check=True)
    print("no release bundle: exported a timing-only untrained CNN ({} params) to {}".format(
        r.stdout.decode().strip(), out), file=sys.stderr)
    return out, True


def detectable_faces(faces: List[Any], need: int, side: int = 120) -> List[Any]:
    """FER2013 crops that the cascade finds when pasted alone (so composed frames have a known face count)."""
    det = HaarDetector()
    rng = np.random.RandomState(0)
    out = []
    for crop, label, key in faces:
        frame, (box,) = compose_frame([crop], rng, side=(side, side))
        found = det.detect(frame)
        if len(found) == 1 and iou(found[0], box) > 0.5:
            out.append((crop, label, key))
            if len(out) >= need:
                break
    return out


def frames_with(faces: List[Any], n: int, count: int, seed: int, det: Optional[FaceDetector] = None
                ) -> List[np.ndarray]:
    """``count`` composed frames in which ``det`` (default Haar) finds exactly ``n`` faces."""
    det = det or HaarDetector()
    rng = np.random.RandomState(seed)
    frames = []
    tries = 0
    while len(frames) < count and tries < 50 * count:
        tries += 1
        idx = rng.choice(len(faces), n, replace=False)
        frame, _ = compose_frame([faces[i][0] for i in idx], rng, side=(100, 140))
        if len(det.detect(frame)) == n:
            frames.append(frame)
    if len(frames) < count:
        raise RuntimeError("could only compose {} frames with {} detected faces".format(len(frames), n))
    return frames


# ---------------------------------------------------------------------- latency
def bench_latency(bundle: Any, faces: List[Any], counts: Sequence[int], n_frames: int, warmup: int, threads: int,
                  every: int, clock: str = "wall", detector: str = "yunet", width: Optional[int] = None
                  ) -> List[Dict[str, Any]]:
    """clock 'wall': perf_counter on the pinned cores; 'cpu': thread_time with 1 ORT and 1 OpenCV thread, i.e. the
    CPU cost of a frame on one core, which does not depend on what else runs on the machine. ``detector`` /
    ``width``: the face detector and its detection width (None: the bundle's / the default)."""
    rows = []
    cv2_threads = cv2.getNumThreads()
    if clock == "cpu":
        cv2.setNumThreads(1)
        threads = 1
    over = {"every": every} if width is None else {"every": every, "detect_width": width}
    cfg = detect_config(bundle, detector, **over)
    for n in counts:
        frames = frames_with(faces, n, 6, seed=100 + n, det=make_detector(cfg))
        pipe = Pipeline.from_bundle(bundle, threads=threads, detect=cfg,
                                    clock=time.thread_time if clock == "cpu" else time.perf_counter)
        pipe.warmup(frames[0].shape)
        stages = {k: [] for k in ("detect", "preprocess", "classify", "render", "total")}  # type: Dict[str, List]
        found = []
        for i in range(warmup + n_frames):
            res = pipe.process(frames[(i // 10) % len(frames)], render=True)  # 10 frames per scene, then the next
            if i >= warmup:
                for k in stages:
                    stages[k].append(res.timings_ms[k])
                found.append(len(res.faces))
        row = {"faces": n, "detect_every": every, "frames": n_frames, "mean_faces_found": float(np.mean(found)),
               "clock": clock, "threads": threads, "detector": pipe.detector.name, "detect_width": cfg.width}
        for k, v in stages.items():
            row[k] = {"median": pct(v, 50), "p95": pct(v, 95)}
        row["fps_median"] = 1000.0 / row["total"]["median"]
        row["classify_per_face_ms"] = row["classify"]["median"] / max(1e-9, np.mean(found))
        rows.append(row)
        print("latency [{}, {} @{}]: {} faces (every {}): total median {:.1f} ms p95 {:.1f} ms, detect {:.1f}, "
              "classify {:.2f}, render {:.2f}".format(clock, row["detector"], cfg.width, n, every,
                                                      row["total"]["median"], row["total"]["p95"],
                                                      row["detect"]["median"], row["classify"]["median"],
                                                      row["render"]["median"]), file=sys.stderr)
    cv2.setNumThreads(cv2_threads)
    return rows


def bench_classifier(bundle: Any, threads: int, reps: int = 300) -> Dict[str, Any]:
    """Classifier alone, batch 1 and 4 (median ms per batch)."""
    from ferry_robot.classifier import Classifier

    clf = Classifier.from_bundle(bundle, threads=threads)
    out = {}
    for b in (1, 4):
        x = np.random.RandomState(0).randn(b, *bundle.manifest["input"]["shape"][1:]).astype(np.float32)
        for _ in range(20):
            clf(x)
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            clf(x)
            ts.append(1000 * (time.perf_counter() - t0))
        out["batch{}".format(b)] = {"median": pct(ts, 50), "p95": pct(ts, 95)}
    return out


# ---------------------------------------------------------------------- detectors side by side
def bench_detectors(root: str, configs: Sequence[Tuple[str, Optional[int]]], n_frames: int, warmup: int = 5,
                    seed: int = 21) -> List[Dict[str, Any]]:
    """Each (detector, width) on the same composed frames: recall, false positives, detection time (wall, pinned)."""
    faces = load_faces(root, "test", per_class=max(4, (4 * n_frames) // 7 + 1), seed=seed)
    rng = np.random.RandomState(seed)
    order = rng.permutation(len(faces))
    scenes = []
    for k in range(n_frames):
        idx = [order[(4 * k + j) % len(order)] for j in range(4)]
        scenes.append(compose_frame([faces[i][0] for i in idx], rng, side=(100, 150)))
    empty = [compose_frame([], np.random.RandomState(500 + s))[0] for s in range(max(5, n_frames // 3))]
    rows = []
    for name, width in configs:
        det = make_detector(DetectConfig(detector=name, detect_width=width))
        for frame, _ in scenes[:warmup]:
            det.faces(frame)
        n_gt = n_hit = n_fp = 0
        ts = []
        ious = []  # type: List[float]
        for frame, gt in scenes:
            t0 = time.perf_counter()
            found = det.detect(frame)
            ts.append(1000.0 * (time.perf_counter() - t0))
            used = set()
            for g in gt:
                best = max(range(len(found)), key=lambda j: iou(g, found[j]), default=None)
                if best is not None and best not in used and iou(g, found[best]) >= 0.3:
                    used.add(best)
                    ious.append(iou(g, found[best]))
            n_gt += len(gt)
            n_hit += len(used)
            n_fp += len(found) - len(used)
        fp_empty = sum(len(det.detect(f)) for f in empty)
        row = {"detector": det.name, "detect_width": det.cfg.width, "frames": len(scenes), "faces": n_gt,
               "found": n_hit, "recall": n_hit / max(1, n_gt), "recall_ci": wilson(n_hit, n_gt),
               "false_positives": n_fp, "empty_frames": len(empty), "fp_empty": fp_empty,
               "median_iou": float(np.median(ious)) if ious else float("nan"),
               "detect_ms": {"median": pct(ts, 50), "p95": pct(ts, 95)}}
        rows.append(row)
        print("detector {} @{}: recall {}/{} = {:.1%}, {} false positives (+{} on {} empty frames), {:.1f} / {:.1f} "
              "ms".format(det.name, det.cfg.width, n_hit, n_gt, row["recall"], n_fp, fp_empty, len(empty),
                          row["detect_ms"]["median"], row["detect_ms"]["p95"]), file=sys.stderr)
    return rows


# ---------------------------------------------------------------------- alignment
def alignment(bundle: Any, root: str, per_class: int, threads: int, width: Optional[int] = None,
              seed: int = 13) -> Dict[str, Any]:
    """Accuracy with alignment off vs on, for faces pasted upright and rotated by +-15..30 degrees (YuNet)."""
    faces = load_faces(root, "test", per_class=per_class, seed=4)
    pipe = Pipeline.from_bundle(bundle, threads=threads, smooth=False)
    det = make_detector(DetectConfig(detector="yunet", detect_width=width))
    labels = np.array([f[1] for f in faces])
    orig = np.concatenate([pipe.classify_crops([f[0] for f in faces[i:i + 256]]).argmax(1)
                           for i in range(0, len(faces), 256)]) == labels
    out = {"n_faces": len(faces), "detector": det.name, "detect_width": det.cfg.width, "conditions": []}
    for cond in ("upright", "rotated"):
        rng = np.random.RandomState(seed + (cond == "rotated"))
        order = rng.permutation(len(faces))
        matched = []  # (face index, detection, gray frame, angle)
        n_gt = 0
        for k in range(0, len(order) - 3, 4):
            idx = order[k:k + 4]
            angles = ([0.0] * 4 if cond == "upright" else
                      [float(rng.uniform(15, 30) * rng.choice([-1, 1])) for _ in range(4)])
            frame, gt = compose_frame([faces[i][0] for i in idx], rng, side=(100, 150), angles=angles)
            gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
            found = det.faces(frame)
            n_gt += len(gt)
            used = set()
            for gi, g in enumerate(gt):
                best = max(range(len(found)), key=lambda j: iou(g, found[j].box), default=None)
                if best is not None and best not in used and iou(g, found[best].box) > 0.3:
                    used.add(best)
                    matched.append((int(idx[gi]), found[best], gray, angles[gi]))
        mi = np.array([m[0] for m in matched], int)
        y = labels[mi]
        res = {"condition": cond, "n_pasted": n_gt, "n_found": len(matched), "recall": len(matched) / max(1, n_gt),
               "acc_original": float(orig[mi].mean()) if len(mi) else float("nan")}
        for name, pol in (("off", CropPolicy()), ("on", CropPolicy(align=True))):
            crops = [pol.crop(g, d.box, d.landmarks) for _, d, g, _ in matched]
            pred = np.concatenate([pipe.classify_crops(crops[i:i + 256]).argmax(1) for i in range(0, len(crops), 256)]
                                  ) if crops else np.zeros(0, int)
            ok = pred == y
            res["acc_" + name] = float(ok.mean()) if len(ok) else float("nan")
            res["acc_{}_ci".format(name)] = wilson(int(ok.sum()), len(ok))
            res["ok_" + name] = ok
        res["delta"] = res["acc_on"] - res["acc_off"]
        res["delta_ci"] = paired_ci(res.pop("ok_off"), res.pop("ok_on"))
        if cond == "rotated" and matched:
            est = np.array([eye_angle(d.landmarks) for _, d, _, _ in matched])
            true = -np.array([a for _, _, _, a in matched])
            res["eye_angle_error_deg"] = {"median_abs": float(np.median(np.abs(est - true))),
                                          "median_fraction_corrected": float(np.median(est / true))}
        out["conditions"].append(res)
        print("alignment [{}]: YuNet found {}/{}; accuracy off {:.3f}, on {:.3f} (delta {:+.3f}, 95 % CI {:+.3f} .. "
              "{:+.3f}); original crops {:.3f}".format(cond, len(matched), n_gt, res["acc_off"], res["acc_on"],
                                                       res["delta"], res["delta_ci"][0], res["delta_ci"][1],
                                                       res["acc_original"]), file=sys.stderr)
    return out


# ---------------------------------------------------------------------- crop policy
def selection_faces(root: str, split: str, per_class: Optional[int], seed: int) -> List[Any]:
    """Faces as (48x48 uint8, label, key). ``test`` / ``train``: the image folder's ``test/`` or ``train/`` (every
    Training face, most of them trained on); ``val``: the validation slice of Training that every stage holds out
    (``ferry.splits`` with the default ``DataConfig``: 10 %, stratified, seed 0, leaked and blank faces dropped), so
    an accuracy there is one no model was trained or selected on with a crop policy."""
    if split != "val":
        return load_faces(root, split, per_class=per_class, seed=seed)
    from ferry.splits import DataConfig, prepare_source

    p = prepare_source(DataConfig(source=root))
    rng = np.random.RandomState(seed)
    out = []  # type: List[Any]
    for c in range(len(LABELS)):
        idx = np.flatnonzero(p.val_y == c)
        if per_class is not None and len(idx) > per_class:
            idx = np.sort(rng.choice(idx, per_class, replace=False))
        out += [(p.val_x[i], c, "val/{}/{}".format(LABELS[c], int(i))) for i in idx]
    return out


def crop_policy(bundle: Any, root: str, per_class: int, policies: Sequence[CropPolicy], threads: int,
                detector: str = "haar", split: str = "test") -> Dict[str, Any]:
    faces = selection_faces(root, split, per_class, seed=3)
    pipe = Pipeline.from_bundle(bundle, threads=threads, smooth=False)
    det = make_detector(DetectConfig(detector=detector))
    rng = np.random.RandomState(11)
    order = rng.permutation(len(faces))
    labels = np.array([f[1] for f in faces])
    orig_pred = np.concatenate([pipe.classify_crops([f[0] for f in faces[i:i + 256]]).argmax(1)
                                for i in range(0, len(faces), 256)])
    matched = []  # (face index, haar box, frame gray)
    n_gt = 0
    for k in range(0, len(order) - 3, 4):
        idx = order[k:k + 4]
        frame, gt = compose_frame([faces[i][0] for i in idx], rng, side=(100, 150))
        gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        found = det.detect(frame)
        n_gt += len(gt)
        used = set()
        for gi, g in enumerate(gt):
            best = max(range(len(found)), key=lambda j: iou(g, found[j]), default=None)
            if best is not None and best not in used and iou(g, found[best]) > 0.3:
                used.add(best)
                matched.append((int(idx[gi]), found[best], gray))
    mi = np.array([m[0] for m in matched])
    y = labels[mi]
    ref = orig_pred[mi] == y
    res = {"detector": det.name, "split": split, "n_faces": len(faces), "n_pasted": n_gt, "n_found": len(matched),
           "recall": len(matched) / max(1, n_gt),
           "acc_original_all": float((orig_pred == labels).mean()),
           "acc_original_all_ci": wilson(int((orig_pred == labels).sum()), len(labels)),
           "acc_original_found": float(ref.mean()), "acc_original_found_ci": wilson(int(ref.sum()), len(ref)),
           # per found face (in this order), so runs of two bundles on the same faces can be paired afterwards
           "found_faces": [int(i) for i in mi], "correct_original": "".join("1" if c else "0" for c in ref),
           "policies": []}
    for pol in policies:
        crops = [pol.crop(g, b) for _, b, g in matched]
        pred = np.concatenate([pipe.classify_crops(crops[i:i + 256]).argmax(1) for i in range(0, len(crops), 256)])
        ok = pred == y
        res["policies"].append({"margin": pol.margin, "shift_y": pol.shift_y, "acc": float(ok.mean()),
                                "acc_ci": wilson(int(ok.sum()), len(ok)), "delta_vs_original": float(ok.mean() -
                                                                                                      ref.mean()),
                                "delta_ci": paired_ci(ref, ok), "mcnemar_p": paired_test(ref, ok).p_value,
                                "correct": "".join("1" if c else "0" for c in ok)})
        print("crop policy margin {:+.2f} shift {:+.2f}: acc {:.3f} (original crops {:.3f}, n={})".format(
            pol.margin, pol.shift_y, ok.mean(), ref.mean(), len(ok)), file=sys.stderr)
    return res


def _best(policies: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """The most accurate policy of one split's results (ties go to the smaller change)."""
    return max(policies, key=lambda p: (round(p["acc"], 6), -abs(p["margin"]) - abs(p["shift_y"])))


def _chosen(cp: Dict[str, Any]) -> Dict[str, Any]:
    """``cp``'s entry for the policy its selection split picks (without one, its own best)."""
    best = _best((cp.get("select") or cp)["policies"])
    return next(p for p in cp["policies"] if (p["margin"], p["shift_y"]) == (best["margin"], best["shift_y"]))


def _bits(s: str) -> np.ndarray:
    return np.array([c == "1" for c in s], bool)


def pair_runs(new: Dict[str, Any], old: Dict[str, Any]) -> Dict[str, Any]:
    """Two bundles' crop-policy results on one split, paired face by face (McNemar, 98 % CI of new - old): the
    original crops, every policy, and each bundle at the policy its own selection split chose. Detection does not
    depend on the classifier, so equal arguments find the same faces; anything else is refused."""
    if new["found_faces"] != old["found_faces"] or new.get("split") != old.get("split"):
        raise ValueError("the two crop-policy runs are not on the same faces (split {} vs {}, {} vs {} found): rerun "
                         "both with the same --per-class, --crop-detector and --select-split".format(
                             new.get("split"), old.get("split"), len(new["found_faces"]), len(old["found_faces"])))

    def one(a: np.ndarray, b: np.ndarray, **about: Any) -> Dict[str, Any]:
        t = paired_test(a, b)
        return dict(about, acc_new=float(b.mean()), acc_old=float(a.mean()), delta=t.diff,
                    delta_ci98=list(t.diff_ci98), mcnemar_p=t.p_value)

    rows = [one(_bits(old["correct_original"]), _bits(new["correct_original"]), crop="original")]
    olds = {(q["margin"], q["shift_y"]): q for q in old["policies"]}
    for p in new["policies"]:
        q = olds.get((p["margin"], p["shift_y"]))
        if q is not None:
            rows.append(one(_bits(q["correct"]), _bits(p["correct"]), crop="policy", margin=p["margin"],
                            shift_y=p["shift_y"]))
    cn, co = _chosen(new), _chosen(old)
    chosen = one(_bits(co["correct"]), _bits(cn["correct"]), crop="chosen", margin=cn["margin"],
                 shift_y=cn["shift_y"], margin_old=co["margin"], shift_y_old=co["shift_y"])
    return {"split": new.get("split"), "n": len(new["found_faces"]), "rows": rows, "chosen": chosen}


def against(report: Dict[str, Any], old_report: Dict[str, Any]) -> Dict[str, Any]:
    """``report``'s crop-policy run paired with an earlier run's (``--against``), on the test faces and on the
    selection faces."""
    cp, op = report["crop_policy"], old_report.get("crop_policy")
    if not op:
        raise ValueError("--against: the report holds no crop-policy run (write one with --crop-policy --json-out)")
    out = {"model": old_report.get("crop_model_name", "?"), "test": pair_runs(cp, op)}
    if cp.get("select") and op.get("select"):
        out["select"] = pair_runs(cp["select"], op["select"])
    return out


# ---------------------------------------------------------------------- report
SECTIONS = ("latency", "detectors", "alignment", "crop-policy")


def _header(r: Dict[str, Any]) -> List[str]:
    c = r["cpu"]
    return [
        "# Robot runtime benchmark",
        "",
        "Generated by `benchmarks/bench_robot.py` on {} — rerun: `{}`.".format(r["date"], r["command"]),
        "",
        "- CPU: {} ({} logical CPUs on the host; ISA: {}; no AVX-512 / VNNI unless listed)".format(
            c["model"], c["logical_cpus"], ", ".join(c["isa"])),
        "- pinned to cores {} (os.sched_setaffinity), ONNX Runtime intra_op_num_threads={}, cv2 threads {}; "
        "Python {}, onnxruntime {}, opencv {}, numpy {}".format(r["cores"], r["threads"], r["cv2_threads"],
                                                               r["python"], r["onnxruntime"], r["opencv"], r["numpy"]),
        "- classifier: `{}`{}".format(r["model_name"], " — **TIMING-ONLY untrained CNN** (no release bundle "
                                      "existed): latencies are representative, its labels are meaningless"
                                      if r["timing_only"] else ""),
        "- load: {}".format(r["load_note"]),
        "",
    ]


def _latency_section(r: Dict[str, Any]) -> List[str]:
    L = _header(r)
    L.append("## Frame latency, 640×480, end to end (ms; median / p95 over {} frames after {} warm-up)".format(
        r["frames"], r["warmup"]))
    L.append("")
    L.append("`wall`: wall-clock on the 2 pinned cores, 2 ORT threads (what the robot sees, given the load line "
             "above). `cpu`: CPU time of the frame with 1 ORT and 1 OpenCV thread (time.thread_time), which does not "
             "depend on other load: an upper bound for one idle core.")
    L.append("")
    L.append("| clock | detector @ width | faces | detect every | detect | preprocess | classify | render | total | "
             "FPS (median) | classify/face |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for row in r["latency"]:
        def mp(k: str) -> str:
            return "{:.2f} / {:.2f}".format(row[k]["median"], row[k]["p95"])
        L.append("| {} | {} @ {} | {} | {} | {} | {} | {} | {} | {} | {:.0f} | {:.3f} |".format(
            row["clock"], row.get("detector", "haar"), row.get("detect_width", 320), row["faces"], row["detect_every"],
            mp("detect"), mp("preprocess"), mp("classify"), mp("render"), mp("total"), row["fps_median"],
            row["classify_per_face_ms"]))
    L.append("")
    budget = [row for row in r["latency"] if row["clock"] == "wall" and row["faces"] == 4 and row["detect_every"] == 1]
    if budget:
        L.append("### Frame budget: 4 faces, detecting on every frame, wall clock on 2 cores — target p95 ≤ {:.0f} ms "
                 "(30 FPS)".format(BUDGET_MS))
        L.append("")
        L.append("| detector @ width | total median | total p95 | verdict |")
        L.append("|---|---|---|---|")
        for row in budget:
            L.append("| {} @ {} | {:.1f} ms | {:.1f} ms | {} |".format(
                row["detector"], row["detect_width"], row["total"]["median"], row["total"]["p95"],
                "**pass**" if row["total"]["p95"] <= BUDGET_MS else "fail"))
        L.append("")
    cb = r["classifier_only"]
    L.append("Classifier alone: batch 1 {:.3f} ms (p95 {:.3f}), batch 4 {:.3f} ms (p95 {:.3f}). Peak RSS of the "
             "benchmark process: **{:.0f} MB** (VmHWM; includes FER2013 faces held for composing).".format(
                 cb["batch1"]["median"], cb["batch1"]["p95"], cb["batch4"]["median"], cb["batch4"]["p95"],
                 r["peak_rss_mb"]))
    L.append("")
    L.append("Targets (issues 6, 11): ≥ 30 FPS with 4 faces (p95 ≤ 33 ms detecting on every frame), classifier ≤ 1 ms "
             "per face, RSS ≤ 150 MB.")
    return L


def _detectors_section(r: Dict[str, Any]) -> List[str]:
    L = ["## Detectors side by side: Haar vs YuNet on the same composed frames", ""]
    rows = r["detectors"]
    L.append("Measured {} in one run; {} frames of 4 FER2013 test faces (100–150 px) on a textured 640×480 background, "
             "a face counts as found at IoU ≥ 0.3 with its pasted box; false positives also on {} frames without "
             "faces. Detection time: wall clock on the pinned cores.".format(r["date"], rows[0]["frames"],
                                                                             rows[0]["empty_frames"]))
    L.append("")
    L.append("| detector @ width | recall (95 % CI) | false positives (4-face / empty frames) | median IoU | "
             "detect ms median / p95 |")
    L.append("|---|---|---|---|---|")
    for d in rows:
        L.append("| {} @ {} | {}/{} = {:.1%} ({:.1%}–{:.1%}) | {} / {} | {:.2f} | {:.2f} / {:.2f} |".format(
            d["detector"], d["detect_width"], d["found"], d["faces"], d["recall"], d["recall_ci"][0],
            d["recall_ci"][1], d["false_positives"], d["fp_empty"], d["median_iou"], d["detect_ms"]["median"],
            d["detect_ms"]["p95"]))
    return L


def _alignment_section(r: Dict[str, Any]) -> List[str]:
    runs = r["alignment"]
    L = ["## Alignment from YuNet's eye landmarks: accuracy off vs on", ""]
    L.append("Measured {} with `{}` — command: `{}`. {} FER2013 test faces pasted 4 per frame (100–150 px), upright "
             "and rotated by a random ±15–30°; for the faces YuNet found, the same crops classified without and with "
             "alignment (paired bootstrap 95 % CI of the difference).".format(
                 r["date"], r["crop_model_name"], r["command"], runs[0]["n_faces"]))
    L.append("")
    L.append("| YuNet @ width | faces | found | original crops | align off (95 % CI) | align on (95 % CI) | "
             "Δ on − off (paired 95 % CI) | tilt undone (median) |")
    L.append("|---|---|---|---|---|---|---|---|")
    for a in runs:
        for c in a["conditions"]:
            e = c.get("eye_angle_error_deg")
            L.append("| {} | {} | {}/{} | {:.1%} | {:.1%} ({:.1%}–{:.1%}) | {:.1%} ({:.1%}–{:.1%}) | {:+.1%} ({:+.1%} "
                     "… {:+.1%}) | {} |".format(
                         a["detect_width"], c["condition"], c["n_found"], c["n_pasted"], c["acc_original"],
                         c["acc_off"], c["acc_off_ci"][0], c["acc_off_ci"][1], c["acc_on"], c["acc_on_ci"][0],
                         c["acc_on_ci"][1], c["delta"], c["delta_ci"][0], c["delta_ci"][1],
                         "{:.0%} (eye line off by {:.1f}°)".format(e["median_fraction_corrected"], e["median_abs"])
                         if e else "—"))
    L.append("")
    for a in runs:
        helps = all(c["delta_ci"][0] > 0 for c in a["conditions"] if c["condition"] == "rotated") and all(
            c["delta_ci"][0] > -0.02 for c in a["conditions"] if c["condition"] == "upright")
        L.append("- YuNet @ {}: decision rule (on by default only if it helps on rotated faces, CI above 0, without "
                 "costing more than 2 points on upright ones) — {}.".format(
                     a["detect_width"], "**met: turn it on** (`CropPolicy.align` default)" if helps else
                     "not met: it stays off (`--align` / `_align:=true` to use it)"))
    return L


def _crop_section(r: Dict[str, Any]) -> List[str]:
    C = []
    cp = r.get("crop_policy")
    det = cp.get("detector", "haar") if cp else "haar"
    C.append("## Crop policy: accuracy on {}-found faces vs the original crops".format(det.capitalize()
                                                                                   if det == "haar" else "YuNet"))
    C.append("")
    C.append("Measured {} with `{}` ({}) — command: `{}`.".format(r["date"], r["crop_model_name"],
                                                                 r["crop_model_note"], r["command"]))
    C.append("")
    lo, hi = cp["acc_original_found_ci"]
    C.append("{} FER2013 test faces pasted 4 per frame (100–150 px) into 640×480 frames; {} found {} of {} "
             "(recall {:.1%}). Accuracy on the original 48×48 crops: all faces {:.1%}, the faces found "
             "**{:.1%}** (95 % CI {:.1%}–{:.1%}, n={}). The same found faces, cropped from the detector's box:".format(
                 cp["n_faces"], det, cp["n_found"], cp["n_pasted"], cp["recall"], cp["acc_original_all"],
                 cp["acc_original_found"], lo, hi, cp["n_found"]))
    C.append("")
    sel = cp.get("select")
    chosen = _best(sel["policies"]) if sel else None
    where = SELECT_WHERE.get(sel.get("split", "train") if sel else "train")
    if sel:
        C.append("")
        C.append("The policy is **chosen on {}** ({} pasted, {} found by {}; {}) and reported on the test faces; "
                 "PublicTest never picks the default. Selection-split accuracy on the original crops {:.1%}."
                 .format(where[0], sel["n_pasted"], sel["n_found"], sel["detector"], where[1],
                         sel["acc_original_found"]))
    C.append("")
    head = "| margin per side | shift down | test accuracy (95 % CI) | Δ vs original crops (paired 95 % CI) |"
    C.append(head + (" {}: Δ vs original crops (selection) |".format(where[2]) if sel else ""))
    C.append("|---|---|---|---|" + ("---|" if sel else ""))
    for i, p in enumerate(cp["policies"]):
        row = "| {:+.2f} | {:+.2f} | {:.1%} ({:.1%}–{:.1%}) | {:+.1%} ({:+.1%} … {:+.1%}) |".format(
            p["margin"], p["shift_y"], p["acc"], p["acc_ci"][0], p["acc_ci"][1], p["delta_vs_original"],
            p["delta_ci"][0], p["delta_ci"][1])
        if sel:
            q = sel["policies"][i]
            mark = " **← chosen**" if q is chosen else ""
            row += " {:+.1%} ({:+.1%} … {:+.1%}){} |".format(q["delta_vs_original"], q["delta_ci"][0],
                                                           q["delta_ci"][1], mark)
        C.append(row)
    C.append("")
    if sel:
        on_test = _chosen(cp)
        C.append("Chosen on {} (ties go to the smaller change): margin {:+.2f}, shift {:+.2f}; on the "
                 "test faces it gives {:.1%} against {:.1%} on the original crops.".format(
                     where[0], chosen["margin"], chosen["shift_y"], on_test["acc"], cp["acc_original_found"]))
    else:
        best = _best(cp["policies"])
        C.append("Best on these faces (ties go to the smaller change): margin {:+.2f}, shift {:+.2f} ({:.1%} vs "
                 "{:.1%} on the original crops).".format(best["margin"], best["shift_y"], best["acc"],
                                                        cp["acc_original_found"]))
    if cp.get("against"):
        C += [""] + _against_section(cp["against"], r["crop_model_name"])
    return C


SELECT_WHERE = {  # --select-split: (where, what the accuracy there means, column head)
    "val": ("the validation slice of Training", "faces no stage trained on; the students' best epoch was chosen "
            "on their FER2013 crops, never on these composed frames", "validation faces"),
    "train": ("Training faces", "the classifier has seen these images, so their absolute accuracy is optimistic "
              "— only the differences between policies matter", "Training faces"),
}


def _against_section(a: Dict[str, Any], name: str) -> List[str]:
    C = ["### Against `{}` on the same found faces".format(a["model"]), "",
         "New = `{}`. Paired face by face (exact McNemar p; 98 % CI of new − old). \"chosen\": each bundle at the "
         "policy its own selection picked.".format(name), ""]
    parts = [("test faces", a["test"])] + ([("selection faces", a["select"])] if a.get("select") else [])
    C.append("| crop | " + " | ".join("{} (n={}): new / old, Δ [98 % CI], p".format(k, v["n"]) for k, v in parts)
             + " |")
    C.append("|---|" + "---|" * len(parts))

    def cell(x: Dict[str, Any]) -> str:
        return "{:.1%} / {:.1%}, {:+.1f} pt [{:+.1f}, {:+.1f}], {:.2g}".format(
            x["acc_new"], x["acc_old"], 100 * x["delta"], 100 * x["delta_ci98"][0], 100 * x["delta_ci98"][1],
            x["mcnemar_p"])

    def label(x: Dict[str, Any]) -> str:
        if x["crop"] == "original":
            return "original 48×48 crops"
        if x["crop"] == "chosen":
            return "**chosen** (new {:+.2f}/{:+.2f}, old {:+.2f}/{:+.2f})".format(
                x["margin"], x["shift_y"], x["margin_old"], x["shift_y_old"])
        return "margin {:+.2f}, shift {:+.2f}".format(x["margin"], x["shift_y"])

    rows = [[x for x in v["rows"]] + [v["chosen"]] for _, v in parts]
    for i, x in enumerate(rows[0]):
        cells = [cell(r[i]) for r in rows if i < len(r)]
        C.append("| {} | {} |".format(label(x), " | ".join(cells)))
    return C


def _read_sections(text: str) -> Dict[str, str]:
    """The sections of an existing report (``<!-- section:NAME -->`` markers; the older single
    ``<!-- crop-policy -->`` marker splits latency / crop policy)."""
    out = {}  # type: Dict[str, str]
    if "<!-- section:" in text:
        for part in text.split("<!-- section:")[1:]:
            name, _, body = part.partition(" -->")
            out[name.strip()] = body.strip("\n")
    elif "<!-- crop-policy -->" in text:
        lat, crop = text.split("<!-- crop-policy -->", 1)
        out["latency"], out["crop-policy"] = lat.strip("\n"), crop.strip("\n")
    return out


def write_report(path: str, r: Dict[str, Any]) -> None:
    """Write the sections measured in this run; keep the others from the existing report."""
    old = _read_sections(open(path).read()) if os.path.isfile(path) else {}
    new = {}
    if r.get("latency"):
        new["latency"] = "\n".join(_latency_section(r))
    if r.get("detectors"):
        new["detectors"] = "\n".join(_detectors_section(r))
    if r.get("alignment"):
        new["alignment"] = "\n".join(_alignment_section(r))
    if r.get("crop_policy"):
        new["crop-policy"] = "\n".join(_crop_section(r))
    merged = dict(old)
    merged.update(new)
    if "latency" not in merged:
        merged["latency"] = "\n".join(_header(r) + ["Latency: not measured in this run."])
    parts = []
    for name in SECTIONS:
        if name in merged:
            parts.append("<!-- section:{} -->\n{}\n".format(name, merged[name]))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".partial"
    with open(tmp, "w") as f:
        f.write("\n".join(parts))
    os.replace(tmp, path)


def screenshot(bundle: Any, faces: List[Any], path: str, threads: int) -> None:
    from ferry_robot.overlay import write_image

    frame = frames_with(faces, 3, 1, seed=5)[0]
    pipe = Pipeline.from_bundle(bundle, threads=threads, smooth=False)
    pipe.warmup(frame.shape)
    write_image(path, pipe.process(frame).annotated)
    print("wrote {}".format(path), file=sys.stderr)


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", help="release bundle (default: models/release/current, else a timing-only CNN)")
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--faces", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cores", type=int, default=2)
    p.add_argument("--every", type=int, nargs="+", default=[1, 2], help="detect every k frames (rows per k)")
    p.add_argument("--clock", nargs="+", default=["wall", "cpu"], choices=["wall", "cpu"],
                   help="wall-clock on the pinned cores and/or single-thread CPU time")
    p.add_argument("--detectors", nargs="+", default=["yunet", "haar"], choices=["yunet", "haar"],
                   help="detectors for the latency rows and --detection")
    p.add_argument("--detect-widths", type=int, nargs="+", default=[320, 640],
                   help="YuNet detection widths to measure (Haar always at its default 320)")
    p.add_argument("--detection", action="store_true", help="Haar vs YuNet recall / false positives / time")
    p.add_argument("--detection-frames", type=int, default=60, help="composed 4-face frames for --detection")
    p.add_argument("--crop-policy", action="store_true", help="run the crop-policy accuracy comparison")
    p.add_argument("--crop-detector", default="haar", choices=["yunet", "haar"], help="detector for --crop-policy")
    p.add_argument("--alignment", action="store_true", help="alignment off vs on, upright and rotated faces")
    p.add_argument("--crop-model", help="trained bundle for --crop-policy, --alignment and --screenshot (default: "
                   "--model)")
    p.add_argument("--skip-latency", action="store_true", help="keep the latency section of an existing report")
    p.add_argument("--per-class", type=int, default=150, help="FER2013 test faces per class for --crop-policy and "
                   "--alignment")
    p.add_argument("--select-split", default="val", choices=["val", "train"],
                   help="faces the crop policy is chosen on: the validation slice of Training that every stage holds "
                   "out (default), or any Training faces (seen in training; the rule before 2026-12-18)")
    p.add_argument("--json-out", help="also write the report as JSON (what --against reads)")
    p.add_argument("--against", metavar="JSON", help="an earlier --crop-policy --json-out report of another bundle: "
                   "pair this run's crops with it face by face (same --per-class, --crop-detector, --select-split)")
    p.add_argument("--margins", type=float, nargs="+", default=[-0.1, -0.05, 0.0, 0.05, 0.1, 0.2])
    p.add_argument("--shifts", type=float, nargs="+", default=[0.0, 0.05])
    p.add_argument("--screenshot", metavar="PNG", help="also render an overlay of a composed frame to PNG")
    p.add_argument("--out", default=os.path.join(REPO, "docs", "bench", "robot.md"))
    p.add_argument("--load-note", default="", help="what else ran on the machine (goes into the report)")
    args = p.parse_args(argv)
    old_report = None  # type: Optional[Dict[str, Any]]
    if args.against:  # read before anything is measured: a bad file fails in a second, not after the run
        if not args.crop_policy:
            p.error("--against pairs crop-policy runs: add --crop-policy")
        try:
            with open(args.against) as f:
                old_report = json.load(f)
        except (OSError, ValueError) as e:
            p.error("--against {}: {} (write one with --crop-policy --json-out)".format(args.against, e))
        if not (old_report or {}).get("crop_policy"):
            p.error("--against {}: no crop-policy run in it (write one with --crop-policy --json-out)".format(
                args.against))
    root = fer_dir()
    if root is None:
        print("error: set FER2013_DIR to the FER2013 folder (frames are composed from its test faces)",
              file=sys.stderr)
        return 2
    allowed = sorted(os.sched_getaffinity(0))
    cores = allowed[:args.cores]
    os.sched_setaffinity(0, cores)
    cv2.setNumThreads(args.cores)
    tmp = tempfile.mkdtemp(prefix="ferry-bench-")
    model, timing_only = resolve_model(args.model, tmp)
    bundle = load_bundle(model)
    pool = detectable_faces(load_faces(root, "test", per_class=10, seed=2), need=30)
    import onnxruntime

    report = {"date": datetime.date.today().isoformat(), "command": " ".join(["python"] + sys.argv),
              "cpu": cpu_info(), "cores": cores, "threads": args.threads, "cv2_threads": cv2.getNumThreads(),
              "python": platform.python_version(), "onnxruntime": onnxruntime.__version__, "opencv": cv2.__version__,
              "numpy": np.__version__, "model": model, "model_name": bundle.name, "timing_only": timing_only,
              "frames": args.frames, "warmup": args.warmup,
              "load_note": args.load_note or "os.getloadavg() at start {}".format(
                  ", ".join("{:.2f}".format(v) for v in os.getloadavg()))}
    configs = []  # type: List[Tuple[str, Optional[int]]]
    for d in args.detectors:
        configs += [(d, w) for w in args.detect_widths] if d == "yunet" else [(d, None)]
    report["latency"] = []
    for clock in ([] if args.skip_latency else args.clock):
        for name, width in configs:
            for every in args.every:
                report["latency"] += bench_latency(bundle, pool, args.faces, args.frames, args.warmup, args.threads,
                                                   every, clock, name, width)
    if not args.skip_latency:
        report["classifier_only"] = bench_classifier(bundle, args.threads)
    if args.detection:
        report["detectors"] = bench_detectors(root, configs, args.detection_frames)
    crop_bundle, crop_timing_only = (load_bundle(args.crop_model), False) if args.crop_model else (bundle,
                                                                                                   timing_only)
    report["crop_model_name"] = crop_bundle.name
    m = crop_bundle.manifest.get("metrics", {})
    tta = (crop_bundle.manifest.get("tta") or {}).get("mode", "none")
    report["crop_model_note"] = ("PublicTest {:.2%} [98 % CI {:.2%}, {:.2%}] n={} per its manifest, TTA {}".format(
        m["accuracy"], m["ci98_low"], m["ci98_high"], m["n"], tta) if "ci98_low" in m else
        json.dumps(m)[:200])
    for flag, key in ((args.crop_policy, "crop_policy"), (args.alignment, "alignment")):
        if flag and crop_timing_only:
            report[key + "_note"] = "the timing-only model is untrained; pass --crop-model with a trained bundle"
            print("{}: skipped — {}".format(key, report[key + "_note"]), file=sys.stderr)
    if args.crop_policy and not crop_timing_only:
        pols = [CropPolicy(margin=m, shift_y=s) for s in args.shifts for m in args.margins]
        # choose on --select-split faces, report on PublicTest: the test split never picks the runtime's default
        select = crop_policy(crop_bundle, root, args.per_class, pols, args.threads, args.crop_detector,
                             args.select_split)
        report["crop_policy"] = crop_policy(crop_bundle, root, args.per_class, pols, args.threads,
                                            args.crop_detector, "test")
        report["crop_policy"]["select"] = select
        if old_report is not None:
            report["crop_policy"]["against"] = against(report, old_report)
    if args.alignment and not crop_timing_only:  # YuNet's landmarks are finer at a larger detection width
        report["alignment"] = [alignment(crop_bundle, root, args.per_class, args.threads, w)
                               for w in args.detect_widths]
    if args.screenshot:
        screenshot(crop_bundle, pool, args.screenshot, args.threads)
    report["peak_rss_mb"] = peak_rss_mb()
    write_report(args.out, report)
    if args.json_out:
        with atomic_path(args.json_out) as tmp:
            tmp.write_text(json.dumps(report, indent=1, default=float))
        print("wrote {}".format(args.json_out), file=sys.stderr)
    print(json.dumps(report, default=float))
    print("wrote {}".format(args.out), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
