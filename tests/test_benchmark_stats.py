"""The localization benchmark's statistics: paired intervals and the verdicts built on them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import localization as bench


def test_paired_ci_of_a_constant_shift_is_that_shift():
    b = np.random.default_rng(1).exponential(1.0, 200)
    for q in (50, 90):
        lo, hi = bench.paired_ci(b + 0.25, b, q)
        assert lo == pytest.approx(0.25) and hi == pytest.approx(0.25)


def test_paired_ci_covers_the_true_difference_and_is_reproducible():
    rng = np.random.default_rng(2)
    covered = 0
    for _ in range(40):
        b = rng.exponential(1.0, 100)
        a = b * rng.uniform(0.9, 1.1, 100)  # same cases, no systematic difference
        lo, hi = bench.paired_ci(a, b, 50)
        covered += lo <= 0.0 <= hi
        assert bench.paired_ci(a, b, 50) == [lo, hi]
    assert covered >= 30  # a 90% interval; 40 draws


def _cell(pointd_med: float, ci: list[float]) -> dict:
    row = {f"{m}_{k}": 1.0 for m in bench.METHODS for k in ("median_m", "p90_m")}
    row |= {
        f"{m}_{k}": [-0.1, 0.1]
        for m in bench.METHODS
        for k in ("median_diff_ci_m", "p90_diff_ci_m")
    }
    row |= {
        "pointd_median_m": pointd_med,
        "pointd_median_diff_ci_m": ci,
        "pointd_residual_not_worse": 1.0,
    }
    return row


def test_verdict_separates_noise_from_a_real_loss():
    tie = bench.verdicts({"cells": {"0.005@1": _cell(1.05, [-0.02, 0.12])}})
    assert "none significantly" in tie[0] and "0.005@1" in tie[0]
    loss = bench.verdicts({"cells": {"0.005@1": _cell(1.05, [0.01, 0.12])}})
    assert "significantly (paired 90% CI above 0) in ['0.005@1']" in loss[0]
    win = bench.verdicts({"cells": {"0.005@1": _cell(0.95, [-0.1, 0.0])}})
    assert "<= thesis in every cell" in win[0]


def test_quick_run_writes_the_intervals(tmp_path):
    out = tmp_path / "loc.json"
    argv = ["--replicas", "4", "--durations", "1", "--pattern-durations", "2", "--out", str(out)]
    assert bench.main(argv) == 0
    res = json.loads(out.read_text())
    pat = res["patterns"]["0.005@2"]
    assert pat["n"] == 4 and all(0.0 <= pat[f"{m}_id_rate"] <= 1.0 for m in bench.METHODS)
    assert 0.0 <= pat["pointd_id4_rate"] <= 1.0 and np.isfinite(pat["pointd_median_m"])
    assert len(res["raw"]["patterns/0.005@2"]["pointd_id4"]) == 4
    assert any(
        v.startswith("identification, daemon patterns, sigma=0.005, 2 s") for v in res["verdicts"]
    )
    cell = res["cells"]["0.005@1"]
    for m in ("pointd", "pointd+lag", "pointd+noise"):
        for stat in ("median", "p90"):
            lo, hi = cell[f"{m}_{stat}_diff_ci_m"]
            assert np.isfinite(lo) and np.isfinite(hi) and lo <= hi
    assert any(v.startswith("accuracy pointd vs thesis") for v in res["verdicts"])
