"""Tests of `pointd analyze`: recordings with known geometry, simulated sessions, the report."""

from __future__ import annotations

import io
import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from pointd.cli.main import cli
from pointd.core import metrics
from pointd.record import analysis
from pointd.record.analysis import (
    SessionAnalysis,
    SessionData,
    analyze_recording,
    analyze_session,
    compare,
    frame_errors,
    load_session,
    mean_curve,
    meta_value,
    zone_clears,
)
from pointd.record.recorder import Recorder
from pointd.record.report import PLOTS, ReadProgress, run_cli, write_report
from pointd.sim.runner import run_scenario

HZ = 50
HEAD = (0.0, 0.0, 1.83)


# ----------------------------------------------------------------------------- helpers


def polyline(waypoints: list[tuple[float, tuple[float, float, float]]]) -> tuple:
    """Samples at 50 Hz of a piecewise-linear trajectory through (time, point) waypoints."""
    wt = np.array([w[0] for w in waypoints])
    wp = np.array([w[1] for w in waypoints], dtype=float)
    t = np.arange(0, int(round(wt[-1] * HZ)) + 1) / HZ
    p = np.stack([np.interp(t, wt, wp[:, i]) for i in range(3)], axis=1)
    return t, p


def write(
    path: Path,
    *,
    scenario: dict,
    robot: str,
    track: tuple,
    events: list[tuple[float, str, dict]] = (),
    states: list[tuple[float, dict]] = (),
    meta: dict | None = None,
    snapshot: tuple[float, Path] | None = None,
    topic: str = "/sim/truth/{}",
) -> Path:
    """An MCAP recording in pointd's topics (through the real Recorder), in time order.

    `snapshot=(t, copy)`: at time t flush and copy the unfinished file, as a kill leaves it.
    """
    rec = Recorder(path, metadata=meta or {"kind": "test"})
    rec.log("/sim/scenario", 0.0, {"t": 0.0, **scenario})
    msgs = [
        (t, 0, topic.format(robot), {"t": t, "position_h": list(p)})
        for t, p in zip(*track, strict=True)
    ]
    msgs += [(t, 1, "/events", {"t": t, "kind": k, "data": d}) for t, k, d in events]
    msgs += [(t, 2, "/state", {"t": t, **s}) for t, s in states]
    for t, _, topic, msg in sorted(msgs, key=lambda m: (m[0], m[1])):
        if snapshot is not None and t >= snapshot[0]:
            rec.flush()
            snapshot[1].write_bytes(path.read_bytes())
            snapshot = None
        rec.log(topic, float(t), msg)
    rec.finish()
    return path


TARGETS = {"A": (1.0, 0.0, 1.0), "B": (2.0, 1.5, 1.5), "C": (0.5, 1.5, 0.5)}


@pytest.fixture(scope="module")
def targets_recording(tmp_path_factory) -> Path:
    """3D-study-like session: A held, detour to B, held; to C, dips in and out once, held."""
    wp = [
        (0.0, TARGETS["A"]),
        (3.0, TARGETS["A"]),
        (5.0, (2.0, 0.0, 1.0)),
        (8.0, (2.0, 1.5, 1.0)),
        (9.0, TARGETS["B"]),
        (12.0, TARGETS["B"]),
        (15.0, (0.5, 1.5, 1.5)),
        (16.0, TARGETS["C"]),
        (16.5, TARGETS["C"]),
        (17.0, (0.5, 1.5, 1.0)),
        (17.5, TARGETS["C"]),
        (21.0, TARGETS["C"]),
    ]
    scenario = {"targets": {k: list(v) for k, v in TARGETS.items()}, "order": ["A", "B", "C"]}
    path = tmp_path_factory.mktemp("rec") / "targets.mcap"
    meta = {"kind": "test", "subject": "s1", "interface": "pointing"}
    return write(path, scenario=scenario, robot="cf1", track=polyline(wp), meta=meta)


TRUTH = (0.5, -0.3, 0.0, 0.4)
ESTIMATE = (0.8, 0.1, 0.02, 0.45)
LAND_TARGETS = {"1": (2.0, 0.0, 0.0), "2": (0.0, 2.0, 0.0)}
LANDED_XY = (0.1, 2.3)  # target 2 + 0.3 radial (beyond) - 0.1 tangential (to the right)


@pytest.fixture(scope="module")
def landing_recording(tmp_path_factory) -> Path:
    """Landing-study-like session: localize, fly from target 1 to near target 2, land."""
    start = (2.0, 0.0, 1.0)
    above = (*LANDED_XY, 1.0)
    wp = [(0.0, (2.0, 0.0, 0.0)), (1.0, start), (3.0, start), (6.0, above), (6.5, above)]
    wp += [(7.5, (*LANDED_XY, 0.0)), (9.0, (*LANDED_XY, 0.0))]
    events = [
        (1.0, "airborne", {"robot": "bebop"}),
        (1.5, "localizing", {"user": "u", "robots": ["bebop"]}),
        (3.0, "identified", {"robot": "bebop", "frame": list(ESTIMATE), "residual_deg": 0.7}),
        (3.0, "engaged", {"robot": "bebop", "how": "localized"}),
        (6.5, "landing", {"robot": "bebop"}),
        (7.5, "landed", {"robot": "bebop"}),
    ]
    far = [5.0, 5.0, 0.0, 2.0]
    states = [
        (
            t,
            {
                "localization": {
                    "bebop": {
                        "residual_deg": 2.0 - t / 2,
                        "estimate": far if t < 2.5 else list(ESTIMATE),
                        "uncertainty": 0.1,
                    }
                }
            },
        )
        for t in np.arange(20, 41) / 10  # 2.0 .. 4.0 s: shown on after the identification too
    ]
    scenario = {
        "targets": {k: list(v) for k, v in LAND_TARGETS.items()},
        "order": ["1", "2"],
        "robots": [{"name": "bebop", "frame": list(TRUTH)}],
    }
    path = tmp_path_factory.mktemp("rec") / "landing.mcap"
    meta = {"kind": "test", "subject": "s1", "interface": "pointing"}
    return write(
        path,
        scenario=scenario,
        robot="bebop",
        track=polyline(wp),
        events=events,
        states=states,
        meta=meta,
    )


# ----------------------------------------------------------------------------- known geometry


def test_targets_session_segments_from_the_zone_rule(targets_recording):
    a = analyze_recording(targets_recording)
    assert a.task == "targets" and a.segmentation == "zone rule" and a.track_source == "truth"
    assert [(s.segment.start, s.segment.end) for s in a.segments] == [("A", "B"), ("B", "C")]
    ab, bc = (s.segment for s in a.segments)
    # A is held from t=0: cleared at 2.0. B is entered on the climb when z >= 1.3 (t = 8.6),
    # cleared 2 s later. C: entered at z <= 0.7 (15.8), left at 16.7, re-entered at 17.3.
    assert ab.time_to_target == pytest.approx(10.6 - 2.0, abs=0.021)
    assert ab.path_length == pytest.approx(1.0 + 1.5 + 0.5, abs=1e-6)
    assert ab.straight == pytest.approx(math.sqrt(1 + 1.5**2 + 0.5**2))
    assert ab.relative_length == pytest.approx(3.0 / math.sqrt(3.5), abs=1e-6)
    assert bc.time_to_target == pytest.approx(19.3 - 10.6, abs=0.041)
    assert bc.path_length == pytest.approx(1.5 + 1.0 + 0.5 + 0.5, abs=1e-6)
    # distance-to-target curves start at the previous target and end inside the zone
    first = a.segments[0]
    assert first.times[0] == pytest.approx(0.0)
    assert first.distance[0] == pytest.approx(math.sqrt(3.5))
    assert first.distance[-1] == pytest.approx(0.0, abs=1e-9)
    assert a.landing is None and a.localization == []


def test_engine_estimate_is_used_without_ground_truth(tmp_path):
    wp = [(0.0, TARGETS["A"]), (3.0, TARGETS["A"]), (4.0, TARGETS["B"]), (7.0, TARGETS["B"])]
    scenario = {"targets": {k: list(v) for k, v in TARGETS.items()}, "order": ["A", "B"]}
    path = write(
        tmp_path / "est.mcap",
        scenario=scenario,
        robot="cf1",
        track=polyline(wp),
        topic="/robot/{}/state",
    )
    a = analyze_recording(path)
    assert a.track_source == "estimate" and len(a.segments) == 1
    assert a.segments[0].segment.path_length == pytest.approx(math.dist(TARGETS["A"], TARGETS["B"]))


def test_zone_clears_resets_when_the_robot_leaves():
    t = np.arange(0, 400) / HZ
    p = np.zeros((len(t), 3))
    p[(t >= 1.0) & (t < 2.5), 0] = 0.05  # inside (within 10 cm) for 1.5 s: not enough
    p[(t >= 2.5) & (t < 3.0), 0] = 0.5  # out
    p[t >= 3.0, 2] = 0.19  # inside again (within 20 cm along z) from t = 3
    p[t < 1.0, 0] = 1.0
    clears = zone_clears(t, p, [("X", np.zeros(3)), ("Y", np.array([5.0, 0, 0]))])
    assert clears == [("X", pytest.approx(5.0))]  # Y never reached: the search stops


def test_landing_session_time_length_and_error(landing_recording):
    a = analyze_recording(landing_recording)
    assert a.task == "landing" and a.segmentation == "landings"
    (s,) = a.segments
    seg = s.segment
    d = math.dist((2.0, 0.0), LANDED_XY)  # the horizontal leg at constant speed d / 3 s
    t0 = 3.0 + 3.0 * 0.2 / d
    assert seg.time_to_target == pytest.approx(6.5 - t0, abs=0.021)
    assert seg.path_length == pytest.approx(d - 0.2 + 1.0, abs=0.03)
    assert seg.straight == pytest.approx(math.dist(LAND_TARGETS["1"], LAND_TARGETS["2"]))
    le = seg.landing
    assert le.error == pytest.approx(math.hypot(0.3, 0.1), abs=1e-9)
    assert le.radial == pytest.approx(0.3, abs=1e-9)
    assert le.tangential == pytest.approx(-0.1, abs=1e-9)
    # horizontal distance to target 2 over [t0, t1]: from ~|P1 - P2| down to the landing offset
    assert s.distance[0] == pytest.approx(math.dist((2.0, 0.0), (0.0, 2.0)) - 0.2, abs=0.05)
    assert s.distance[-1] == pytest.approx(math.hypot(0.3, 0.1), abs=1e-9)


def _head_error(est, truth) -> float:
    """The 4.4.4 metric written out: head (0,0,1.83) to {R} with truth, back with the estimate."""
    xt, yt, _, at = truth
    xe, ye, _, ae = est
    dx, dy = HEAD[0] - xt, HEAD[1] - yt
    rx, ry = math.cos(at) * dx + math.sin(at) * dy, -math.sin(at) * dx + math.cos(at) * dy
    hx = math.cos(ae) * rx - math.sin(ae) * ry + xe
    hy = math.sin(ae) * rx + math.cos(ae) * ry + ye
    return math.hypot(hx - HEAD[0], hy - HEAD[1])


def test_localization_errors_against_the_true_frame(landing_recording):
    a = analyze_recording(landing_recording)
    (loc,) = a.localization
    f = loc.final()
    assert f["identified"] and f["residual_deg"] == pytest.approx(0.7)
    assert f["duration_s"] == pytest.approx(1.5)
    assert f["translation_m"] == pytest.approx(0.5)
    assert f["yaw_deg"] == pytest.approx(math.degrees(0.05))
    assert f["head_m"] == pytest.approx(_head_error(ESTIMATE, TRUTH))
    # the trace stops at the identification although /state shows the estimate on
    assert loc.times[-1] == pytest.approx(3.0) and len(loc.times) == 11
    err = loc.errors()
    assert err["translation_m"][0] == pytest.approx(math.hypot(5.0 - 0.5, 5.3))
    assert err["translation_m"][-1] == pytest.approx(0.5)


# ----------------------------------------------------------------------------- properties


frames = st.tuples(
    st.floats(-5, 5), st.floats(-5, 5), st.floats(-1, 1), st.floats(-math.pi, math.pi)
)


@settings(max_examples=60, deadline=None)
@given(truth=frames, dx=st.floats(-2, 2), dy=st.floats(-2, 2), dyaw=st.floats(-3.1, 3.1))
def test_frame_errors_match_the_written_out_metric(truth, dx, dy, dyaw):
    est = (truth[0] + dx, truth[1] + dy, truth[2], truth[3] + dyaw)
    e = frame_errors(np.array([est, truth]), truth)
    assert e["translation_m"][0] == pytest.approx(math.hypot(dx, dy), abs=1e-9)
    assert e["yaw_deg"][0] == pytest.approx(abs(math.degrees(dyaw)), abs=1e-6)
    assert e["head_m"][0] == pytest.approx(_head_error(est, truth), abs=1e-9)
    assert e["translation_m"][1] == e["yaw_deg"][1] == pytest.approx(0.0, abs=1e-9)
    assert e["head_m"][1] == pytest.approx(0.0, abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    lengths=st.lists(st.integers(2, 60), min_size=1, max_size=5),
    slopes=st.lists(st.floats(-2, 2), min_size=5, max_size=5),
)
def test_mean_curve_of_lines_is_the_mean_line(lengths, slopes):
    curves = []
    for n, k in zip(lengths, slopes, strict=False):
        t = np.arange(n) * 0.1
        curves.append((t, 1.0 + k * t))
    grid, mean, running = mean_curve(curves, dt=0.1, hold=False)
    for i, g in enumerate(grid):
        live = [1.0 + k * g for (t, _), k in zip(curves, slopes, strict=False) if g <= t[-1] + 1e-9]
        assert running[i] == len(live)
        assert mean[i] == pytest.approx(np.mean(live))
    held = mean_curve(curves, dt=0.1, hold=True)[1]
    ends = [1.0 + k * min(grid[-1], t[-1]) for (t, _), k in zip(curves, slopes, strict=False)]
    assert held[-1] == pytest.approx(np.mean(ends))


# ----------------------------------------------------------------------------- across sessions


def _fake(subject: str, interface: str, times: list[float], rel: list[float]) -> SessionAnalysis:
    segs = []
    for i, (tt, r) in enumerate(zip(times, rel, strict=True)):
        seg = metrics.Segment(i + 1, "A", "B", tt, r * 2.0, 2.0, r)
        segs.append(
            analysis.SegmentTrace(
                seg, "cf1", np.zeros(1), np.zeros((1, 3)), np.zeros(1), np.zeros(3), np.zeros(3)
            )
        )
    info = {
        "subject": subject,
        "interface": interface,
        "engine_config": {"interaction": {"clutch": interface == "joystick"}},
    }
    return SessionAnalysis(
        f"{subject}-{interface}.mcap", info, "targets", "truth", "zone rule", segs
    )


def test_compare_per_subject_medians_and_wilcoxon():
    rng = np.random.default_rng(3)
    sessions, med = [], {"joystick": [], "pointing": []}
    for k in range(6):
        for iface, base in (("joystick", 16.0), ("pointing", 14.0)):
            # two sessions per subject and interface: their segments are pooled
            t1, t2 = (list(base + k + rng.normal(0, 1.0, 3)) for _ in range(2))
            r1, r2 = (list(1.5 + rng.uniform(0, 1, 3)) for _ in range(2))
            sessions += [_fake(f"s{k}", iface, t1, r1), _fake(f"s{k}", iface, t2, r2)]
            med[iface].append((np.median(t1 + t2), np.median(r1 + r2), np.mean(t1 + t2)))
    c = compare(sessions, group="interface", subject="subject")
    assert c["groups"] == ["joystick", "pointing"] and len(c["subjects"]) == 6
    s3 = c["per_subject"]["s3"]["pointing"]["time_to_target_s"]
    assert s3["median"] == pytest.approx(med["pointing"][3][0])
    assert s3["mean"] == pytest.approx(med["pointing"][3][2])
    for key, i in (("time_to_target_s", 0), ("relative_length", 1)):
        x = [m[i] for m in med["joystick"]]
        y = [m[i] for m in med["pointing"]]
        ref = stats.wilcoxon(x, y)
        w = c["wilcoxon"][key]
        assert (w["a"], w["b"], w["n"]) == ("joystick", "pointing", 6)
        assert w["p"] == pytest.approx(ref.pvalue) and w["statistic"] == pytest.approx(
            ref.statistic
        )
    # every subject is faster with pointing: the exact two-sided p of 6 same-sign pairs
    assert c["wilcoxon"]["time_to_target_s"]["p"] == pytest.approx(2 / 2**6)
    # a dotted key reaches into the recorded engine config
    by_clutch = compare(sessions, group="engine_config.interaction.clutch")
    assert by_clutch["groups"] == ["False", "True"]


def test_meta_value_reads_nested_and_json_text():
    info = {"subject": "s1", "engine_config": '{"interaction": {"follow_mode": "ground"}}'}
    assert meta_value(info, "subject") == "s1"
    assert meta_value(info, "engine_config.interaction.follow_mode") == "ground"
    assert meta_value(info, "engine_config.interaction.nothing") is None
    assert meta_value(info, "interface") is None


def test_wilcoxon_needs_two_pairs():
    assert analysis.wilcoxon([1.0], [2.0])["p"] is None
    assert (
        analysis.wilcoxon([1.0, None, 3.0], [1.0, 2.0, 3.0])["reason"] == "all differences are zero"
    )


# ----------------------------------------------------------------------------- simulated sessions


def _simulate(tmp_path_factory, name: str, seed: int) -> tuple[Path, dict, SessionData]:
    """Run a scenario recording it; the recording, the simulator's metrics, the read session."""
    path = tmp_path_factory.mktemp("sim") / f"{name}.mcap"
    res = run_scenario(name, seed=seed, record=str(path))
    return path, res, load_session(path)


@pytest.fixture(scope="module")
def sim_landing(tmp_path_factory) -> tuple[Path, dict, SessionData]:
    return _simulate(tmp_path_factory, "landing", 0)


@pytest.fixture(scope="module")
def sim_study3d(tmp_path_factory) -> tuple[Path, dict, SessionData]:
    return _simulate(tmp_path_factory, "study3d", 1)


def test_simulated_landing_matches_the_simulator(sim_landing):
    _, res, data = sim_landing
    a = analyze_session(data)
    assert a.task == "landing" and a.track_source == "truth"
    assert len(a.segments) == res["landings"] == 4
    for s, ref in zip(a.segments, res["segments"], strict=True):
        g = s.segment
        assert (g.start, g.end) == (ref["start"], ref["end"])
        assert g.time_to_target == pytest.approx(ref["time_to_target"], abs=1e-6)
        # the simulator's path starts one tick later (it sees the departure after the step)
        assert g.path_length == pytest.approx(ref["path_length"], abs=0.05)
        assert g.path_length >= ref["path_length"] - 1e-9
        for k in ("error", "radial", "tangential"):
            assert getattr(g.landing, k) == pytest.approx(ref["landing"][k], abs=1e-6)
    # localization from motion: final error from the identified frame vs the scenario's truth
    ident = next(e for e in data.events if e["kind"] == "identified")
    (loc,) = a.localization
    truth = loc.truth
    assert truth == pytest.approx((0.7, -0.4, 0.0, math.radians(35.0)))
    f = loc.final()
    est = ident["data"]["frame"]
    assert f["head_m"] == pytest.approx(_head_error(est, truth))
    assert f["translation_m"] == pytest.approx(math.hypot(est[0] - 0.7, est[1] + 0.4))
    assert f["duration_s"] == pytest.approx(ident["data"]["duration_s"])


def test_simulated_study3d_matches_the_simulator(sim_study3d):
    _, res, data = sim_study3d
    a = analyze_session(data)
    assert a.task == "targets" and a.segmentation == "recorded clears"
    assert len(a.segments) == len(res["segments"]) == 3
    for s, ref in zip(a.segments, res["segments"], strict=True):
        assert s.segment.time_to_target == pytest.approx(ref["time_to_target"], abs=1e-6)
        assert s.segment.path_length == pytest.approx(ref["path_length"], abs=1e-6)
        assert s.segment.relative_length == pytest.approx(ref["relative_length"], abs=1e-6)
    assert a.landing.error == pytest.approx(res["landing"]["error"], abs=1e-6)
    # the thesis's zone rule alone never clears later than the scripted participant did
    track = data.tracks["cf1"]
    order = [(n, data.targets[n]) for n in data.order]
    rule = zone_clears(track.times, track.positions, order, start=res["engaged_at_s"])
    assert [n for n, _ in rule] == [c["target"] for c in res["cleared"]]
    for (_, t), c in zip(rule, res["cleared"], strict=True):
        assert t <= c["t"] + 1e-9


def test_recorded_clears_put_result_times_back_on_the_recording_clock():
    """A run on configured devices records on the monotonic clock; its result counts from the
    run's start and says where that start was (clock_start_s)."""
    result = {
        "clock_start_s": 1234.5,
        "cleared": [{"target": "T1", "t": 5.0}, {"target": "T2", "t": 9.5}],
    }
    data = SessionData("x.mcap", {}, {}, [], result=result)
    assert analysis.recorded_clears(data) == [("T1", 1239.5), ("T2", 1244.0)]
    # a pure simulation starts at 0 and older results have no clock_start_s
    data = SessionData("x.mcap", {}, {}, [], result={"cleared": [{"target": "T1", "t": 5.0}]})
    assert analysis.recorded_clears(data) == [("T1", 5.0)]


def test_pointd_analyze_on_simulated_recordings(sim_landing, sim_study3d, tmp_path):
    out = tmp_path / "report"
    r = CliRunner().invoke(
        cli,
        [
            "analyze",
            str(sim_landing[0]),
            str(sim_study3d[0]),
            "--out",
            str(out),
            "--group",
            "scenario",
        ],
    )
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "report.json").read_text())
    assert [s["task"] for s in doc["sessions"]] == ["landing", "targets"]
    assert doc["sessions"][0]["segments"][0]["landing"]["radial"] == pytest.approx(
        sim_landing[1]["segments"][0]["landing"]["radial"], abs=1e-6
    )
    assert set(doc["plots"]) == set(PLOTS)
    for name in PLOTS.values():
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "report.md").read_text()
    assert "distance-to-target.png" in md and "| landing | 1: 1->2 |" in md
    assert "[1/2] reading landing.mcap" in r.output  # progress on stderr (mixed by CliRunner)


# ----------------------------------------------------------------------------- report and CLI


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_and_report_on_known_sessions(targets_recording, landing_recording, tmp_path):
    stream = _Tty()
    code = run_cli(
        [str(targets_recording), str(landing_recording)], str(tmp_path), None, "subject", stream
    )
    assert code == 0
    text = stream.getvalue()
    assert "\r[1/2] reading targets.mcap: 100%" in text and "[2/2] reading landing.mcap" in text
    doc = json.loads((tmp_path / "report.json").read_text())
    seg = doc["sessions"][1]["segments"][0]
    assert seg["landing"]["tangential"] == pytest.approx(-0.1, abs=1e-9)
    assert doc["comparison"]["subjects"] == ["s1"]
    assert doc["comparison"]["wilcoxon"] == {}  # one group: nothing to pair
    assert (tmp_path / PLOTS["landing"]).exists() and (tmp_path / PLOTS["localization"]).exists()


def test_recording_cut_short_is_analysed(tmp_path):
    """A recording as a killed daemon leaves it (flushed chunks, no summary) still analyses."""
    cut = tmp_path / "cut.mcap"
    wp = [(0.0, TARGETS["A"]), (3.0, TARGETS["A"]), (4.0, TARGETS["B"]), (9.0, TARGETS["B"])]
    wp += [(10.0, TARGETS["C"]), (20.0, TARGETS["C"])]
    scenario = {"targets": {k: list(v) for k, v in TARGETS.items()}, "order": ["A", "B", "C"]}
    write(
        tmp_path / "full.mcap",
        scenario=scenario,
        robot="cf1",
        track=polyline(wp),
        snapshot=(11.0, cut),
    )
    full, short = analyze_recording(tmp_path / "full.mcap"), analyze_recording(cut)
    assert not full.truncated and short.truncated
    assert len(full.segments) == 2 and len(short.segments) == 1  # C is cleared only after 12 s
    assert short.segments[0].segment.time_to_target == pytest.approx(
        full.segments[0].segment.time_to_target
    )
    written = write_report([short], tmp_path / "out")
    assert "(cut short)" in written["markdown"].read_text()


def test_unreadable_recording_exits_2(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    stream = io.StringIO()
    assert run_cli([str(bad)], str(tmp_path / "out"), stream=stream) == 2
    assert "cannot read" in stream.getvalue() and not (tmp_path / "out").exists()
    prog = ReadProgress(io.StringIO(), 1, 1, "x")
    prog(0.5)  # not a terminal: nothing until done
    assert prog.stream.getvalue() == ""


def test_report_json_has_no_nan(tmp_path):
    """A segment back to its own start has no relative length: null in JSON, '-' in markdown."""
    seg = metrics.Segment(1, "A", "A", 3.0, 2.0, 0.0, math.nan)
    trace = analysis.SegmentTrace(
        seg, "cf1", np.arange(3.0), np.zeros((3, 3)), np.ones(3), np.zeros(3), np.zeros(3)
    )
    a = SessionAnalysis("x.mcap", {}, "targets", "truth", "zone rule", [trace])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an empty panel is drawn without a singular axis
        written = write_report([a], tmp_path)
    doc = json.loads(written["json"].read_text())
    assert doc["sessions"][0]["segments"][0]["relative_length"] is None
    assert doc["sessions"][0]["summary"]["relative_length"]["n"] == 0
    assert "| x | 1: A->A | 3.00 | 2.00 | 0.00 | - |" in written["markdown"].read_text()


def test_report_compares_two_interfaces(tmp_path):
    sessions = []
    for k in range(4):
        sessions.append(_fake(f"s{k}", "joystick", [15.0 + k, 17.0 + k], [2.0, 2.2]))
        sessions.append(_fake(f"s{k}", "pointing", [13.0 + k, 14.0 + k], [1.5, 1.7 + k / 10]))
    written = write_report(sessions, tmp_path, group="interface")
    assert written["subjects"].name == PLOTS["subjects"]
    md = written["markdown"].read_text()
    ref = stats.wilcoxon([16.0 + k for k in range(4)], [13.5 + k for k in range(4)])
    assert f"time to target [s]: joystick vs pointing, n = 4: W = 0.0, p = {ref.pvalue:.3g}" in md
    assert "| s2 | 18.00 / 18.00 | 15.50 / 15.50 |" in md
    doc = json.loads(written["json"].read_text())
    s1 = doc["comparison"]["per_subject"]["s1"]["pointing"]["relative_length"]
    # s1 pointing: [1.5, 1.8]; linear percentiles of two values
    assert (s1["p25"], s1["p75"]) == pytest.approx((1.5 + 0.25 * 0.3, 1.5 + 0.75 * 0.3))
