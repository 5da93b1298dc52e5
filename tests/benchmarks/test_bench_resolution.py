"""The resolution bench's arithmetic: its size list is checked, rounds rotate the sizes, and a size's latency ratio
is taken round by round (so the host's drift between rounds cancels)."""

from __future__ import annotations

import pytest

from benchmarks import bench_resolution as bench


def test_sizes_are_parsed_and_bad_lists_name_the_fix() -> None:
    assert bench.parse_sizes("48,44, 40") == [48, 44, 40]
    for bad in ("48,x", "48,48", "4", ""):
        with pytest.raises(SystemExit, match="--sizes"):
            bench.parse_sizes(bad)


def test_every_size_leads_one_round_in_turn() -> None:
    sizes = [48, 44, 40]
    assert [bench.rotated(sizes, r)[0] for r in range(4)] == [48, 44, 40, 48]
    assert sorted(bench.rotated(sizes, 2)) == sorted(sizes)


def test_the_ratio_is_the_median_of_per_round_ratios() -> None:
    # the host slows 3x between rounds; 40 px is 0.7x of 48 px within every round but one disturbed round
    rounds = [{48: 1.0 * k, 40: 0.7 * k} for k in (1.0, 2.0, 3.0)] + [{48: 1.0, 40: 5.0}]
    assert bench.round_ratio(rounds, 40, 48) == pytest.approx(0.7)
    assert bench.round_ratio(rounds, 48, 48) == 1.0
