"""Per-face tracks and temporal smoothing."""

from __future__ import annotations

import numpy as np
import pytest

from ferry_robot import LABELS
from ferry_robot.track import TrackConfig, Tracker

HAPPY, SAD = LABELS.index("happy"), LABELS.index("sad")


def probs(top: int, p: float) -> np.ndarray:
    v = np.full(len(LABELS), (1.0 - p) / (len(LABELS) - 1), np.float32)
    v[top] = p
    return v


def test_smoothing_stops_flicker() -> None:
    tr = Tracker(TrackConfig())
    rng = np.random.RandomState(0)
    shown, raw = [], []
    for t in range(90):  # a happy face whose raw top class flips to sad on ~20 % of frames
        p = probs(SAD, 0.5) if rng.rand() < 0.2 else probs(HAPPY, 0.6)
        (track,) = tr.update([(100 + t % 3, 80, 90, 90)], p[None])
        shown.append(track.label)
        raw.append(int(np.argmax(p)))
    raw_switches = sum(a != b for a, b in zip(raw, raw[1:]))
    shown_switches = sum(a != b for a, b in zip(shown, shown[1:]))
    assert raw_switches >= 20
    assert shown_switches == 0 and shown[-1] == HAPPY
    assert len(tr.tracks) == 1 and tr.tracks[0].id == 1  # one identity despite the jitter


def test_sustained_change_switches_within_a_few_frames() -> None:
    tr = Tracker(TrackConfig())
    for _ in range(10):
        tr.update([(100, 80, 90, 90)], probs(HAPPY, 0.8)[None])
    switched_at = None
    for t in range(10):
        (track,) = tr.update([(100, 80, 90, 90)], probs(SAD, 0.8)[None])
        if track.label == SAD:
            switched_at = t
            break
    assert switched_at is not None and switched_at <= 4  # 4th frame: ~130 ms at 30 FPS
    np.testing.assert_allclose(track.probs.sum(), 1.0, atol=1e-5)


def test_two_faces_keep_their_identities_and_lost_tracks_expire() -> None:
    tr = Tracker(TrackConfig(max_missed=2))
    a, b = tr.update([(10, 10, 80, 80), (300, 50, 80, 80)], np.stack([probs(HAPPY, .9), probs(SAD, .9)]))
    ids = (a.id, b.id)
    for t in range(5):  # faces move and come in swapped order: ids follow the boxes, not the order
        tb, ta = tr.update([(300 + 3 * t, 50, 80, 80), (10 + 3 * t, 10, 80, 80)],
                           np.stack([probs(SAD, .9), probs(HAPPY, .9)]))
        assert (ta.id, tb.id) == ids
        assert (LABELS[ta.label], LABELS[tb.label]) == ("happy", "sad")
    for _ in range(3):  # face b leaves
        (ta,) = tr.update([(25, 10, 80, 80)], probs(HAPPY, .9)[None])
    assert [t.id for t in tr.tracks] == [ids[0]]
    (new,) = tr.update([(25, 10, 80, 80), (300, 50, 80, 80)], np.stack([probs(HAPPY, .9), probs(SAD, .9)]))[1:]
    assert new.id not in ids  # a returning face after expiry is a new track


def test_track_config_validation() -> None:
    with pytest.raises(ValueError, match="alpha"):
        TrackConfig(alpha=0.0)
