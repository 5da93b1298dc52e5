"""Dataset audit: duplicate groups (byte- and pixel-identical), cross-split leakage, label conflicts, blank images.

``nox -s audit -- --data DIR`` writes ``audit.md`` and ``audit.json``. Training can drop what the audit finds
(``drop_leaked``, ``drop_blank``, ``drop_conflicts`` in the data config).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ferry.data import SPLITS, FerData, load, scan_folder
from ferry.io import write_bytes_atomic, write_json_atomic
from ferry_robot import LABELS

log = logging.getLogger(__name__)

BLANK_MAX_RANGE = 8  # max - min of pixel values at or below which an image is "near-constant"


@dataclass
class Group:
    members: list[int]  # indices into FerData
    conflict: bool  # members carry more than one label
    cross_split: bool  # members come from more than one split


def pixel_groups(data: FerData) -> list[Group]:
    """Groups (size >= 2) of pixel-identical images."""
    by_hash: dict[bytes, list[int]] = defaultdict(list)
    for i in range(len(data)):
        by_hash[hashlib.sha1(data.images[i].tobytes()).digest()].append(i)
    groups = []
    for members in by_hash.values():
        if len(members) > 1:
            groups.append(Group(members, len(set(data.labels[members].tolist())) > 1,
                                len(set(data.splits[members].tolist())) > 1))
    groups.sort(key=lambda g: (-len(g.members), data.keys[g.members[0]]))
    return groups


def byte_groups(root: Path) -> list[list[str]]:
    """Groups (size >= 2) of byte-identical files in a Kaggle-layout folder (keys)."""
    by_hash: dict[bytes, list[str]] = defaultdict(list)
    for key, _label, _split, path in scan_folder(root):
        by_hash[hashlib.sha1(path.read_bytes()).digest()].append(key)
    return sorted((sorted(v) for v in by_hash.values() if len(v) > 1), key=lambda g: (-len(g), g[0]))


def blank_images(data: FerData, max_range: int = BLANK_MAX_RANGE) -> np.ndarray:
    flat = data.images.reshape(len(data), -1)
    return np.flatnonzero((flat.max(1).astype(int) - flat.min(1).astype(int)) <= max_range)


def leaked_training(data: FerData, groups: list[Group] | None = None) -> np.ndarray:
    """Indices of Training images whose pixels also occur in a test split."""
    groups = groups if groups is not None else pixel_groups(data)
    train = SPLITS.index("Training")
    out = []
    for g in groups:
        if g.cross_split:
            out.extend(i for i in g.members if data.splits[i] == train)
    return np.array(sorted(out), np.int64)


def conflicting(data: FerData, groups: list[Group] | None = None) -> np.ndarray:
    groups = groups if groups is not None else pixel_groups(data)
    return np.array(sorted(i for g in groups if g.conflict for i in g.members), np.int64)


def audit(data: FerData, root: Path | None = None) -> dict:
    """Every figure of the audit as a JSON-able dict."""
    groups = pixel_groups(data)
    in_groups = sum(len(g.members) for g in groups)
    blank = blank_images(data)
    report = {
        "source": data.source,
        "content_hash": data.content_hash,
        "images": len(data),
        "skipped_unreadable": data.skipped,
        "per_split": {s: int((data.splits == i).sum()) for i, s in enumerate(SPLITS) if (data.splits == i).any()},
        "per_class": {s: data.subset(data.splits == i).class_counts()
                      for i, s in enumerate(SPLITS) if (data.splits == i).any()},
        "pixel_duplicates": {
            "groups": len(groups),
            "files": in_groups,
            "redundant_copies": in_groups - len(groups),
            "conflicting_label_groups": sum(g.conflict for g in groups),
            "cross_split_groups": sum(g.cross_split for g in groups),
            "leaked_training_images": int(leaked_training(data, groups).size),
        },
        "blank_images": {"max_range": BLANK_MAX_RANGE, "count": int(blank.size),
                         "keys": [str(data.keys[i]) for i in blank]},
        "groups": [{"keys": [str(data.keys[i]) for i in g.members], "labels": [LABELS[data.labels[i]] for i in g.members],
                    "conflict": g.conflict, "cross_split": g.cross_split} for g in groups],
    }
    if root is not None and Path(root).is_dir():
        bg = byte_groups(Path(root))
        bfiles = sum(len(g) for g in bg)
        report["byte_duplicates"] = {"groups": len(bg), "files": bfiles, "redundant_copies": bfiles - len(bg),
                                     "same_as_pixel_groups": sorted(map(tuple, bg)) == sorted(
                                         tuple(sorted(g["keys"])) for g in report["groups"])}
    return report


def to_markdown(r: dict) -> str:
    pd = r["pixel_duplicates"]
    lines = [
        f"# Dataset audit: {r['source']}", "",
        f"- images: {r['images']} ({', '.join(f'{k} {v}' for k, v in r['per_split'].items())}); "
        f"unreadable skipped: {r['skipped_unreadable']}",
        f"- content hash: `{r['content_hash'][:16]}…`", "",
        "| check | figure |", "|---|---|",
        f"| pixel-identical duplicate groups | {pd['groups']} |",
        f"| files in those groups | {pd['files']} |",
        f"| redundant copies | {pd['redundant_copies']} |",
        f"| groups with conflicting labels | {pd['conflicting_label_groups']} |",
        f"| groups spanning more than one split (leakage) | {pd['cross_split_groups']} |",
        f"| Training images whose pixels occur in a test split | {pd['leaked_training_images']} |",
        f"| near-constant images (max - min <= {r['blank_images']['max_range']}) | {r['blank_images']['count']} |",
    ]
    if "byte_duplicates" in r:
        bd = r["byte_duplicates"]
        lines.append(f"| byte-identical groups / files | {bd['groups']} / {bd['files']} "
                     f"(same groups as pixel-identical: {bd['same_as_pixel_groups']}) |")
    lines += ["", "## Per class", "", "| class | " + " | ".join(r["per_class"]) + " |",
              "|---|" + "---|" * len(r["per_class"])]
    for c in LABELS:
        lines.append(f"| {c} | " + " | ".join(str(r["per_class"][s][c]) for s in r["per_class"]) + " |")
    lines += ["", "## Near-constant images", ""] + [f"- `{k}`" for k in r["blank_images"]["keys"]]
    lines += ["", "## Duplicate groups with conflicting labels", ""]
    lines += [f"- {', '.join(f'`{k}` ({lab})' for k, lab in zip(g['keys'], g['labels']))}"
              for g in r["groups"] if g["conflict"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ferry-audit", description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="FER2013 folder or CSV (default: $FER2013_DIR)")
    ap.add_argument("--out", default="reports/audit", help="folder for audit.md and audit.json")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    from ferry.data import DataError, resolve_data_dir

    out = Path(args.out)
    try:
        root = resolve_data_dir(args.data)
        if root is None:
            raise DataError("no dataset: pass --data DIR or set FER2013_DIR (e.g. FER2013_DIR=../shared/data/fer2013)")
        if out.exists() and not out.is_dir():
            raise DataError(f"--out {out} is a file; give a folder for audit.md and audit.json")
        data = load(root)
    except DataError as e:
        log.error("audit: %s", e)
        return 2
    r = audit(data, root if root.is_dir() else None)
    try:
        write_json_atomic(out / "audit.json", r)
        write_bytes_atomic(out / "audit.md", to_markdown(r).encode())
    except OSError as e:
        log.error("audit: cannot write the report into %s (%s)", out, e.strerror or e)
        return 1
    pd = r["pixel_duplicates"]
    log.info("audit: %d images, %d duplicate groups (%d files), %d conflicting, %d cross-split, %d blank -> %s",
             r["images"], pd["groups"], pd["files"], pd["conflicting_label_groups"], pd["cross_split_groups"],
             r["blank_images"]["count"], out)
    print(json.dumps({k: r[k] for k in ("images", "pixel_duplicates")} | {"blank": r["blank_images"]["count"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
