"""A wall-clock deadline for training: stop at an epoch boundary before the session ends, so nothing is lost.

A session on the shared machine ends after a fixed time and kills what runs; a training killed mid-epoch loses
the epoch in flight (minutes on 2 cores). With ``--stop-by WHEN`` (every training CLI: the stages' and
``pipeline.run``'s) or ``FERRY_STOP_BY=WHEN`` in the environment (``nox -s distill``, torchrun's ranks), the
trainer starts an epoch only when, by the median of the epochs it has timed, that epoch ends by the deadline.
Otherwise it stops with the resume state of the last finished epoch on disk, logs when and why, and the CLI
exits 75 (EX_TEMPFAIL: "unfinished, try again"); the same command continues the run later:

    python -m optimize.teacher --config recipes/teacher_vgg48_crop300.toml --out artifacts/teachers/vgg48_crop300 \\
        --stop-by 09:40; python -m optimize.state keep artifacts/teachers/vgg48_crop300 --recipe ...

The deadline cuts training epochs (teacher, distillation, a prune step's recovery); the work between them (a KD
cache's build, export, quantisation) runs to its end. Under ``nox`` the exit 75 shows as a failed command.

WHEN is a clock time ``HH:MM`` (local time; the next such time, so 00:30 said at 23:00 is tomorrow), a duration
from now ``+90m`` / ``+2h`` / ``+1h30m`` / ``+45s``, or an ISO date-time ``2026-12-22T09:40``. The CLIs write the
resolved instant into the environment as epoch seconds, so every process of a run shares one deadline.
"""

from __future__ import annotations

import datetime as dt
import os
import re
import statistics
import time

ENV = "FERRY_STOP_BY"
EXIT_UNFINISHED = 75  # EX_TEMPFAIL (sysexits.h)
FORMS = "HH:MM, +90m, +2h, +1h30m, +45s or 2026-12-22T09:40"
RECENT = 5  # epochs whose median predicts the next one
FIRST_EPOCH_MARGIN = 1.1  # a resumed run's recorded epoch_s leaves out validation and the save: add 10 %

_DURATION = re.compile(r"^\+(?:(\d+(?:\.\d+)?)h)?(?:(\d+(?:\.\d+)?)m)?(?:(\d+(?:\.\d+)?)s)?$")


class StopBy(RuntimeError):
    """Training stopped at an epoch boundary because the next epoch would end after the deadline; its resume state
    is on disk and the same command continues it."""


def parse(text: str, now: float | None = None) -> float:
    """WHEN (see the module's doc) -> the deadline as epoch seconds; a ValueError names the input and the forms."""
    now = time.time() if now is None else now
    s = str(text).strip()
    if re.fullmatch(r"\d{9,}(\.\d+)?", s):  # epoch seconds, as the CLIs pass it on through the environment
        return float(s)
    m = _DURATION.fullmatch(s)
    if m and any(m.groups()):
        h, mi, se = (float(g) if g else 0.0 for g in m.groups())
        return now + h * 3600 + mi * 60 + se
    m = re.fullmatch(r"(\d{1,2}):(\d{2})", s)
    if m and int(m.group(1)) < 24 and int(m.group(2)) < 60:
        base = dt.datetime.fromtimestamp(now)
        at = base.replace(hour=int(m.group(1)), minute=int(m.group(2)), second=0, microsecond=0)
        if at.timestamp() <= now:
            at += dt.timedelta(days=1)
        return at.timestamp()
    try:
        return dt.datetime.fromisoformat(s).timestamp()
    except ValueError:
        pass
    raise ValueError(f"--stop-by {text!r}: not a time; give {FORMS}")


def from_env(now: float | None = None) -> float | None:
    """The deadline ``FERRY_STOP_BY`` names, or None when it is unset or empty."""
    raw = os.environ.get(ENV, "").strip()
    if not raw:
        return None
    try:
        return parse(raw, now)
    except ValueError as e:
        raise ValueError(f"{ENV}={raw!r}: not a time; give {FORMS}") from e


def set_env(text: str | None) -> float | None:
    """Resolve a CLI's ``--stop-by`` now and write it into the environment (epoch seconds) for this process and its
    children; None leaves the environment as it is. Returns the deadline."""
    if text is None:
        return from_env()
    at = parse(text)
    os.environ[ENV] = f"{at:.0f}"
    return at


def clock(ts: float) -> str:
    return dt.datetime.fromtimestamp(ts).strftime("%Y-%m-%d %H:%M:%S")


def next_epoch_s(timed: list[float], recorded: list[float]) -> float | None:
    """How long the next epoch is expected to take: the median of the last epochs this process timed whole
    (training, validation, save), else of the run's recorded training times (a resumed run) plus a margin for
    validation and the save, else None (nothing timed yet)."""
    if timed:
        return statistics.median(timed[-RECENT:])
    if recorded:
        return statistics.median(recorded[-RECENT:]) * FIRST_EPOCH_MARGIN
    return None


def check(deadline: float | None, timed: list[float], recorded: list[float], *, desc: str, epoch: int, epochs: int,
          where: str, now: float | None = None) -> str | None:
    """Why epoch ``epoch + 1`` must not start (it would not end by ``deadline``, or the deadline has passed) — the
    :class:`StopBy` message — or None when it may."""
    if deadline is None:
        return None
    now = time.time() if now is None else now
    need = next_epoch_s(timed, recorded)
    ends = now + (need or 0.0)
    if now < deadline and ends <= deadline:
        return None
    why = (f"the deadline {clock(deadline)} has passed" if now >= deadline else
           f"by the median epoch ({need:.0f} s) it would end at {clock(ends)}, after the deadline {clock(deadline)}")
    kept = (f"the state after epoch {epoch} is in {where}: run the same command again to continue" if epoch else
            "no epoch had run, so there is no state: run the command again with a later deadline")
    return f"{desc}: stopped before epoch {epoch + 1} of {epochs} at {clock(now)}: {why}; {kept}"
