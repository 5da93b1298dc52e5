"""Cached KD vs online KD vs plain student training: epoch time and images/s, side by side in one run.

python benchmarks/bench_kd.py --data ../shared/data/fer2013 [--n 4096] [--threads 1]
The teacher is the reference teacher's architecture (fer_vgg widths 32-256, 1.17M params); its weights do not
matter for timing, so a checkpoint is optional (--teacher).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the stages run from the checkout

import numpy as np
import torch

from ferry import data as fdata
from ferry_robot.preprocess import Preprocess
from models import checkpoint, registry
from models.artifact import Artifact
from optimize import augment, trainer
from optimize.kd import LogitCache, online_loss_fn
from ferry.hostinfo import hardware


def _teacher(tmp: Path, path: str | None) -> Artifact:
    if path:
        return Artifact.load(path)
    torch.manual_seed(0)
    m = registry.build("fer_vgg", widths=(32, 64, 128, 256), depth=2)
    f = checkpoint.save_model(tmp / "t.safetensors", m, {
        "arch": "fer_vgg", "model_kwargs": {"widths": [32, 64, 128, 256], "depth": 2}, "num_classes": 7,
        "in_chans": 1, "preprocessing": Preprocess().to_dict()})
    a = Artifact.create(name="bench-teacher", stage="teacher", path=f, config={}, preprocessing={})
    a.save()
    return a


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", required=True)
    ap.add_argument("--teacher")
    ap.add_argument("--n", type=int, default=4096, help="training images used")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--epochs", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    d = fdata.load(args.data).split("Training")
    x, y = d.images[: args.n], d.labels[: args.n]
    pre = Preprocess()
    aug = augment.AugConfig()
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        teacher = _teacher(tmp, args.teacher)
        t = time.perf_counter()
        cache = LogitCache.build([teacher], x, d.content_hash, aug, 0, args.epochs, tmp / "cache")
        rows["cache_build"] = {"s": time.perf_counter() - t, "epochs": args.epochs,
                               "img_per_s": args.epochs * len(x) / (time.perf_counter() - t)}
        modes = {"plain": (None, None), "online_kd": (online_loss_fn([teacher], x, 4.0, 0.9), None),
                 "cached_kd": (cache.loss_fn(4.0, 0.9), cache.params)}
        for name, (loss_fn, params_fn) in modes.items():
            torch.manual_seed(0)
            m = registry.build("fer_vgg", widths=(16, 32, 64, 128), depth=2)
            cfg = trainer.LoopConfig(epochs=args.epochs, batch_size=128, threads=args.threads, patience=100)
            st = trainer.fit(m, x, y, x[:0], y[:0], pre, cfg, aug, tmp / name, loss_fn=loss_fn, params_fn=params_fn,
                             fingerprint={"m": name}, desc=name)
            ep = [h["epoch_s"] for h in st.history]
            rows[name] = {"epoch_s_median": float(np.median(ep)), "img_per_s": len(x) / float(np.median(ep))}
    print(json.dumps({"n": len(x), "threads": args.threads, "hardware": hardware(), **rows}, indent=1))


if __name__ == "__main__":
    main()
