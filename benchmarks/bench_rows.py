"""Are the augmentation rows the same bits under every MKL code path? (the cross-host cache bug of 2026-12-22)

For the release chain's KD cache (``recipes/fer2013_ens_context_long.toml``: its aug and seed, FER2013's 25,523
training faces), draws epoch ``--epoch``'s rows in a fresh process per ``MKL_CBWR`` setting, once with the
reproducible math (``augment.EXACT_MATH``) and once with the host's MKL (``augment.HOST_MATH``, the rows before
2026-12-22), and prints their sha256 beside the hash the committed cache was built with (its record's
``metrics.rekey.from_rows_sha256``: the AVX2 EPYC's). ::

    python benchmarks/bench_rows.py [--epoch 0] [--modes default,COMPATIBLE,AVX2,SSE4_2]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CHILD = """
import hashlib, json, sys, torch
from optimize import augment, kd, rekey
meta, n, epoch = json.loads(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
aug = rekey.aug_from_meta(meta["aug"])
rows = {}
for name, m in (("exact", augment.EXACT_MATH), ("host", augment.HOST_MATH)):
    rows[name] = augment.sample_params(n, aug, augment.epoch_generator(int(meta["seed"]) + kd.SEED_OFFSET, epoch), m)
diff = (rows["exact"] != rows["host"]).any(1)
side = [augment.EW, augment.EH]
print(json.dumps({"exact": kd._rows_hash(rows["exact"]), "host": kd._rows_hash(rows["host"]),
                  "rows_differing": int(diff.sum()), "host_ulps": rekey._ulp_distance(rows["exact"][:, side],
                                                                                        rows["host"][:, side]),
                  "capability": torch.backends.cpu.get_cpu_capability()}))
"""


def main(argv: list[str] | None = None) -> int:
    from ferry.hostinfo import cpu_model_and_flags, isa

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=REPO / "models/reference/logits")
    ap.add_argument("--epoch", type=int, default=0)
    ap.add_argument("--modes", default="default,COMPATIBLE,AVX2,SSE4_2", help="MKL_CBWR values (default: unset)")
    args = ap.parse_args(argv)
    member = sorted((args.cache / "members").glob("*/meta.json"))[0].parent
    meta = json.loads((member / "meta.json").read_text())
    rec = json.loads((member / f"epoch_{args.epoch:04d}.safetensors.artifact.json").read_text())
    built = rec["metrics"].get("rekey", {}).get("from_rows_sha256", rec["metrics"]["rows_sha256"])
    model, _ = cpu_model_and_flags()
    print(f"CPU: {model}; ISA: {' '.join(isa())}; rows of epoch {args.epoch}, n = {meta['n']}")
    print(f"committed cache built with rows {built[:12]}… (rekeyed to {rec['metrics']['rows_sha256'][:12]}…)\n")
    print("| MKL_CBWR | torch capability | reproducible rows | host-MKL rows (old code) | rows differing | max ulps |")
    print("|---|---|---|---|---|---|")
    for mode in args.modes.split(","):
        env = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"} | {"PYTHONPATH": str(REPO)}
        if mode != "default":
            env["MKL_CBWR"] = mode
        out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(meta), str(meta["n"]), str(args.epoch)],
                             cwd=REPO, env=env, capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"| {mode} | {r['capability']} | {r['exact'][:12]}… | {r['host'][:12]}…"
              f"{' (= builder)' if r['host'] == built else ''} | {r['rows_differing']} | {r['host_ulps']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
