"""Teacher-recipe ablations (issue 20): 30-epoch trials on the w32 VGG, one ingredient each against today's recipe.

    FER2013_DIR=../shared/data/fer2013 python benchmarks/bench_ablation.py --trials base crop mixup cutmix sgd
        [--out-root artifacts/ablation] [--report docs/bench/ablation.md] [--set loop.bf16=true] [--report-only]

A session that must stop mid-trial keeps the state in git: ``--save-state`` copies each trial's ``work/`` folder
(resume state, best checkpoint; each file < 25 MB) to ``models/reference/ablation/<trial>/work/``, and the next run
copies it back into an out folder that has none, so a clean clone continues where the last session stopped. A
finished trial keeps only its checkpoint and record (``models/reference/ablation/<trial>/``): it is scored from there
and never trained again.

Every trial is ``python -m optimize.teacher --config recipes/teacher_ablation_w32.toml --set ...`` into its own folder,
so it checkpoints every epoch and a rerun of this command continues each unfinished trial where it stopped (across
sessions). Trials run one after the other: each must have the cores to itself. When a trial has finished, its best
checkpoint (by the validation slice) is scored on PublicTest under none / flip / ten-crop with Wilson 98 % CIs, and
paired (McNemar, same faces) against the base trial under the same TTA. The report lists every trial, also those that
lose, with its cost (wall seconds of training, img/s) and the host's CPU flags; unfinished trials show how far
they got.
"""

from __future__ import annotations

import argparse
import datetime
import json
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# name -> (what it changes, --set overrides on recipes/teacher_ablation_w32.toml)
TRIALS: dict[str, tuple[str, list[str]]] = {
    "base": ("today's recipe: AdamW 2e-3, wd 0.05, cosine, label smoothing 0.1, erasing 0.5", []),
    "crop": ("crop training: random crops of 0.9 x the side (the ten-crop fraction) in place of shift and zoom",
             ["aug.crop=0.9"]),
    "mixup": ("mixup alpha 1 on every batch", ["loop.mixup_alpha=1.0"]),
    "cutmix": ("CutMix alpha 1 on every batch", ["loop.cutmix_alpha=1.0"]),
    "sgd": ("SGD with Nesterov momentum 0.9, lr 0.01, weight decay 5e-4 (coupled), same cosine schedule",
            ["loop.optimizer=\"sgd\"", "loop.lr=0.01", "loop.weight_decay=5e-4"]),
}
RECIPE = REPO / "recipes" / "teacher_ablation_w32.toml"
COMMITTED = REPO / "models" / "reference" / "ablation"  # between sessions: resume + best, or the finished checkpoint
TTAS = ("none", "flip", "tencrop")


def checkpoint_of(name: str, root: Path) -> Path:
    return root / name / f"fer_vgg_w32.ablation.{name}.safetensors"


def finished(name: str, out_root: Path) -> Path | None:
    """A finished trial's checkpoint (and record beside it): the one trained here, else the committed one."""
    for root in (out_root, COMMITTED):
        ckpt = checkpoint_of(name, root)
        if ckpt.is_file() and (ckpt.parent / (ckpt.name + ".artifact.json")).is_file():
            return ckpt
    return None


def restore_state(name: str, out_root: Path) -> None:
    """Copy a trial's committed state into its out folder when that has none (a clean clone, a new session)."""
    from optimize import state

    if (COMMITTED / name / "work" / "resume.safetensors").exists():
        if state.restore(COMMITTED / name, out_root / name):
            print(f"trial {name}: continuing from the committed state in {COMMITTED / name / 'work'}", flush=True)


def save_state(name: str, out_root: Path) -> None:
    """Copy a trial's current state to the committed folder (then ``git add models/reference/ablation``): a finished
    trial's checkpoint and record (its resume state is no longer needed), else the resume state and best so far,
    with records naming them unfinished (``optimize.state.keep``)."""
    from optimize import state

    done = checkpoint_of(name, out_root)
    if done.is_file():
        keep = COMMITTED / name
        if keep.exists():
            shutil.rmtree(keep)
        keep.mkdir(parents=True)
        for f in (done, done.parent / (done.name + ".artifact.json")):
            shutil.copy2(f, keep / f.name)
        print(f"trial {name}: finished; checkpoint saved to {keep}")
        return
    if not (out_root / name / "work" / "resume.safetensors").is_file():
        return
    files = state.keep(out_root / name, COMMITTED / name, stage="teacher", name=f"fer_vgg_w32.ablation.{name}",
                       trial=name)
    print(f"trial {name}: state saved to {COMMITTED / name / 'work'} ({', '.join(f.name for f in files)})")


def run_trial(name: str, out_root: Path, extra: list[str]) -> int:
    done = finished(name, out_root)
    if done is not None:
        print(f"trial {name}: finished ({done}), not trained again", flush=True)
        return 0
    restore_state(name, out_root)
    cmd = [sys.executable, "-m", "optimize.teacher", "--config", str(RECIPE), "--out", str(out_root / name),
           "--set", f"name=\"fer_vgg_w32.ablation.{name}\""]
    for s in TRIALS[name][1] + extra:
        cmd += ["--set", s]
    print("+", " ".join(cmd), flush=True)
    return subprocess.call(cmd, cwd=REPO)


def progress(out_root: Path, name: str) -> dict:
    """How far an unfinished trial got, from its resume state's metadata (no tensors read)."""
    from optimize.trainer import read_resume_meta

    resume = out_root / name / "work" / "resume.safetensors"
    if not resume.exists():
        return {"epochs_done": 0}
    meta = read_resume_meta(resume)
    hist = meta["state"]["history"]
    return {"epochs_done": meta["state"]["epoch"], "best_val": meta["state"]["best_acc"],
            "best_epoch": meta["state"]["best_epoch"], "train_s": sum(h["epoch_s"] for h in hist),
            "img_per_s": (sorted(h["img_per_s"] for h in hist)[len(hist) // 2] if hist else None),
            "val_curve": [round(h["val_acc"], 4) for h in hist]}


def _cached_preds(path: Path, sha256: str, test_y) -> dict:
    """A finished trial's PublicTest predictions per TTA mode from an earlier scoring (``OUT/<trial>/test_preds.npz``),
    when they are of this checkpoint (sha256) and these test labels; else {} and the trial is scored again."""
    import numpy as np

    if not path.is_file():
        return {}
    with np.load(path, allow_pickle=False) as z:
        if str(z["sha256"]) != sha256 or not np.array_equal(z["test_y"], test_y):
            return {}
        return {mode: z[mode] for mode in TTAS if mode in z.files}


def score(out_root: Path, names: list[str]) -> dict:
    import numpy as np

    from ferry import stats
    from ferry.splits import DataConfig, prepare
    from models.predict import load_predictor, predict

    rows: dict[str, dict] = {}
    data = None
    preds: dict[tuple[str, str], np.ndarray] = {}
    for name in names:
        ckpt = finished(name, out_root)
        row = {"what": TRIALS[name][0], "overrides": TRIALS[name][1], **progress(out_root, name)}
        rows[name] = row
        if ckpt is None:
            row["finished"] = False
            continue
        art = json.loads((ckpt.parent / (ckpt.name + ".artifact.json")).read_text())
        m = art["metrics"]
        row.update(finished=True, best_val=m["val_acc"], best_epoch=m["best_epoch"], epochs_done=m["epochs_run"],
                   train_s=m["train_wall_s"], params=m["params"], macs=m["macs"],
                   val_curve=[round(h["val_acc"], 4) for h in m["history"]],
                   img_per_s=sorted(h["img_per_s"] for h in m["history"])[len(m["history"]) // 2])
        model = load_predictor(ckpt)
        if data is None:
            data = prepare(DataConfig(), model.preprocess)
        row["test"] = {}
        cached = _cached_preds(out_root / name / "test_preds.npz", art["sha256"], data.test_y)
        for mode in TTAS:
            pred = cached[mode] if mode in cached else predict(model, data.test_x, mode).argmax(1)
            preds[(name, mode)] = pred
            k, n = int((pred == data.test_y).sum()), len(pred)
            lo, hi = stats.wilson_ci(k, n)
            row["test"][mode] = {"acc": k / n, "n": n, "ci98": [lo, hi]}
        if len(cached) < len(TTAS):
            (out_root / name).mkdir(parents=True, exist_ok=True)
            np.savez(out_root / name / "test_preds.npz", sha256=art["sha256"], test_y=data.test_y,
                     **{mode: preds[(name, mode)] for mode in TTAS})
    for name in names:
        if name != "base" and rows[name].get("finished") and rows.get("base", {}).get("finished"):
            for mode in TTAS:
                ca = preds[("base", mode)] == data.test_y
                cb = preds[(name, mode)] == data.test_y
                rows[name]["test"][mode]["vs_base"] = stats.paired_test(ca, cb).to_dict()
    return rows


def write_report(rows: dict, path: Path, host: dict) -> None:
    L = ["# Teacher-recipe ablations (issue 20)", "",
         f"`FER2013_DIR=../shared/data/fer2013 python benchmarks/bench_ablation.py --trials {' '.join(rows)}` — "
         f"{datetime.date.today().isoformat()}, {host.get('cpu')}, ISA flags: {' '.join(host.get('isa') or [])}; "
         "`recipes/teacher_ablation_w32.toml` (w32 VGG, 30 epochs, seed 0, fp32, 2 threads) with one change per trial. "
         "Best epoch by the validation slice (2,834 Training faces); PublicTest n = 3,589, 98 % Wilson CI; "
         "Δ vs base is paired on the same faces (McNemar exact p).", "",
         "| trial | change | epochs | best val (epoch) | PublicTest none | flip | ten-crop [98 % CI] | Δ ten-crop vs base "
         "(p) | train s | img/s |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        t = r.get("test", {})

        def acc(mode: str) -> str:
            return f"{100 * t[mode]['acc']:.2f} %" if mode in t else "—"

        tc = t.get("tencrop")
        ci = f" [{100 * tc['ci98'][0]:.2f}, {100 * tc['ci98'][1]:.2f}]" if tc else ""
        d = tc.get("vs_base") if tc else None
        delta = f"{100 * d['diff']:+.2f} pt ({d['mcnemar_p']:.2g})" if d else "—"
        epochs = f"{r.get('epochs_done', 0)}/30" + ("" if r.get("finished") else " (unfinished: resumes)")
        bv = f"{r['best_val']:.4f} ({r['best_epoch']})" if r.get("best_val") is not None else "—"
        ips = f"{r['img_per_s']:.0f}" if r.get("img_per_s") else "—"
        L.append(f"| {name} | {r['what']} | {epochs} | {bv} | {acc('none')} | {acc('flip')} | {acc('tencrop')}{ci} "
                 f"| {delta} | {r.get('train_s', 0):.0f} | {ips} |")
    L += ["", "Validation accuracy per epoch:", ""]
    for name, r in rows.items():
        L.append(f"- {name}: {', '.join(f'{v:.3f}' for v in r.get('val_curve', [])) or '—'}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(L) + "\n")
    path.with_suffix(".json").write_text(json.dumps({"host": host, "trials": rows}, indent=1) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", nargs="+", default=list(TRIALS), choices=list(TRIALS))
    ap.add_argument("--out-root", type=Path, default=REPO / "artifacts" / "ablation")
    ap.add_argument("--report", type=Path, default=REPO / "docs" / "bench" / "ablation.md")
    ap.add_argument("--set", action="append", default=[], help="extra override for every trial (e.g. loop.bf16=true)")
    ap.add_argument("--report-only", action="store_true", help="score what has finished, train nothing")
    ap.add_argument("--save-state", action="store_true",
                    help="copy each trial's resume state and best checkpoint to models/reference/ablation (commit "
                         "them at a session's end), train nothing; with --report-only, then score and report")
    args = ap.parse_args(argv)
    from optimize.state import StateError

    try:
        if args.save_state:
            for name in args.trials:
                save_state(name, args.out_root)
            if not args.report_only:
                return 0
        if not args.report_only:
            for name in args.trials:
                rc = run_trial(name, args.out_root, args.set)
                if rc:
                    print(f"trial {name} exited {rc}; the report shows how far it got", file=sys.stderr)
                    break
    except StateError as e:  # a state that is not one epoch's files, or a committed one that fails its records
        print(f"bench_ablation: {e}", file=sys.stderr)
        return 2
    from ferry import hostinfo

    write_report(score(args.out_root, args.trials), args.report, hostinfo.hardware())
    print(args.report.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
