"""A field user's first day (issue 19): each finding as a test that fails on the old code."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pointd.record import analysis

ROOT = Path(__file__).resolve().parents[1]
SIM_TOML = ROOT / "config" / "sim.toml"


# -- 1. `pointd analyze` of a `pointd sim --config ... --record` recording ---------------------


def test_config_sim_recording_carries_targets_and_truth(tmp_path: Path) -> None:
    from pointd.sim.runner import run_with_config

    out = tmp_path / "cfg.mcap"
    run_with_config(
        "study3d", str(SIM_TOML), 0, lambda _line: None, time_limit_s=2.0, record=str(out)
    )
    data = analysis.load_session(out)
    assert set(data.targets) >= {"T1", "T2", "T3"}
    assert data.order[:3] == ("T1", "T2", "T3")
    assert data.tracks and all(t.source == "truth" for t in data.tracks.values())
    analysis.analyze_session(data)  # no KeyError


def test_clears_of_unrecorded_targets_are_no_crash() -> None:
    t = np.linspace(0.0, 10.0, 51)
    track = analysis.Track(t, np.zeros((51, 3)), "truth")
    data = analysis.SessionData(
        path="x.mcap",
        info={"task_hint": "study3d"},
        tracks={"cf1": track},
        events=[{"t": 1.0, "kind": "engaged", "data": {"robot": "cf1"}}],
        order=("T1", "T2"),
        result={"cleared": [{"target": "T1", "t": 2.0}, {"target": "T2", "t": 6.0}]},
    )
    res = analysis.analyze_session(data)
    assert res.segments == [] and "T1" in res.segmentation
