"""Cold and warm load of a FER2013 folder through ferry's cache (a fresh cache dir each run)."""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time

from ferry import data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", required=True)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cold, warm = [], []
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory() as cache:
            t = time.perf_counter()
            d = data.load_folder(args.data, cache_dir=cache, progress=False)
            cold.append(time.perf_counter() - t)
            t = time.perf_counter()
            data.load_folder(args.data, cache_dir=cache, progress=False)
            warm.append(time.perf_counter() - t)
    print(json.dumps({"images": len(d), "cold_s": cold, "warm_s": warm, "cold_median_s": statistics.median(cold),
                      "warm_median_s": statistics.median(warm), "python": platform.python_version()}))


if __name__ == "__main__":
    main()
