"""CI math against hand values (P = 0.70, N = 3589, z = 2.33) and scipy; McNemar on constructed cases; latency
summaries; pairing of predictions by image key."""

import math

import numpy as np
import pytest
from scipy import stats as st

from ferry import stats
from profiles import measure

N, P, Z = 3589, 0.70, 2.33


def test_normal_ci_hand_value():
    # p ± z sqrt(p(1-p)/n) = 0.70 ± 2.33 * sqrt(0.21 / 3589) = 0.70 ± 2.33 * 0.0076493 = 0.70 ± 0.017823
    lo, hi = stats.normal_ci(P * N, N, Z)
    assert lo == pytest.approx(0.682177, abs=2e-6)
    assert hi == pytest.approx(0.717823, abs=2e-6)


def test_wilson_ci_hand_value():
    # centre = (p + z²/2n) / (1 + z²/n) = 0.7007563 / 1.0015127 = 0.6996980
    # half   = z sqrt(p(1-p)/n + z²/4n²) / (1 + z²/n) = 2.33 * 0.00765621 / 1.0015127 = 0.0178120
    lo, hi = stats.wilson_ci(P * N, N, Z)
    assert (lo + hi) / 2 == pytest.approx(0.699698, abs=2e-6)
    assert (hi - lo) / 2 == pytest.approx(0.017812, abs=2e-6)
    assert lo == pytest.approx(0.681886, abs=3e-6) and hi == pytest.approx(0.717510, abs=3e-6)


@pytest.mark.parametrize("k,n", [(2512, 3589), (56 // 2, 56), (0, 56), (56, 56), (1, 7)])
@pytest.mark.parametrize("level", [0.95, 0.98])
def test_wilson_matches_scipy(k, n, level):
    z = st.norm.ppf(0.5 + level / 2)
    ref = st.binomtest(k, n).proportion_ci(confidence_level=level, method="wilson")
    lo, hi = stats.wilson_ci(k, n, z)
    assert lo == pytest.approx(ref.low, abs=1e-12) and hi == pytest.approx(ref.high, abs=1e-12)


def test_accuracy_summary_uses_both_z():
    correct = np.zeros(N, bool)
    correct[:2512] = True
    s = stats.accuracy_summary(correct)
    assert s["n"] == N and s["correct"] == 2512
    assert (s["ci98_low"], s["ci98_high"]) == stats.wilson_ci(2512, N, 2.33)
    assert (s["ci95_low"], s["ci95_high"]) == stats.wilson_ci(2512, N, 1.96)
    assert (s["normal_ci98_low"], s["normal_ci98_high"]) == stats.normal_ci(2512, N, 2.33)
    assert s["ci98_high"] - s["ci98_low"] > s["ci95_high"] - s["ci95_low"]


def _pairs(b: int, c: int, both: int, neither: int):
    a = np.r_[np.ones(b, bool), np.zeros(c, bool), np.ones(both, bool), np.zeros(neither, bool)]
    m = np.r_[np.zeros(b, bool), np.ones(c, bool), np.ones(both, bool), np.zeros(neither, bool)]
    return a, m


def test_mcnemar_constructed():
    # 10 discordant pairs all one way: p = 2 * 0.5^10
    t = stats.paired_test(*_pairs(10, 0, 80, 10))
    assert (t.b, t.c, t.n) == (10, 0, 100)
    assert t.p_value == pytest.approx(2 * 0.5 ** 10)
    # b = 3, c = 1: p = 2 * P(X <= 1 | n=4) = 2 * 5/16
    assert stats.paired_test(*_pairs(3, 1, 50, 46)).p_value == pytest.approx(0.625)
    # balanced discordance: no evidence of a difference
    t = stats.paired_test(*_pairs(7, 7, 50, 36))
    assert t.p_value == pytest.approx(1.0) and t.diff == 0
    # no discordant pairs at all
    assert stats.paired_test(*_pairs(0, 0, 90, 10)).p_value == 1.0
    # against scipy's exact binomial for a larger case
    t = stats.paired_test(*_pairs(61, 38, 2400, 1090))
    assert t.p_value == pytest.approx(st.binomtest(38, 99, 0.5).pvalue)


def test_paired_difference_ci_hand_value():
    # b = 10, c = 4, n = 100: diff = -0.06, var = (14 - 36/100) / 100² -> se = 0.0369324
    t = stats.paired_test(*_pairs(10, 4, 70, 16))
    se = math.sqrt((14 - 36 / 100) / 100 ** 2)
    assert t.diff == pytest.approx(-0.06)
    assert t.diff_ci95 == pytest.approx((-0.06 - 1.96 * se, -0.06 + 1.96 * se))
    assert t.diff_ci98 == pytest.approx((-0.06 - 2.33 * se, -0.06 + 2.33 * se))
    assert t.diff_ci98[0] == pytest.approx(-0.146053, abs=1e-6)


def test_per_class_recall_ci():
    cm = np.array([[40, 16], [5, 95]])
    r = stats.per_class_recall_ci(cm)
    assert r[0]["n"] == 56 and r[0]["recall"] == pytest.approx(40 / 56)
    assert (r[0]["ci_low"], r[0]["ci_high"]) == stats.wilson_ci(40, 56, 2.33)


def test_latency_summary():
    x = np.random.default_rng(0).gamma(4.0, 0.5, 1000)
    s = stats.latency_summary(x)
    assert s["runs"] == 1000
    assert s["p95_ms"] == pytest.approx(np.percentile(x, 95))
    assert s["median_ms"] == pytest.approx(np.median(x))
    assert s["p95_ci95_low_ms"] <= s["p95_ms"] <= s["p95_ci95_high_ms"]
    assert s["p95_rel_halfwidth"] < 0.1  # 1000 runs: a stable p95
    with pytest.raises(ValueError, match=">= 20"):
        stats.latency_summary(x[:5])
    assert "p95_round_ci95_low_ms" not in s and "p95_round_ci95_low_ms" not in stats.latency_summary(x, [1000])


def test_round_bootstrap_ci_of_the_p95_holds_the_drift_between_rounds():
    """Twenty rounds of 50 runs. Drawn alike, the round CI and the order-statistic CI both hold the p95 and are of
    one size; with each round's level drifting (as a shared host does), the runs are not independent, the
    order-statistic CI stays narrow, and only the round CI widens to the spread of the rounds' p95s."""
    rng = np.random.default_rng(1)
    alike = 0.6 + rng.gamma(4.0, 0.02, 1000)  # a face's timings: a tight body (sd 0.04 ms) and a right tail
    s = stats.latency_summary(alike, [50] * 20)
    assert s["p95_round_ci95_low_ms"] <= s["p95_ms"] <= s["p95_round_ci95_high_ms"]
    iid_w, round_w = s["p95_ci95_high_ms"] - s["p95_ci95_low_ms"], s["p95_round_ci95_high_ms"] - s["p95_round_ci95_low_ms"]
    assert 0.4 < round_w / iid_w < 2.5
    drift = alike + np.repeat(rng.normal(0.0, 0.1, 20), 50)  # each round's own level, as on the EPYC
    d = stats.latency_summary(drift, [50] * 20)
    d_iid = d["p95_ci95_high_ms"] - d["p95_ci95_low_ms"]
    assert d["p95_round_ci95_high_ms"] - d["p95_round_ci95_low_ms"] > 2 * d_iid
    assert stats.round_bootstrap_p95_ci(drift, [50] * 20) == stats.round_bootstrap_p95_ci(drift, [50] * 20)  # seeded
    with pytest.raises(ValueError, match="summing to the 1000 samples"):
        stats.round_bootstrap_p95_ci(drift, [50] * 19)
    with pytest.raises(ValueError, match=">= 2 positive"):
        stats.round_bootstrap_p95_ci(drift, [1000])


def test_paired_matches_items_by_key(tmp_path):
    keys = np.array([f"test/happy/PublicTest_{i}.jpg" for i in range(50)])
    y = np.arange(50) % 7
    ref_pred = y.copy()
    ref_pred[:10] = (y[:10] + 1) % 7  # reference wrong on 0..9
    cand_pred = y.copy()
    cand_pred[5:25] = (y[5:25] + 1) % 7  # candidate wrong on 5..24
    np.savez(tmp_path / "a.npz", keys=keys, y_true=y, y_pred=ref_pred)
    perm = np.random.default_rng(1).permutation(50)  # candidate saved in another order
    np.savez(tmp_path / "b.npz", keys=keys[perm], y_true=y[perm], y_pred=cand_pred[perm])
    r = measure.paired(tmp_path / "a.npz", tmp_path / "b.npz")
    assert (r["n"], r["a_only"], r["b_only"]) == (50, 15, 5)  # ref right & cand wrong: 10..24; converse: 0..4
    assert r["diff"] == pytest.approx(-10 / 50) and r["unmatched"] == 0
    np.savez(tmp_path / "c.npz", keys=np.array(["other"]), y_true=y[:1], y_pred=y[:1])
    with pytest.raises(measure.MeasureError, match="share no image keys"):
        measure.paired(tmp_path / "a.npz", tmp_path / "c.npz")
