"""The teacher-logit cache's runners side by side: throughput per member (augmented views/s) and parity against
torch fp32 on the validation slice, so the cache is built with the fastest runner whose logits match.

python benchmarks/bench_teacher_cache.py --card models/reference/teachers3.fer2013.ensemble.json \
    --data ../shared/data/fer2013 [--n 2834] [--tta flip] [--threads 2] [--out docs/bench/teacher_cache.json]

Runners: torch fp32, torch bf16 autocast (AMX-BF16 hosts), ONNX Runtime fp32. Parity rows: max and mean
|Δlogit| and top-1 agreement per member and for the ensemble signal (merge "prob"), on the validation slice
augmented as cached epoch 0. The host's CPU model and ISA flags are recorded beside the figures.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the stages run from the checkout

import torch

from ferry.hostinfo import hardware
from ferry.splits import DataConfig, prepare_source
from optimize import augment
from optimize.kd import _params, _Runner, TeacherSignal, parity


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--card", default="models/reference/teachers3.fer2013.ensemble.json")
    ap.add_argument("--data", required=True)
    ap.add_argument("--n", type=int, default=0, help="validation faces (0 = all)")
    ap.add_argument("--tta", default="flip")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    sig = TeacherSignal.from_card(args.card, args.tta)
    data = sig.members[0].config.get("data", {})
    cfg = DataConfig(source=args.data, **{k: data[k] for k in ("val_fraction", "drop_leaked", "drop_blank",
                                                                "drop_conflicts", "seed") if k in data})
    faces = prepare_source(cfg).val_x
    faces = faces[:args.n] if args.n else faces
    aug = augment.AugConfig(rotation=15.0, shift=0.12, zoom=0.15, flip=True, brightness=0.2, contrast=0.3,
                            erase_p=0.5)
    params = _params(len(faces), aug, 0, 0)
    out = {"host": hardware(), "n": int(len(faces)), "tta": args.tta, "card": args.card, "throughput": [],
           "parity": []}
    with tempfile.TemporaryDirectory() as tmp:
        for runner, bf16 in (("torch", False), ("torch", True), ("onnx", False)):
            for m, t in zip(sig.members, sig.tta):
                r = _Runner(m, t, runner, bf16, Path(tmp), args.threads)
                r.logits(faces[:256], params[:256])  # warm-up
                t0 = time.perf_counter()
                r.logits(faces, params)
                dt = time.perf_counter() - t0
                row = {"member": m.name, "runner": runner, "bf16": bf16, "faces_per_s": len(faces) / dt,
                       "views_per_s": len(faces) * (2 if t == "flip" else 10 if t == "tencrop" else 1) / dt}
                out["throughput"].append(row)
                print(json.dumps(row), flush=True)
        for runner, bf16 in (("torch", True), ("onnx", False)):
            p = parity(sig, faces, runner, bf16, aug, work_dir=Path(tmp), threads=args.threads)
            out["parity"].append(p)
            print(json.dumps(p), flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
