"""The ensemble card (``NAME.ensemble.json``): what an ensemble teacher is, read in one place for every user
(evaluation scores it, distillation learns from it).

A card lists its members (a path relative to the card and the member's sha256, and with ``tta = "per-member"`` a
TTA mode each), one weight per member chosen on the validation slice, the TTA, and how members merge: the log of
the weighted mean of their softmax probabilities. ``nox -s evaluate -- ... --choose-weights --card`` writes one.

A card is trusted only after it proves itself: the file is a regular file of a plausible size, every member is a
regular file whose sha256 is the card's, the weights are finite, non-negative and not all zero, and every TTA mode
is one the robot knows.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ferry.io import sha256_file
from ferry_robot import tta as tta_mod

SUFFIX = ".ensemble.json"
PER_MEMBER = "per-member"  # the card's tta when each member has its own mode
MERGE = "log of the weighted mean of the members' softmax probabilities"
MAX_CARD_BYTES = 1 << 20
MAX_MEMBER_BYTES = 8 << 30


class CardError(ValueError):
    """An ensemble card cannot be trusted (the message names the card and every problem)."""


@dataclass(frozen=True)
class EnsembleCard:
    path: Path
    members: tuple[Path, ...]  # absolute, verified
    sha256: tuple[str, ...]
    weights: tuple[float, ...]
    tta: str | tuple[str, ...]  # one mode for all members, or one per member
    raw: dict[str, Any]

    @property
    def member_tta(self) -> tuple[str, ...]:
        return (self.tta,) * len(self.members) if isinstance(self.tta, str) else self.tta


def is_card(path: str | Path) -> bool:
    return str(path).endswith(SUFFIX)


def regular_file(path: Path, what: str, max_bytes: int) -> str | None:
    """None when ``path`` is a regular file of at most ``max_bytes``, else the problem (no FIFO, device, folder)."""
    if not path.exists():
        return f"{what} {path} is missing"
    if not path.is_file():
        return f"{what} ({path}) is not a regular file"
    size = path.stat().st_size
    if size > max_bytes:
        return f"{what} ({path}) is {size} bytes (limit {max_bytes})"
    return None


def check_weights(weights: list[float], n: int) -> list[str]:
    """The problems with an ensemble's weights (the CLI's rule and a card's: finite, >= 0, not all 0, one each)."""
    errs = []
    if len(weights) != n:
        errs.append(f"{n} members and {len(weights)} weights (one weight per member)")
    if not all(math.isfinite(w) and w >= 0 for w in weights):
        errs.append(f"weights must be finite and >= 0, got {weights}")
    elif not sum(weights) > 0:
        errs.append(f"weights must not all be 0, got {weights}")
    return errs


def read(path: str | Path) -> EnsembleCard:
    """The card at ``path``, every member verified by sha256; a CardError lists everything wrong with it."""
    path = Path(path)
    bad = regular_file(path, "ensemble card", MAX_CARD_BYTES)
    if bad:
        raise CardError(f"{path}: {bad}")
    try:
        d = json.loads(path.read_text())
        members = d["members"]
        if not isinstance(members, list) or not all(isinstance(m, dict) for m in members):
            raise TypeError("members must be a list of {path, sha256} objects")
        rel = [str(m["path"]) for m in members]
        shas = [m["sha256"] for m in members]
        if not all(isinstance(s, str) and len(s) == 64 for s in shas):
            raise TypeError("every member needs its sha256 (64 hex digits)")
        weights = [float(w) for w in d["weights"]]
        tta: str | tuple[str, ...] = str(d["tta"])
        if tta == PER_MEMBER:
            tta = tuple(str(m["tta"]) for m in members)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CardError(f"{path}: not a readable ensemble card ({type(e).__name__}: {e}); it needs members "
                        f"[{{path, sha256}}] (and each member's tta when tta is {PER_MEMBER!r}), weights and tta — "
                        f"write one with `nox -s evaluate -- A B --choose-weights --card NAME{SUFFIX}`") from e
    problems = []
    if len(members) < 2:
        problems.append(f"{len(members)} member(s); an ensemble needs >= 2")
    problems += check_weights(weights, len(members))
    for t in ((tta,) if isinstance(tta, str) else tta):
        if t not in tta_mod.MODES:
            problems.append(f"tta {t!r} is not one of {list(tta_mod.MODES)}")
    paths = []
    for r, sha in zip(rel, shas):
        p = (path.parent / r).resolve()
        paths.append(p)
        why = regular_file(p, f"member {r}", MAX_MEMBER_BYTES)
        if why:
            problems.append(why.replace(f" {p} is missing", f" is missing (looked for {p})"))
        elif (got := sha256_file(p)) != sha:
            problems.append(f"member {r} has changed (sha256 {got[:12]}… ≠ the card's {sha[:12]}…)")
    if problems:
        raise CardError(f"{path}: " + "; ".join(problems) + " — restore the members or re-choose the weights")
    return EnsembleCard(path=path, members=tuple(paths), sha256=tuple(shas), weights=tuple(weights), tta=tta, raw=d)
