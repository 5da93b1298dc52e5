"""A ConvNeXt-XLarge teacher (random init: this checks scale, not accuracy) through FKD logit caching.

python benchmarks/bench_xlarge_cache.py --n 256 [--size 64] [--threads 2]
Reports parameters, wall time, images/s and the process's peak RSS (must stay within the machine's 24 GB).
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the stages run from the checkout

import numpy as np
import torch

from ferry_robot.preprocess import Preprocess
from models import checkpoint, registry
from models.artifact import Artifact
from optimize import augment
from optimize.kd import LogitCache, TeacherSignal
from ferry.hostinfo import hardware


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--arch", default="convnext_xlarge")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    pre = Preprocess(size=(args.size, args.size), color="gray3", interpolation="linear", mean=(0.5,) * 3,
                     std=(0.25,) * 3)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        model = registry.build(args.arch, in_chans=3)
        params = registry.count_params(model)
        f = checkpoint.save_model(tmp / "xl.safetensors", model, {
            "arch": args.arch, "model_kwargs": {}, "num_classes": 7, "in_chans": 3, "preprocessing": pre.to_dict()})
        del model
        art = Artifact.create(name=args.arch, stage="teacher", path=f, config={}, preprocessing=pre.to_dict())
        art.save()
        build_s = time.perf_counter() - t0
        x = np.random.default_rng(0).integers(0, 256, (args.n, 48, 48), dtype=np.uint8)
        t = time.perf_counter()
        cache = LogitCache.build(TeacherSignal.of([art]), x, augment.AugConfig(), 0, 1, tmp / "cache",
                                 threads=args.threads)
        cache_s = time.perf_counter() - t
        assert cache.logits(0).shape == (args.n, 7) and torch.isfinite(cache.logits(0)).all()
        print(json.dumps({"arch": args.arch, "params": params, "checkpoint_bytes": f.stat().st_size,
                          "input": [3, args.size, args.size], "n": args.n, "build_and_save_s": build_s,
                          "cache_s": cache_s, "img_per_s": args.n / cache_s, "peak_rss_mb": peak_rss_mb(),
                          "threads": args.threads, "hardware": hardware()}, indent=1))


if __name__ == "__main__":
    main()
