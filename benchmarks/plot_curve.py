"""The validation curve of a training run, finished or not (issue 20: "record the validation curve so a later reader
sees where the schedule saturates").

    python benchmarks/plot_curve.py models/reference/resume/vgg48_crop300 --epochs 300 \
        --against models/reference/fer_vgg_w48.fer2013.safetensors="w48, 80 epochs" \
        --out docs/bench/curve_vgg48_crop300

The run is read from what ferry keeps, nothing is recomputed: a resume state (``work/resume.safetensors``, or a folder
holding one, e.g. a state kept by ``python -m optimize.state keep``) or a finished checkpoint (its ``.artifact.json``
``metrics.history``). Writes ``<out>.png`` (validation and training accuracy per epoch, the learning rate on a second
axis) and ``<out>.md`` (how far the run got, the best epoch, the gain of the last epochs, the cost per epoch, a
projection of the time left at the median epoch's cost, and every epoch's row). ``--against RUN[=LABEL]`` (repeatable)
draws other runs' validation curves beside it (e.g. the shorter schedule it is meant to beat) and sets them side by
side at the same epoch and at their ends; with ``--epochs``, also at the same point of their own schedules (the same
fraction done, so the same learning rate under cosine), where a short run is fairly compared with a long one.
``--shift K`` sets each ``--against`` run's epoch K + k beside this run's epoch k: a branch that started where those
runs stood after their epoch K, e.g. a learning-rate decay branched off a long run, read against an 80-epoch cosine's
second half (``--shift 40``), which falls from about the same learning rate to 0 over the same 40 epochs.
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


class CurveError(ValueError):
    """An input that holds no training history ferry wrote."""


def _resume_file(path: Path) -> Path | None:
    """The resume state ``path`` names: the file itself, or the one in a folder (``resume.safetensors``,
    ``work/resume.safetensors``, or the only ``*/work/resume.safetensors`` of a kept state)."""
    if path.is_file():
        return None if path.name.endswith(".artifact.json") else path
    for cand in (path / "resume.safetensors", path / "work" / "resume.safetensors"):
        if cand.is_file():
            return cand
    found = sorted(path.glob("*/work/resume.safetensors"))
    return found[0] if len(found) == 1 else None


def read_history(path: str | Path) -> tuple[list[dict[str, Any]], str]:
    """The per-epoch rows of a run and what they were read from: a resume state's metadata (the newest: it is
    rewritten every epoch), else a checkpoint's record (a finished run's, or a kept state's best so far)."""
    from optimize.trainer import ResumeError, read_resume_meta

    path = Path(path)
    if not path.exists():
        raise CurveError(f"{path}: no such file or folder; give a run's work/resume.safetensors, the folder that "
                         "holds it, or a checkpoint with its .artifact.json")
    resume = _resume_file(path)
    why = "no resume state in it"
    if resume is not None:
        try:
            return _checked(read_resume_meta(resume)["state"]["history"], resume), f"resume state `{resume}`"
        except ResumeError as e:
            why = str(e)
    record = path if path.name.endswith(".artifact.json") else Path(str(path) + ".artifact.json")
    if record.is_file():
        try:
            rec = json.loads(record.read_text())
        except json.JSONDecodeError as e:
            raise CurveError(f"{record}: not valid JSON ({e})") from None
        metrics = rec.get("metrics") if isinstance(rec, dict) else None
        hist = metrics.get("history") if isinstance(metrics, dict) else None
        if isinstance(hist, list):
            what = "kept unfinished run's record" if metrics.get("unfinished") else "finished checkpoint's record"
            return _checked(hist, record), f"{what} `{record}`"
    raise CurveError(f"{path}: neither a resume state ({why}) nor a checkpoint whose record holds a training "
                     "history; give a run's work/resume.safetensors, the folder that holds it, or a checkpoint")


def schedule_length(path: str | Path) -> int | None:
    """The epochs a run was set to (its record's ``config.loop.epochs``), or None when no record says so."""
    path = Path(path)
    resume = _resume_file(path) if path.exists() else None
    record = Path(str(resume if resume is not None else path) + ".artifact.json")
    if path.name.endswith(".artifact.json"):
        record = path
    try:
        epochs = json.loads(record.read_text())["config"]["loop"]["epochs"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return epochs if isinstance(epochs, int) and not isinstance(epochs, bool) and epochs > 0 else None


def _checked(hist: list, where: Path) -> list[dict[str, Any]]:
    need = ("epoch", "val_acc")
    if not hist or not all(isinstance(h, dict) and all(k in h for k in need) for h in hist):
        raise CurveError(f"{where}: its history has no epochs with {list(need)}; was the run started?")
    return hist


def summarise(hist: list[dict[str, Any]], total_epochs: int | None = None, window: int = 10) -> dict[str, Any]:
    """How far the run got and whether it still gains: the best epoch, the best of the last ``window`` epochs
    against the best before them, and the cost per epoch."""
    vals = [float(h["val_acc"]) for h in hist]
    best_i = max(range(len(vals)), key=vals.__getitem__)
    recent, before = vals[-window:], vals[:-window]
    secs = [float(h["epoch_s"]) for h in hist if "epoch_s" in h]
    out: dict[str, Any] = {
        "epochs_done": int(hist[-1]["epoch"]), "total_epochs": total_epochs,
        "best_val": vals[best_i], "best_epoch": int(hist[best_i]["epoch"]), "last_val": vals[-1],
        "window": len(recent), "best_recent": max(recent),
        "gain_recent": (max(recent) - max(before)) if before else None,
        "epoch_s_median": statistics.median(secs) if secs else None,
        "epoch_s_min": min(secs) if secs else None, "epoch_s_max": max(secs) if secs else None,
        "train_s": sum(secs) if secs else None,
    }
    if total_epochs and secs:
        out["left_s"] = max(total_epochs - out["epochs_done"], 0) * out["epoch_s_median"]
    return out


def _window_means(hist: list[dict[str, Any]], last: int, span: float) -> dict[str, Any]:
    """Mean validation and train accuracy over the epochs in (last - span, last]: at least the epoch ``last``."""
    rows = [h for h in hist if last - max(span, 1.0) < int(h["epoch"]) <= last]
    train = [float(h["train_acc"]) for h in rows if "train_acc" in h]
    return {"from": int(rows[0]["epoch"]) if rows else None, "to": int(rows[-1]["epoch"]) if rows else None,
            "val": statistics.fmean(float(h["val_acc"]) for h in rows) if rows else None,
            "train": statistics.fmean(train) if train else None}


def compare(hist: list[dict[str, Any]], ref: list[dict[str, Any]], total_epochs: int | None = None,
            ref_total: int | None = None, window_fraction: float = 0.1) -> dict[str, Any]:
    """A reference run against this one: its validation at this run's last epoch (when it got that far), its best
    up to that epoch, and its best and length overall; given this run's schedule length, also its best up to the
    same fraction of its own schedule (``ref_total`` epochs, default the epochs it ran), and both runs' mean
    validation (and train) accuracy over the last ``window_fraction`` of their schedules before that point.

    The best-so-far is a maximum, and a maximum over 85 noisy epochs sits higher than one over 23 of the same
    accuracy; the window means carry no such bias, so they are the fairer of the two when the lengths differ."""
    done = int(hist[-1]["epoch"])
    upto = [float(h["val_acc"]) for h in ref if int(h["epoch"]) <= done]
    at = [float(h["val_acc"]) for h in ref if int(h["epoch"]) == done]
    vals = [float(h["val_acc"]) for h in ref]
    best_i = max(range(len(vals)), key=vals.__getitem__)
    out = {"epochs": int(ref[-1]["epoch"]), "best_val": vals[best_i], "best_epoch": int(ref[best_i]["epoch"]),
           "val_at": at[0] if at else None, "best_upto": max(upto) if upto else None, "at_epoch": done}
    if total_epochs:
        # The same point of the schedule: a cosine (or any length-scaled) schedule's learning rate follows the
        # fraction of it done, not the epoch, so a long run at its epoch 85 of 300 sits where an 80-epoch run sat at
        # its epoch 23. The reference's schedule is the epochs it ran (its record's loop.epochs when it has one).
        ref_total = ref_total or out["epochs"]
        k = min(max(1, round(done / total_epochs * ref_total)), ref_total)
        upto_k = [float(h["val_acc"]) for h in ref if int(h["epoch"]) <= k]
        out.update(same_point_epoch=k, ref_total=ref_total, best_upto_same_point=max(upto_k) if upto_k else None,
                   lr_at_same_point=next((float(h["lr"]) for h in ref if int(h["epoch"]) == k and "lr" in h), None))
        out.update(window_fraction=window_fraction, ref_window=_window_means(ref, k, window_fraction * ref_total),
                   this_window=_window_means(hist, done, window_fraction * total_epochs))
    return out


def shifted(ref: list[dict[str, Any]], k: int, where: str) -> list[dict[str, Any]]:
    """A reference run's epochs after ``k``, renumbered from 1 (its epoch k + 1 becomes epoch 1)."""
    out = [{**h, "epoch": int(h["epoch"]) - k} for h in ref if int(h["epoch"]) > k]
    if not out:
        raise CurveError(f"{where}: it ran {int(ref[-1]['epoch']) if ref else 0} epochs, none after --shift {k}")
    return out


def _against(spec: str) -> tuple[str, str]:
    """``RUN[=LABEL]`` -> (run, label); the label defaults to the run's path."""
    run, _, label = spec.partition("=")
    return run, (label or run)


def plot(hist: list[dict[str, Any]], png: Path, title: str, total_epochs: int | None = None,
         refs: list[tuple[str, list[dict[str, Any]], int | None]] = ()) -> None:
    """The validation (and training) curve, the learning rate, and each reference run's validation curve at its
    epochs and, given this run's length, dotted, stretched to it (the same point of the schedule at the same x)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [int(h["epoch"]) for h in hist]
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=120)
    ax.plot(ep, [h["val_acc"] for h in hist], "o-", ms=3, label="validation (plain crops)")
    if all("train_acc" in h for h in hist):
        ax.plot(ep, [h["train_acc"] for h in hist], "s--", ms=2, alpha=0.7, label="training (augmented views)")
    for i, (label, ref, ref_total) in enumerate(refs):
        ref_ep = [int(h["epoch"]) for h in ref]
        ax.plot(ref_ep, [h["val_acc"] for h in ref], "-", lw=1,
                color=f"C{(i + 2) % 10}", alpha=0.8, label=f"validation: {label}")
        if total_epochs:
            n = ref_total or ref_ep[-1]
            ax.plot([e * total_epochs / n for e in ref_ep], [h["val_acc"] for h in ref], ":", lw=1,
                    color=f"C{(i + 2) % 10}", alpha=0.8, label=f"validation: {label}, stretched to {total_epochs}")
    ax.set_xlabel("epoch")
    ax.set_ylabel("accuracy")
    if total_epochs:
        ax.set_xlim(0, total_epochs)
    ax.grid(alpha=0.3)
    if all("lr" in h for h in hist):
        ax2 = ax.twinx()
        ax2.plot(ep, [h["lr"] for h in hist], color="grey", lw=1, alpha=0.6, label="learning rate")
        ax2.set_ylabel("learning rate")
        ax2.set_ylim(bottom=0)
        lines = ax.get_legend_handles_labels()
        lines2 = ax2.get_legend_handles_labels()
        ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], loc="lower right", fontsize=8)
    else:
        ax.legend(loc="lower right", fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png)
    plt.close(fig)


def report(hist: list[dict[str, Any]], s: dict[str, Any], source: str, what: str, png: Path,
           refs: list[tuple[str, dict[str, Any]]] = (), command: str = "") -> str:
    from ferry.hostinfo import hardware

    total = f" of {s['total_epochs']}" if s["total_epochs"] else ""
    L = [f"# Validation curve: {what}", "",
         f"Read from the {source} by `{command or 'python benchmarks/plot_curve.py ' + what}`; nothing recomputed. "
         f"Plot: `{png.name}`. Host of this report (not necessarily of the training): {hardware().get('cpu', '?')}.",
         "", f"- epochs done: {s['epochs_done']}{total}",
         f"- best validation: {s['best_val']:.4f} at epoch {s['best_epoch']}; last: {s['last_val']:.4f}"]
    if s["gain_recent"] is not None:
        L.append(f"- best of the last {s['window']} epochs against the best before them: "
                 f"{s['gain_recent'] * 100:+.2f} pt")
    if s["epoch_s_median"] is not None:
        L.append(f"- cost per epoch: median {s['epoch_s_median']:.0f} s (min {s['epoch_s_min']:.0f}, max "
                 f"{s['epoch_s_max']:.0f}); {s['train_s'] / 3600:.2f} h of training so far")
    if s.get("left_s") is not None:
        L.append(f"- left at the median epoch's cost: {s['left_s'] / 3600:.1f} h")
    if refs:
        L += ["", f"Against other runs (validation, same slice), at this run's epoch {s['epochs_done']} and at their "
                  "ends:", "", f"| run | its val at epoch {s['epochs_done']} | its best up to then | its best (epoch) "
                  f"| its epochs | this run's best so far minus its best up to then |", "|---|---|---|---|---|---|"]
        for label, c in refs:
            at = f"{c['val_at']:.4f}" if c["val_at"] is not None else "— (shorter)"
            upto = f"{c['best_upto']:.4f}" if c["best_upto"] is not None else "—"
            diff = (f"{round((s['best_val'] - c['best_upto']) * 100, 2) + 0.0:+.2f} pt"  # + 0.0: no "-0.00"
                    if c["best_upto"] is not None else "—")
            L.append(f"| {label} | {at} | {upto} | {c['best_val']:.4f} ({c['best_epoch']}) | {c['epochs']} | {diff} |")
    same = [(label, c) for label, c in refs if c.get("same_point_epoch")]
    if same and s["total_epochs"]:
        lr = hist[-1].get("lr")
        L += ["", f"At the same point of the schedule ({s['epochs_done']} of {s['total_epochs']} epochs = "
                  f"{s['epochs_done'] / s['total_epochs']:.0%} done{f', lr {lr:.2e}' if lr is not None else ''}): a "
                  "schedule scaled to its length (cosine) sets the learning rate by the fraction done, so this is "
                  "where a shorter run stood at the same learning rate:", "",
              "| run | its epoch at the same point | its lr there | its best up to then | "
              "this run's best so far minus it | its mean val over the last "
              f"{same[0][1]['window_fraction']:.0%} of its schedule before it | this run's mean over its own last "
              f"{same[0][1]['window_fraction']:.0%} minus it | train acc in those windows: its / this run's |",
              "|---|---|---|---|---|---|---|---|"]

        def pt(x: float) -> str:
            return f"{round(x * 100, 2) + 0.0:+.2f} pt"  # + 0.0: no "-0.00"

        for label, c in same:
            b, rw, tw = c["best_upto_same_point"], c["ref_window"], c["this_window"]
            lr_k = f"{c['lr_at_same_point']:.2e}" if c["lr_at_same_point"] is not None else "—"
            diff = pt(s["best_val"] - b) if b is not None else "—"
            mean = f"{rw['val']:.4f} (epochs {rw['from']}–{rw['to']})" if rw["val"] is not None else "—"
            mdiff = (f"{tw['val']:.4f} (epochs {tw['from']}–{tw['to']}): {pt(tw['val'] - rw['val'])}"
                     if rw["val"] is not None and tw["val"] is not None else "—")
            train = " / ".join(f"{w['train']:.3f}" if w["train"] is not None else "—" for w in (rw, tw))
            L.append(f"| {label} | {c['same_point_epoch']} of {c['ref_total']} | {lr_k} | "
                     f"{f'{b:.4f}' if b is not None else '—'} | {diff} | {mean} | {mdiff} | {train} |")
    L += ["", "| epoch | val acc | train acc | train loss | lr | s | img/s |", "|---|---|---|---|---|---|---|"]

    def f(h: dict, k: str, fmt: str) -> str:
        return format(h[k], fmt) if k in h else "—"

    for h in hist:
        L.append(f"| {h['epoch']} | {h['val_acc']:.4f} | {f(h, 'train_acc', '.4f')} | {f(h, 'train_loss', '.4f')} | "
                 f"{f(h, 'lr', '.2e')} | {f(h, 'epoch_s', '.0f')} | {f(h, 'img_per_s', '.0f')} |")
    return "\n".join(L) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="work/resume.safetensors, a folder holding one, or a finished checkpoint")
    ap.add_argument("--out", required=True, help="output path without suffix: writes <out>.png and <out>.md")
    ap.add_argument("--epochs", type=int, default=0, help="the schedule's length (for the x axis and time left)")
    ap.add_argument("--window", type=int, default=10, help="epochs of the recent-gain check (default 10)")
    ap.add_argument("--title", default="", help="plot title (default: the run's path)")
    ap.add_argument("--against", action="append", default=[], metavar="RUN[=LABEL]",
                    help="another run to draw and compare with (repeatable), read as RUN is")
    ap.add_argument("--shift", type=int, default=0, metavar="K",
                    help="set each --against run's epoch K + k beside this run's epoch k (a branch off it at K)")
    args = ap.parse_args(argv)
    if args.epochs < 0 or args.window < 1 or args.shift < 0:
        print("plot_curve: --epochs and --shift must be >= 0 and --window >= 1", file=sys.stderr)
        return 2
    try:
        hist, source = read_history(args.run)
        refs = []
        for run, label in map(_against, args.against):
            ref, n = read_history(run)[0], schedule_length(run)
            if args.shift:
                ref, n = shifted(ref, args.shift, run), (n - args.shift if n else None)
                label = f"{label}, from its epoch {args.shift + 1}"
            refs.append((label, ref, n))
    except CurveError as e:
        print(f"plot_curve: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    png, md = out.with_name(out.name + ".png"), out.with_name(out.name + ".md")
    s = summarise(hist, args.epochs or None, args.window)
    plot(hist, png, args.title or args.run, args.epochs or None, refs)
    command = shlex.join(["python", "benchmarks/plot_curve.py", *(sys.argv[1:] if argv is None else argv)])
    compared = [(label, compare(hist, ref, args.epochs or None, n)) for label, ref, n in refs]
    md.write_text(report(hist, s, source, args.run, png, compared, command))
    print(json.dumps({"png": str(png), "md": str(md), **{k: v for k, v in s.items() if v is not None}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
