"""``python -m pipeline.rekey CACHE_DIR --recipe RECIPE``: carry a teacher-logit cache from before the augmentation rows
were bit-reproducible (2026-12-22) over to them — ``optimize.rekey`` does the work and says how; this command adds the
recipe's teacher and faces, which recompute the few faces whose erased pixels may differ.

    FER2013_DIR=../shared/data/fer2013 python -m pipeline.rekey models/reference/logits \
        --recipe recipes/fer2013_ens_context_long.toml          # --dry-run to only report
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import torch

from optimize import kd, rekey
from pipeline.run import load_recipe

log = logging.getLogger(__name__)


def recipe_recompute(recipe: str | Path, data: str | None = None, threads: int = 0) -> rekey.Recompute:
    """Recompute faces' logits with the teacher of ``recipe`` (its distill stage: the ensemble card, TTA, runner)
    on its faces; a member folder whose meta names another member, faces or runner is refused."""
    from ferry.splits import prepare_source
    from optimize.distill import teacher_signal

    r = load_recipe(recipe)
    d = (r.with_data(data) if data else r).distill
    signal = teacher_signal(None if d.teacher else r.teacher_checkpoint or None, d)
    source = prepare_source(d.data).train_x
    src_hash = kd.source_hash(source)
    runners: dict[str, kd._Runner] = {}

    def fn(member_dir: Path, idx: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        meta = json.loads((member_dir / "meta.json").read_text())
        if meta["source_hash"] != src_hash:
            raise rekey.RekeyError(f"{member_dir}: its faces (source_hash {meta['source_hash'][:12]}…) are not "
                                   f"{recipe}'s ({src_hash[:12]}…); point --data or FER2013_DIR at the cache's "
                                   "dataset")
        for m, t in zip(signal.members, signal.tta):
            if m.sha256 == meta["member"] and t == meta["tta"]:
                break
        else:
            raise rekey.RekeyError(f"{member_dir}: member {meta['name']} (tta {meta['tta']}) is not in {recipe}'s "
                                   "teacher")
        runner, bf16 = meta["runner"].split("-")[0], meta["runner"].endswith("-bf16")
        if "@" in meta["runner"] or runner not in kd.RUNNERS:
            raise rekey.RekeyError(f"{member_dir}: runner {meta['runner']} cannot be rerun on this CPU")
        if member_dir.name not in runners:
            runners[member_dir.name] = kd._Runner(m, t, runner, bf16, member_dir.parent.parent / "onnx", threads)
        return runners[member_dir.name].logits(source[idx.numpy()], rows)

    return fn


def main(argv: list[str] | None = None) -> int:
    from ferry import config as cfgio

    ap = argparse.ArgumentParser(prog="python -m pipeline.rekey", description=rekey.__doc__.splitlines()[0])
    ap.add_argument("cache_dir", type=Path, help="a teacher-logit cache, e.g. models/reference/logits")
    ap.add_argument("--ulps", type=int, default=4, help="how far (float32 steps) the old rows' box sides may lie "
                                                        "from the exact ones (MKL's exp and sqrt: within 1 each)")
    ap.add_argument("--recipe", help="the recipe whose distill stage built the cache (its teacher recomputes the "
                                     "few faces whose erased pixels may differ)")
    ap.add_argument("--data", help="FER2013 folder or CSV of the recipe (default: $FER2013_DIR)")
    ap.add_argument("--dry-run", action="store_true", help="report what would be re-keyed; change nothing")
    args = ap.parse_args(argv)
    cfgio.setup_logging()
    if not 1 <= args.ulps <= 1 << 20:
        ap.error("--ulps must be in [1, 2**20]")
    try:
        recompute = recipe_recompute(args.recipe, args.data) if args.recipe else None
        results = rekey.rekey(args.cache_dir, args.ulps, recompute, args.dry_run)
    except (rekey.RekeyError, ValueError, OSError) as e:
        log.error("rekey: %s", e)
        return 2
    counts: dict[str, int] = {}
    for r in results:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    faces = sum(len(r["faces"]) for r in results if r["status"] in ("rekeyed", "would-rekey"))
    print(f"rekey {args.cache_dir}: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
          + f"; {faces} faces' logits {'to be ' if args.dry_run else ''}recomputed, the rest kept")
    return 1 if counts.get("refused") else 0


if __name__ == "__main__":
    sys.exit(main())
