"""How the robot frames a face: YuNet on FER2013 Training faces pasted into 640x480 frames, and the crop the runtime's
crop policy takes from each detector box, expressed as the training augmentation that would produce it.

python benchmarks/bench_framing.py --data ../shared/data/fer2013 [--per-class 150] [--detect-width 320]
    [--margin 0.0] [--shift-y 0.0] [--out docs/bench/framing.json] [--md docs/bench/framing.md]

For each pasted face (its box P: the whole 48x48 FER crop scaled to side s) that YuNet finds, the crop region C =
``CropPolicy.region(yunet box)`` is compared with P: relative scale k = C_side / s and centre offset (dx, dy) = (C
centre - P centre) / s. The classifier then sees the FER crop resampled exactly as ``optimize.augment.apply`` does
with SCALE = 1/k, TX = -dx, TY = -dy, so the table says how far the robot's framing lies from what training showed
(``[aug]`` zoom and shift: uniform in 1 ± zoom and ± shift). The samples go to the JSON so a training augmentation
can draw from them. Training faces, not test faces: the framing is chosen on them.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
from typing import Any, Dict, List

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from ferry import hostinfo  # noqa: E402
from ferry_robot.compose import compose_frame, load_faces  # noqa: E402
from ferry_robot.crop import CropPolicy  # noqa: E402
from ferry_robot.detect import DetectConfig, iou, make_detector  # noqa: E402


def framing(root: str, per_class: int, detect_width: int, policy: CropPolicy, seed: int = 5) -> Dict[str, Any]:
    faces = load_faces(root, "train", per_class=per_class, seed=seed)
    det = make_detector(DetectConfig(detector="yunet", detect_width=detect_width))
    rng = np.random.RandomState(seed)
    order = rng.permutation(len(faces))
    rows: List[List[float]] = []
    pasted = 0
    for k in range(0, len(order) - 3, 4):
        frame, gt = compose_frame([faces[i][0] for i in order[k:k + 4]], rng, side=(100, 150))
        found = det.detect(frame)
        pasted += len(gt)
        used = set()
        for (px, py, s, _), g in zip(gt, gt):
            best = max(range(len(found)), key=lambda j: iou(g, found[j]), default=None)
            if best is None or best in used or iou(g, found[best]) <= 0.3:
                continue
            used.add(best)
            cx, cy, cw, ch = policy.region(found[best])
            kk = cw / float(s)
            dx = (cx + cw / 2.0 - (px + s / 2.0)) / s
            dy = (cy + ch / 2.0 - (py + s / 2.0)) / s
            rows.append([kk, dx, dy])
    a = np.array(rows) if rows else np.zeros((0, 3))
    scale_aug, tx, ty = 1.0 / a[:, 0], -a[:, 1], -a[:, 2]

    def dist(v: np.ndarray) -> Dict[str, float]:
        return {"mean": float(v.mean()), "sd": float(v.std()), "p5": float(np.percentile(v, 5)),
                "p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95))}

    return {"n_pasted": pasted, "n_found": len(rows), "recall": len(rows) / max(1, pasted),
            "detect_width": detect_width, "policy": {"margin": policy.margin, "shift_y": policy.shift_y},
            "crop_scale_k": dist(a[:, 0]), "dx": dist(a[:, 1]), "dy": dist(a[:, 2]),
            "as_aug": {"SCALE": dist(scale_aug), "TX": dist(tx), "TY": dist(ty)},
            "samples_k_dx_dy": [[round(float(x), 4) for x in r] for r in rows]}


def inside(res: Dict[str, Any], zoom: float, shift: float) -> float:
    a = np.array(res["samples_k_dx_dy"])
    s, tx, ty = 1.0 / a[:, 0], -a[:, 1], -a[:, 2]
    ok = (np.abs(s - 1) <= zoom) & (np.abs(tx) <= shift) & (np.abs(ty) <= shift)
    return float(ok.mean())


def main(argv: List[str] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--per-class", type=int, default=150)
    ap.add_argument("--detect-width", type=int, default=320)
    ap.add_argument("--margin", type=float, default=0.0)
    ap.add_argument("--shift-y", type=float, default=0.0)
    ap.add_argument("--zoom", type=float, default=0.15, help="the recipe's [aug] zoom, for the coverage figure")
    ap.add_argument("--shift", type=float, default=0.12, help="the recipe's [aug] shift")
    ap.add_argument("--out", default="")
    ap.add_argument("--md", default="")
    args = ap.parse_args(argv)
    res = framing(args.data, args.per_class, args.detect_width, CropPolicy(margin=args.margin, shift_y=args.shift_y))
    res["covered_by_aug"] = inside(res, args.zoom, args.shift)
    cpu, flags = hostinfo.cpu_model_and_flags()
    res["host"] = f"{cpu}; ISA {', '.join(hostinfo.isa(flags))}"
    res["date"] = datetime.date.today().isoformat()
    res["command"] = "python benchmarks/bench_framing.py " + " ".join(sys.argv[1:] if argv is None else argv)
    summary = {k: v for k, v in res.items() if k != "samples_k_dx_dy"}
    print(json.dumps(summary, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f)
    if args.md:
        g = res["as_aug"]
        lines = [f"# Robot framing: YuNet crops as training augmentation", "",
                 f"Generated by `{res['command']}` on {res['date']} ({res['host']}).", "",
                 f"{res['n_found']} of {res['n_pasted']} FER2013 Training faces found (recall {res['recall']:.1%}), "
                 f"YuNet @ {res['detect_width']} px, crop policy margin {args.margin:+.2f}, shift {args.shift_y:+.2f}.",
                 "", "| equivalent aug | mean | sd | p5 | p50 | p95 |", "|---|---|---|---|---|---|"]
        for k, d in g.items():
            lines.append(f"| {k} | {d['mean']:+.3f} | {d['sd']:.3f} | {d['p5']:+.3f} | {d['p50']:+.3f} | "
                         f"{d['p95']:+.3f} |")
        lines += ["", f"Share of robot crops inside the training augmentation's support (zoom ±{args.zoom}, shift "
                      f"±{args.shift}): **{res['covered_by_aug']:.1%}**.", ""]
        with open(args.md, "w") as f:
            f.write("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
