"""Short KD trials over one teacher cache: merge (prob | logit), temperature and alpha, chosen on the validation slice.

python benchmarks/bench_kd_grid.py --recipe recipes/fer2013_ens.toml --data ../shared/data/fer2013 \
    [--epochs 8] [--grid merge=prob,logit temperature=2,4 alpha=0.5,0.9] [--out-root artifacts/kd_grid] \
    [--json-out docs/bench/kd_grid.json] [--md-out docs/bench/kd_grid.md] [--set distill.cache_epochs=5 ...] \
    [--baseline merge=prob temperature=4] [--report-only]

Every trial is the recipe's distill stage with ``distill.<key>=<value>`` overrides, ``distill.loop.epochs`` set to
``--epochs``, the ``--set`` overrides every trial shares, and its own out_dir, so trials resume where a killed run
stopped and read the teacher cache the recipe built (the cache is keyed on the source faces and the augmentation,
never on merge, T or alpha). The grid is full factorial; each trial is reported (also the ones that lose) with its
validation accuracy (the choice), its best epoch, its cost, and PublicTest accuracy for information only. Each trial's
best student is then paired with the baseline trial (default: the recipe's own settings) on the same validation faces
(McNemar), and so is the recipe's start checkpoint, so a short grid says whether its differences are more than noise.
``--report-only`` redoes the paired tests and the table from the JSON of finished trials. Run it with the 2 cores to
itself.
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Dict, List

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from ferry import hostinfo, stats  # noqa: E402
from ferry.io import write_bytes_atomic, write_json_atomic  # noqa: E402
from ferry.splits import prepare_source, resize_all  # noqa: E402
from ferry_robot.preprocess import Preprocess  # noqa: E402
from models import checkpoint  # noqa: E402
from optimize import trainer  # noqa: E402
from pipeline import run as pipeline  # noqa: E402


def parse_grid(items: List[str]) -> Dict[str, List[str]]:
    grid: Dict[str, List[str]] = {}
    for item in items:
        key, sep, values = item.partition("=")
        if not sep or not key or not values:
            raise SystemExit(f"--grid {item!r}: write KEY=V1,V2 (e.g. merge=prob,logit)")
        grid[key.strip()] = [v.strip() for v in values.split(",") if v.strip()]
    return grid


def trials(grid: Dict[str, List[str]]) -> List[Dict[str, str]]:
    keys = list(grid)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(grid[k] for k in keys))]


def tag(trial: Dict[str, str]) -> str:
    return "_".join(f"{k}{v}" for k, v in trial.items()).replace(".", "p")


def _recipe(recipe_path: str, data: str | None, overrides: List[str]) -> Any:
    recipe = pipeline.load_recipe(recipe_path, overrides)
    return recipe.with_data(data) if data else recipe


def run_trial(recipe_path: str, data: str | None, trial: Dict[str, str], epochs: int, out_root: Path,
              shared: List[str] = ()) -> Dict[str, Any]:
    out = out_root / tag(trial)
    overrides = list(shared) + [f"distill.{k}={v}" for k, v in trial.items()]
    overrides += [f"distill.loop.epochs={epochs}", f'out_dir="{out}"', 'stages=["distill"]']
    recipe = _recipe(recipe_path, data, overrides)
    t0 = time.time()
    art = pipeline.run(recipe)["distill"]
    m = art.metrics
    return {"trial": trial, "out_dir": str(out), "val_acc": m["val_acc"], "best_epoch": m["best_epoch"],
            "epochs_run": m["epochs_run"], "train_wall_s": m.get("train_wall_s"), "wall_s": time.time() - t0,
            "test_accuracy": m.get("test", {}).get("accuracy"), "sha256": art.sha256, "checkpoint": str(art.path)}


def _same(value: str, ref: Any) -> bool:
    try:
        return float(value) == float(ref)
    except (TypeError, ValueError):
        return str(value) == str(ref)


def baseline_of(res: Dict[str, Any], recipe: Any, baseline: Dict[str, str] | None) -> Dict[str, Any]:
    """The trial the others are paired with: ``baseline``, else the one with the recipe's own settings."""
    want = baseline or {k: getattr(recipe.distill, k) for k in res["keys"]}
    for r in res["trials"]:
        if all(_same(r["trial"][k], want[k]) for k in res["keys"]):
            return r
    raise SystemExit(f"--baseline {want}: no finished trial has these settings; name one of "
                     f"{[r['trial'] for r in res['trials']]}")


def paired_on_val(res: Dict[str, Any], recipe_path: str, data: str | None,
                  baseline: Dict[str, str] | None = None) -> None:
    """Each trial's best student, and the recipe's start checkpoint, against the baseline trial on the same
    validation faces (exact McNemar; diff = row - baseline). Adds ``paired`` to each trial and ``start`` to res."""
    recipe = _recipe(recipe_path, data, list(res.get("overrides") or []))
    base = baseline_of(res, recipe, baseline)
    source = prepare_source(recipe.distill.data)

    def correct(path: str) -> np.ndarray:
        model, card = checkpoint.load_model(path)
        model.eval()
        pre = Preprocess.from_dict(card["preprocessing"])
        return trainer.predict_logits(model, resize_all(source.val_x, pre), pre).argmax(1) == source.val_y

    ref = correct(base["checkpoint"])
    res["baseline"], res["n_val"] = base["trial"], int(len(ref))
    for r in res["trials"]:
        r["paired"] = stats.paired_test(ref, correct(r["checkpoint"])).to_dict()
    if recipe.distill.init_checkpoint:
        start = correct(recipe.distill.init_checkpoint)
        res["start"] = {"checkpoint": recipe.distill.init_checkpoint, "val_acc": float(start.mean()),
                        "paired": stats.paired_test(ref, start).to_dict()}


def _paired_cells(p: Dict[str, Any] | None) -> str:
    if not p:
        return "— | —"
    return (f"{p['diff'] * 100:+.2f} pt [{p['diff_ci98_low'] * 100:+.2f}, {p['diff_ci98_high'] * 100:+.2f}] | "
            f"{p['mcnemar_p']:.2g}")


def markdown(res: Dict[str, Any]) -> str:
    rows = sorted(res["trials"], key=lambda r: -r["val_acc"])
    base = res.get("baseline")
    lines = [f"# KD trial grid over one teacher cache ({res['epochs']} epochs each)", "",
             f"Generated by `{res['command']}` on {res['date']} ({res['host']}); paired by "
             f"`{res.get('paired_command', res['command'])}`.", "",
             f"Every trial: the recipe with {', '.join(res.get('overrides') or ['no further overrides'])}.", "",
             "Chosen on the validation slice of Training; PublicTest shown for information only (n = "
             f"{res.get('n_test', 'see records')}). Paired: each row's best student against the baseline "
             f"{json.dumps(base) if base else '(not yet paired)'} on the same {res.get('n_val', '?')} validation "
             "faces (diff = row - baseline, 98 % CI, exact McNemar p).", "",
             "| " + " | ".join(res["keys"]) + " | val acc | best epoch | train s | vs baseline (val) | p |"
             " PublicTest (info) |",
             "|" + "---|" * (len(res["keys"]) + 6)]
    for r in rows:
        test = f"{r['test_accuracy'] * 100:.2f} %" if r["test_accuracy"] is not None else "—"
        lines.append("| " + " | ".join(r["trial"][k] for k in res["keys"]) +
                     f" | {r['val_acc'] * 100:.2f} % | {r['best_epoch']} | {r['train_wall_s'] or 0:.0f} | "
                     f"{_paired_cells(r.get('paired'))} | {test} |")
    if res.get("start"):
        st = res["start"]
        lines.append("| " + " | ".join("start" for _ in res["keys"]) + f" | {st['val_acc'] * 100:.2f} % | 0 | 0 | "
                     f"{_paired_cells(st['paired'])} | — |")
    lines += ["", f"Chosen: {json.dumps(rows[0]['trial'])} (val {rows[0]['val_acc'] * 100:.2f} %)." if rows else ""]
    return "\n".join(lines) + "\n"


def main(argv: List[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", required=True)
    ap.add_argument("--data", help="FER2013 folder (default: $FER2013_DIR)")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--grid", nargs="+", default=["merge=prob,logit", "temperature=2,4", "alpha=0.5,0.9"])
    ap.add_argument("--out-root", default="artifacts/kd_grid")
    ap.add_argument("--json-out", default="docs/bench/kd_grid.json")
    ap.add_argument("--md-out", default="docs/bench/kd_grid.md")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="a recipe override every trial shares (repeatable), e.g. distill.loop.bf16=false")
    ap.add_argument("--baseline", nargs="+", metavar="KEY=VALUE",
                    help="the trial the others are paired with (default: the recipe's own settings)")
    ap.add_argument("--report-only", action="store_true",
                    help="no training: pair the finished trials in --json-out and rewrite the table")
    args = ap.parse_args(argv)
    if args.epochs < 1:
        raise SystemExit("--epochs must be >= 1")
    grid = parse_grid(args.grid)
    baseline = {k: v[0] for k, v in parse_grid(args.baseline).items()} if args.baseline else None
    if args.report_only:
        res = json.loads(Path(args.json_out).read_text())
        for r in res["trials"]:  # trials recorded before the checkpoint was kept in the JSON
            r.setdefault("checkpoint", str(Path(r["out_dir"]) / "student" / (_recipe(
                args.recipe, None, list(res.get("overrides") or [])).distill.name + ".safetensors")))
    else:
        model, flags = hostinfo.cpu_model_and_flags()
        res = {"command": "python benchmarks/bench_kd_grid.py " + " ".join(argv or sys.argv[1:]),
               "date": datetime.date.today().isoformat(),
               "host": f"{model}; ISA {', '.join(hostinfo.isa(flags))}", "epochs": args.epochs,
               "keys": list(grid), "overrides": args.overrides, "trials": []}
        for t in trials(grid):
            print(f"trial {json.dumps(t)}", flush=True)
            res["trials"].append(run_trial(args.recipe, args.data, t, args.epochs, Path(args.out_root),
                                           args.overrides))
            write_json_atomic(args.json_out, res)  # every finished trial is kept, whatever happens to the next
            write_bytes_atomic(args.md_out, markdown(res).encode())
    paired_on_val(res, args.recipe, args.data, baseline)
    res["paired_command"] = "python benchmarks/bench_kd_grid.py " + " ".join(argv or sys.argv[1:])
    write_json_atomic(args.json_out, res)
    write_bytes_atomic(args.md_out, markdown(res).encode())
    print(markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
