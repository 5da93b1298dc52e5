"""The ONNX Runtime threads bench's arithmetic: its percentiles are the profile's, and a variant's ratio to the
default is taken round by round (so the host's drift between rounds cancels), not from the pooled samples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks import bench_ort_threads as bench
from ferry.stats import latency_summary


def test_percentiles_are_the_profiles_own() -> None:
    x = np.random.default_rng(0).gamma(2.0, 0.5, size=400)
    s = latency_summary(x)
    assert bench.p50_p95(x) == (s["median_ms"], s["p95_ms"])
    with pytest.raises(ValueError, match="20"):
        bench.p50_p95(x[:5])


def test_the_ratio_is_the_median_of_per_round_ratios() -> None:
    # the host slows down 2x between rounds; the variant is 0.8x of the default within every round
    rounds = [{"m|2": {"face": 1.0 * k, "face_p95": 2.0 * k}, "m|2-run": {"face": 0.8 * k, "face_p95": 1.5 * k}}
              for k in (1.0, 2.0, 4.0)]
    assert bench.ratio_to(rounds, "m|2-run", "m|2", "face") == pytest.approx(0.8)
    assert bench.ratio_to(rounds, "m|2-run", "m|2", "face_p95") == pytest.approx(0.75)
    # one round in which the variant alone was disturbed does not move the median of the per-round ratios
    rounds[2]["m|2-run"]["face"] = 40.0
    assert bench.ratio_to(rounds, "m|2-run", "m|2", "face") == pytest.approx(0.8)


def test_a_series_missing_from_every_round_has_no_ratio() -> None:
    rounds = [{"m|2": {"face": 1.0}, "m|1": {"face": 2.0}}]
    assert math.isnan(bench.ratio_to(rounds, "m|1", "m|2", "pipeline_total"))
    assert math.isnan(bench.ratio_to(rounds, "m|1", "m|absent", "face"))
    assert bench.ratio_to(rounds, "m|1", "m|2", "face") == pytest.approx(2.0)


def test_too_few_runs_are_refused_before_anything_runs(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        bench.main([str(tmp_path / "m.onnx"), "--frames", "5", "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    assert "at least 20 timings" in capsys.readouterr().err
