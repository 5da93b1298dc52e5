"""--stop-by: a deadline for training, parsed from the forms a user types, and the decision to start an epoch."""

from __future__ import annotations

import datetime as dt

import pytest

from ferry import deadline

NOW = dt.datetime(2026, 12, 22, 9, 10, 30).timestamp()  # local time, as the clock form is


@pytest.mark.parametrize("text, expected", [
    ("+90m", NOW + 5400), ("+2h", NOW + 7200), ("+1h30m", NOW + 5400), ("+45s", NOW + 45), ("+0.5h", NOW + 1800),
    ("09:40", dt.datetime(2026, 12, 22, 9, 40).timestamp()),
    ("9:05", dt.datetime(2026, 12, 23, 9, 5).timestamp()),  # already past today: the next one, tomorrow
    ("2026-12-22T11:00", dt.datetime(2026, 12, 22, 11, 0).timestamp()),
    ("1766400000", 1766400000.0),  # epoch seconds: what a CLI writes into the environment for its children
])
def test_parse_reads_a_clock_time_a_duration_an_iso_time_or_epoch_seconds(text, expected):
    assert deadline.parse(text, now=NOW) == pytest.approx(expected)


@pytest.mark.parametrize("text", ["", "+", "soon", "25:00", "9:60", "+5x", "+m", "-1h", "12"])
def test_parse_refuses_anything_else_naming_the_input_and_the_forms(text):
    with pytest.raises(ValueError) as e:
        deadline.parse(text, now=NOW)
    assert repr(text) in str(e.value) and deadline.FORMS in str(e.value)


def test_set_env_writes_the_resolved_instant_and_from_env_reads_it_back(monkeypatch):
    monkeypatch.delenv(deadline.ENV, raising=False)
    assert deadline.from_env() is None and deadline.set_env(None) is None
    at = deadline.set_env("+30m")
    assert at is not None and deadline.from_env() == pytest.approx(at, abs=1)
    monkeypatch.setenv(deadline.ENV, "after lunch")
    with pytest.raises(ValueError, match=deadline.ENV):
        deadline.from_env()


def test_next_epoch_is_the_median_of_the_timed_epochs_else_the_recorded_ones_with_a_margin():
    assert deadline.next_epoch_s([100, 500, 110, 120, 130, 140], [900]) == 130  # the last 5: 500 110 120 130 140
    assert deadline.next_epoch_s([], [300, 310, 320]) == pytest.approx(310 * deadline.FIRST_EPOCH_MARGIN)
    assert deadline.next_epoch_s([], []) is None


def _check(at, timed, recorded=(), now=NOW, epoch=22):
    return deadline.check(at, list(timed), list(recorded), desc="teacher", epoch=epoch, epochs=300,
                          where="run/work", now=now)


def test_check_starts_an_epoch_that_ends_by_the_deadline_and_stops_before_one_that_would_not():
    assert _check(None, [300]) is None  # no deadline: always
    assert _check(NOW + 301, [300]) is None
    assert _check(NOW + 10, []) is None  # nothing timed yet: it starts (it cannot know)
    msg = _check(NOW + 299, [300])
    assert msg.startswith("teacher: stopped before epoch 23 of 300") and "median epoch (300 s)" in msg
    assert "state after epoch 22 is in run/work" in msg and "run the same command again" in msg
    assert "has passed" in _check(NOW - 1, [])
    assert "no epoch had run, so there is no state" in _check(NOW - 1, [], epoch=0)  # a fresh run, too late
    assert _check(NOW + 320, [], [300]) is not None  # resumed: its recorded epoch plus the margin (330 s) won't fit
