"""Re-key a teacher-logit cache built before the augmentation rows were bit-reproducible (2026-12-22).

Each cached epoch file stores the sha256 of the augmentation rows that made its logits, and a reader recomputes the
rows and refuses a file whose hash differs (``optimize.kd``). Until 2026-12-22 the rows' erase boxes were drawn with
``torch.exp`` and ``torch.sqrt``, which are MKL VML calls whose bits depend on the CPU's code path: a cache built on
an AVX2 EPYC did not verify on an AVX-512 Xeon, and a distillation there would delete it and rebuild it for hours.
The rows now use ``augment.exp_exact`` / ``sqrt_exact`` (the same bits everywhere), which differ from any host's MKL
rows only in the erase box's four columns (EX, EY, EW, EH), by an ulp or two (this Xeon's: 264 of 25,523 rows of
the release chain's epoch 0, at most 2 ulps).

A file's logits stay valid when the **faces** its rows made are the faces the new rows make. Only the erase box
depends on those columns, and it covers whole pixels (centres inside the box, at the member's input size, where its
rows are applied), so the check is exact and cheap:

- where this host reproduces the file's old rows (the builder's kind of CPU), the file's content hash is verified
  with them and the old and new rows must erase the same pixels in every face;
- elsewhere the builder's rows cannot be recomputed, so every face's erased pixels must stay the same while the
  box's sides move by up to ``--ulps`` float32 ulps either way (MKL's high-accuracy exp and sqrt err by under an
  ulp each, so the builder's sides lie within 2; the default window is 4, and this host's own MKL rows are checked
  to lie inside it), and the file must match its lineage record (its sha256) and the rows hash the record names.

The faces that fail the check (a box edge within the window of a pixel centre: 12 faces in 20 member-epochs at 48 x
48 and 19 at 80 x 80 for the committed cache, +-4 ulps) get their logits recomputed by the recipe's teacher with the
new rows; the other faces keep theirs. The file is then rewritten with the new rows' hashes, and its record says
what was done (``metrics.rekey``: the old rows' hash, the check, the recomputed faces). A file that cannot be checked
(its record, hashes or shape do not agree) is left as it is, and the cache recomputes it when read. A file and its
record are replaced together: a rekey killed between the two is finished by the next run (status ``finished``). ::

    FER2013_DIR=../shared/data/fer2013 python -m pipeline.rekey models/reference/logits \
        --recipe recipes/fer2013_ens_context_long.toml          # --dry-run to only report

(the command lives in ``pipeline.rekey``: recomputing faces needs the recipe, which is the pipeline's.)
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
from pathlib import Path
from typing import Any, Callable

import torch
from safetensors import safe_open

from ferry.io import sha256_file, write_json_atomic
from models.artifact import Artifact, ArtifactError, record_path_for
from optimize import augment, kd

log = logging.getLogger(__name__)

ERASE_COLS = [augment.EX, augment.EY, augment.EW, augment.EH]


class RekeyError(ValueError):
    pass


def aug_from_meta(d: dict[str, Any]) -> augment.AugConfig:
    return augment.AugConfig(**{k: tuple(v) if k == "erase_area" else v for k, v in d.items()})


def _nudge(x: torch.Tensor, ulps: int) -> torch.Tensor:
    """x moved by ``ulps`` float32 steps (positive x only: the box's sides)."""
    return (x.view(torch.int32) + ulps).view(torch.float32)


def _shifted(ulps: int) -> augment.RowMath:
    return augment.RowMath(augment.exp_exact, lambda t: _nudge(augment.sqrt_exact(t), ulps))


def _ulp_distance(a: torch.Tensor, b: torch.Tensor) -> int:
    return int((a.view(torch.int32).long() - b.view(torch.int32).long()).abs().max()) if a.numel() else 0


@dataclasses.dataclass
class EpochRows:
    new: torch.Tensor  # the reproducible rows
    host: torch.Tensor  # this host's MKL rows (the old code's, here)
    lo: torch.Tensor  # the new rows drawn with the box's sides ``ulps`` float32 steps smaller ...
    hi: torch.Tensor  # ... and larger (every other column the same)
    host_ulps: int  # how far this host's MKL box sides lie from the reproducible ones
    _unstable: dict[tuple[int, int], torch.Tensor] = dataclasses.field(default_factory=dict)

    @functools.cached_property
    def new_hash(self) -> str:  # each epoch's hashes once, not once per member file
        return kd._rows_hash(self.new)

    @functools.cached_property
    def host_hash(self) -> str:
        return kd._rows_hash(self.host)

    def unstable(self, h: int, w: int) -> torch.Tensor:
        """Which faces (at a member's h x w, where its rows are applied) may erase other pixels when the box's sides
        lie anywhere in the window. Each span is a pair of thresholds on pixel centres, ``c >= start`` and
        ``c < start + side``. Float32 rounding is monotone, so start = u (1 - side) is smallest at the largest side
        and largest at the smallest, and start + side lies between (smallest start + smallest side) and (largest
        start + largest side); a threshold that agrees at both bounds agrees everywhere between."""
        if (h, w) not in self._unstable:
            bad = torch.zeros(len(self.new), dtype=torch.bool)
            for start, side, k in ((augment.EX, augment.EW, w), (augment.EY, augment.EH, h)):
                c = augment.pixel_centres(k)
                s_min, s_max = self.hi[:, start:start + 1], self.lo[:, start:start + 1]
                e_min = s_min + self.lo[:, side:side + 1]
                e_max = s_max + self.hi[:, side:side + 1]
                bad |= ((c >= s_min) != (c >= s_max)).any(1) | ((c < e_min) != (c < e_max)).any(1)
            self._unstable[(h, w)] = bad & (self.new[:, augment.EW] > 0)
        return self._unstable[(h, w)]


def epoch_rows(n: int, aug: augment.AugConfig, seed: int, epoch: int, ulps: int) -> EpochRows:
    gen = lambda: augment.epoch_generator(seed + kd.SEED_OFFSET, epoch)  # noqa: E731
    new = augment.sample_params(n, aug, gen())
    host = augment.sample_params(n, aug, gen(), augment.HOST_MATH)
    others = [c for c in range(new.shape[1]) if c not in ERASE_COLS]
    if not torch.equal(new[:, others], host[:, others]):  # only the box may differ, or this tool does not apply
        raise RekeyError(f"epoch {epoch}: the rows differ outside the erase box's columns; not a rows-math change")
    lo, hi = (augment.sample_params(n, aug, gen(), _shifted(j)) for j in (-ulps, ulps))
    side = [augment.EW, augment.EH]
    return EpochRows(new, host, lo, hi, _ulp_distance(new[:, side], host[:, side]))


Recompute = Callable[[Path, torch.Tensor, torch.Tensor], torch.Tensor]  # (member dir, face indices, rows) -> logits


def rekey_file(f: Path, rows: EpochRows, ulps: int, recompute: Recompute | None = None,
               dry_run: bool = False) -> dict[str, Any]:
    """Re-key one epoch file; returns {file, status, why, faces} (status: current, rekeyed, would-rekey, finished
    (an interrupted rekey completed), would-finish or refused; faces: the faces whose logits are recomputed)."""
    out: dict[str, Any] = {"file": str(f), "faces": []}
    with safe_open(str(f), framework="pt") as fh:
        meta = fh.metadata() or {}
        logits = fh.get_tensor("logits")
    stored, new_hash, host_hash = meta.get("params_sha256"), rows.new_hash, rows.host_hash
    if stored == new_hash:
        if meta.get("sha256") != kd._content_hash(rows.new, logits):
            return out | {"status": "refused", "why": "content hash does not match"}
        return out | _record_current(f, new_hash, dry_run)
    try:
        rec = Artifact.load(f, verify=True)
    except ArtifactError as e:
        return out | {"status": "refused", "why": f"lineage record: {e}"}
    if rec.metrics.get("rows_sha256") != stored:
        return out | {"status": "refused", "why": "its rows hash is not the one its record names"}
    if logits.ndim != 2 or len(logits) != len(rows.new):
        return out | {"status": "refused", "why": f"logits of shape {tuple(logits.shape)} for {len(rows.new)} rows"}
    h, w = (int(v) for v in rec.preprocessing["size"])  # the member applies the rows at its own input size
    if stored == host_hash:  # this host reproduces the old rows: verify exactly
        if meta.get("sha256") != kd._content_hash(rows.host, logits):
            return out | {"status": "refused", "why": "content hash does not match its rows"}
        (a, b), (c, d) = augment.erase_spans(rows.host, h, w), augment.erase_spans(rows.new, h, w)
        redo = (a != c).any(1) | (b != d).any(1)
        how = "old rows reproduced on this host and compared with the new rows face by face"
    else:
        if rows.host_ulps > ulps:
            return out | {"status": "refused", "why": f"this host's MKL box sides lie {rows.host_ulps} ulps from "
                                                       f"the exact ones, outside the +-{ulps} window"}
        redo = rows.unstable(h, w)
        how = (f"old rows not reproducible here (another CPU's MKL); the faces that erase the same pixels at {h} x "
               f"{w} while the box's sides move +-{ulps} ulps keep their logits (this host's MKL: {rows.host_ulps} "
               f"ulps)")
    idx = torch.nonzero(redo).flatten()
    out["faces"] = idx.tolist()
    if len(idx):
        how += f"; {len(idx)} faces' logits recomputed with the new rows"
        if recompute is None:
            return out | {"status": "refused", "why": f"{len(idx)} faces erase other pixels under the new rows and "
                                                       "need their logits recomputed: pass --recipe"}
    if dry_run:
        return out | {"status": "would-rekey", "why": how}
    if len(idx):
        logits = logits.clone()
        logits[idx] = recompute(f.parent, idx, rows.new[idx]).to(logits.dtype)
    # The file and its record change together or not at all: both are written beside their places first (the new
    # record to <record>.rekey), then the file and the record are renamed into place. A crash between the two
    # renames leaves the new file with its new record pending, which the next run renames into place
    # (_record_current); a crash before them leaves the old file and record, which the next run re-keys again.
    new_file, pending = _staged(f), _pending(f)
    kd.MemberLogits(f.parent, {})._write(new_file, rows.new, logits)
    info = {"from_rows_sha256": stored, "how": how, "ulps": ulps, "recomputed_faces": idx.tolist(),
            "by": "python -m pipeline.rekey"}
    new_rec = dataclasses.replace(rec, sha256=sha256_file(new_file),
                                  metrics={**rec.metrics, "rows_sha256": new_hash, "rekey": info})
    write_json_atomic(pending, new_rec.to_json())
    os.replace(new_file, f)
    os.replace(pending, rec.record_path)
    return out | {"status": "rekeyed", "why": how}


def _staged(f: Path) -> Path:
    return f.with_name(f.name + ".rekey")  # not an epoch_*.safetensors: the cache never reads it


def _pending(f: Path) -> Path:
    return Path(str(record_path_for(f)) + ".rekey")


def _record_current(f: Path, new_hash: str, dry_run: bool) -> dict[str, Any]:
    """A file already under the new rows: current when its record agrees; when a rekey stopped between renaming the
    file and its record, the pending record is renamed into place; any other record is refused."""
    try:
        rec = Artifact.load(f, verify=True)
        if rec.metrics.get("rows_sha256") == new_hash:
            _staged(f).unlink(missing_ok=True)
            _pending(f).unlink(missing_ok=True)
            return {"status": "current", "why": ""}
        why = "its record names other rows than the file's"
    except ArtifactError as e:
        why = f"lineage record: {e}"
    pending = _pending(f)
    try:
        done = json.loads(pending.read_text())
        finishes = (done["path"] == f.name and done["sha256"] == sha256_file(f)
                    and done["metrics"]["rows_sha256"] == new_hash)
    except (OSError, ValueError, KeyError, TypeError):
        finishes = False
    if not finishes and not record_path_for(f).exists():  # a cache from before records: the cache adds one
        return {"status": "current", "why": "no lineage record (the cache writes one when it opens the file)"}
    if not finishes:
        return {"status": "refused", "why": f"the file is under the new rows but {why}"}
    if not dry_run:
        os.replace(pending, record_path_for(f))
    return {"status": "would-finish" if dry_run else "finished",
            "why": "an interrupted rekey: the file was in place, its pending record is now"}


def rekey(cache_dir: Path, ulps: int = 4, recompute: Recompute | None = None,
          dry_run: bool = False) -> list[dict[str, Any]]:
    """Re-key every epoch file under ``cache_dir/members``; one result per file."""
    members = sorted(p for p in (Path(cache_dir) / "members").glob("*") if (p / "meta.json").is_file())
    if not members:
        raise RekeyError(f"{cache_dir}: no members/<key>/meta.json; is it a teacher-logit cache (distill.cache_dir)?")
    groups: dict[tuple, list[Path]] = {}  # the members of one cache share each epoch's rows: draw them once
    for m in members:
        meta = json.loads((m / "meta.json").read_text())
        for f in sorted(m.glob("epoch_*.safetensors")):
            epoch = int(f.stem.split("_")[1])
            key = (json.dumps(meta["aug"], sort_keys=True), int(meta["seed"]), int(meta["n"]), epoch)
            groups.setdefault(key, []).append(f)
    results = []
    for (aug, seed, n, epoch), files in sorted(groups.items(), key=lambda kv: kv[0][1:]):
        rows = epoch_rows(n, aug_from_meta(json.loads(aug)), seed, epoch, ulps)
        for f in files:
            r = rekey_file(f, rows, ulps, recompute, dry_run)
            log.info("rekey: %s: %s%s", f, r["status"], f" ({r['why']})" if r["status"] == "refused" else "")
            results.append(r)
    return results
