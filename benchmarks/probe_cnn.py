"""A throwaway FER2013 probe classifier, exported as a ferry.release/1 bundle (NOT a release).

It exists so that bench_robot.py's crop-policy comparison and the overlay screenshot can run before the pipeline has
produced a release bundle: a ~0.3M-parameter CNN trained for a few epochs on FER2013's train folder with the
default preprocessing contract (48x48 gray). Rerun the comparison with the real bundle once it exists.

    nice -n 15 .venv/bin/python benchmarks/probe_cnn.py --out /tmp/ferry_probe_bundle --epochs 4 --threads 1
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ferry_robot import LABELS
from ferry_robot.compose import load_faces
from ferry_robot.preprocess import Preprocess


def net() -> nn.Module:
    def block(i: int, o: int) -> nn.Module:
        return nn.Sequential(nn.Conv2d(i, o, 3, padding=1, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True),
                             nn.Conv2d(o, o, 3, padding=1, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True),
                             nn.MaxPool2d(2))
    return nn.Sequential(block(1, 32), block(32, 64), block(64, 128), nn.AdaptiveAvgPool2d(1), nn.Flatten(),
                         nn.Dropout(0.3), nn.Linear(128, len(LABELS)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default=os.environ.get("FER2013_DIR", "../shared/data/fer2013"))
    p.add_argument("--out", required=True)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    pre = Preprocess()
    train = load_faces(args.data, "train")
    test = load_faces(args.data, "test")
    x = pre([f[0] for f in train])
    y = torch.tensor([f[1] for f in train])
    xt, yt = torch.from_numpy(pre([f[0] for f in test])), np.array([f[1] for f in test])
    model = net()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    steps = args.epochs * (len(x) // 128)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=steps)
    rng = np.random.RandomState(args.seed)
    t0 = time.time()
    for ep in range(args.epochs):
        model.train()
        order = rng.permutation(len(x))
        for i in range(len(x) // 128):
            idx = order[i * 128:(i + 1) * 128]
            xb = torch.from_numpy(x[idx])
            if rng.rand() < 0.5:
                xb = xb.flip(3)
            dx, dy = rng.randint(-2, 3, size=2)
            xb = torch.roll(xb, shifts=(int(dy), int(dx)), dims=(2, 3))
            loss = nn.functional.cross_entropy(model(xb), y[idx], label_smoothing=0.1)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        model.eval()
        with torch.no_grad():
            acc = float((torch.cat([model(xt[i:i + 512]) for i in range(0, len(xt), 512)]).argmax(1).numpy()
                         == yt).mean())
        print("epoch {}/{}: loss {:.3f}, test acc {:.3f} (n={}), {:.0f} s".format(ep + 1, args.epochs, loss.item(),
                                                                                   acc, len(yt), time.time() - t0),
              flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(model, torch.zeros(1, 1, 48, 48), str(out / "model.onnx"), input_names=["input"],
                      output_names=["logits"], dynamic_axes={"input": {0: "batch"}, "logits": {0: "batch"}},
                      opset_version=17, dynamo=False)
    data = (out / "model.onnx").read_bytes()
    manifest = {"format": "ferry.release/1", "name": "probe-cnn-not-a-release",
                "model": {"file": "model.onnx", "sha256": hashlib.sha256(data).hexdigest(), "size_bytes": len(data)},
                "input": pre.to_manifest("input"), "output": {"name": "logits", "kind": "logits"},
                "labels": list(LABELS), "metrics": {"test_accuracy": acc, "n_test": int(len(yt)),
                                                    "epochs": args.epochs, "note": "throwaway probe, fp32"},
                "profile": {}, "lineage": []}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    print("wrote {} (test acc {:.3f})".format(out, acc))


if __name__ == "__main__":
    main()
