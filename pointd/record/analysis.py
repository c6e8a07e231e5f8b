"""Session analysis: the thesis's measures computed from MCAP recordings (ch. 3.4-3.5, 4.4.4, 6.4).

`load_session(path)` reads one recording (pointd.record.recorder topics) into compact arrays: the
robots' trajectories in the user frame {H} (ground truth `/sim/truth/<robot>` when the
recording has it, else the engine's `/robot/<robot>/state` position_h), the events, the
localization progress from `/state`, the targets and the session metadata.
`analyze_session(data)` then splits the flight into target segments and computes, with the
metric definitions of pointd.core.metrics:

* task "targets" (3D study, ch. 3.4): a target is reached when the robot stays 2 s inside its
  confirmation zone (10 cm horizontally and 20 cm along z); one segment per pair of
  consecutive reached targets, time to target = time between them, path = the flown
  trajectory in between, distance to target = 3D distance;
* task "landing" (ch. 6.4.1): one segment per landing, from the moment the robot has moved
  20 cm from its start until the land command; the path runs to the landed position; the
  landing error is split into radial and tangential parts w.r.t. the user; distance to
  target is horizontal (the targets are on the floor);
* localization: residual and estimate over time, and, when the true T_hr is known (the
  simulator records it), the estimate's error over time and at identification, including
  the head-point error of ch. 4.4.4.

`compare(analyses, group=..., subject=...)` gives per-subject medians and means per group
(Table 3.1) and the paired Wilcoxon signed-rank test between two groups. All functions but
`load_session` are pure.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from pointd.core import metrics
from pointd.core.interaction import to_h, to_r
from pointd.core.metrics import CLEAR_HOLD_S, HEAD, ZONE_HORIZONTAL, ZONE_VERTICAL

log = logging.getLogger(__name__)

#: Segment metrics compared across sessions: key -> attribute of metrics.Segment.
SEGMENT_METRICS = {"relative_length": "relative_length", "time_to_target_s": "time_to_target"}
#: Landing metrics compared across sessions (absolute values of the signed parts).
LANDING_METRICS = ("landing_error_m", "landing_radial_abs_m", "landing_tangential_abs_m")
#: Departure distance that starts a landing-study segment (ch. 6.4.1's t_0), m.
DEPARTURE_M = 0.2


# ----------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Track:
    """A robot's trajectory in {H}: times (N,) and positions (N, 3), and where it came from."""

    times: np.ndarray
    positions: np.ndarray
    source: str  # "truth" (simulation / motion capture) or "estimate" (engine's T_hr)

    def between(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """Times and positions with t0 <= t <= t1."""
        m = (self.times >= t0 - 1e-9) & (self.times <= t1 + 1e-9)
        return self.times[m], self.positions[m]

    def at(self, t: float) -> np.ndarray:
        """The last recorded position at or before `t` (the first one if `t` precedes all)."""
        i = int(np.searchsorted(self.times, t + 1e-9, side="right")) - 1
        return self.positions[max(i, 0)]


@dataclass(frozen=True)
class LocalizationTrace:
    """The localization of one robot: estimates of T_hr over time and how it ended."""

    robot: str
    times: np.ndarray
    residual_deg: np.ndarray
    estimates: np.ndarray  # (N, 4): x, y, z, yaw
    uncertainty: np.ndarray
    truth: tuple[float, float, float, float] | None = None
    started_t: float | None = None
    identified_t: float | None = None
    ended_t: float | None = None
    identified_frame: tuple[float, float, float, float] | None = None
    identified_residual_deg: float | None = None

    def errors(self) -> dict[str, np.ndarray] | None:
        """Estimate error over time against the true frame (None without ground truth)."""
        if self.truth is None or len(self.estimates) == 0:
            return None
        return frame_errors(self.estimates, self.truth)

    def final(self) -> dict:
        """JSON-able summary: identification time, residual, and final errors if truth is known."""
        out: dict = {
            "robot": self.robot,
            "samples": int(len(self.times)),
            "identified": self.identified_t is not None,
            "started_t": self.started_t,
            "identified_t": self.identified_t,
            "residual_deg": self.identified_residual_deg,
            "frame": None if self.identified_frame is None else list(self.identified_frame),
            "truth": None if self.truth is None else list(self.truth),
        }
        times = self.times
        end = self.ended_t if self.ended_t is not None else (times[-1] if len(times) else None)
        start = self.started_t if self.started_t is not None else (times[0] if len(times) else None)
        out["duration_s"] = None if start is None or end is None else float(end - start)
        est = self.identified_frame
        if est is None and len(times):  # the last estimate before localization ended
            i = (
                len(times) - 1
                if end is None
                else max(0, int(np.searchsorted(times, end + 1e-9)) - 1)
            )
            est = tuple(float(v) for v in self.estimates[i])
        if self.truth is not None and est is not None:
            e = frame_errors(np.asarray([est]), self.truth)
            out.update({k: float(v[0]) for k, v in e.items()})
        return out


@dataclass
class SessionData:
    """What a recording holds that the analysis needs (compact arrays, no raw messages)."""

    path: str
    info: dict
    tracks: dict[str, Track]
    events: list[dict]
    targets: dict[str, np.ndarray] = field(default_factory=dict)
    order: tuple[str, ...] = ()
    landing_spot: np.ndarray | None = None
    localization: list[LocalizationTrace] = field(default_factory=list)
    result: dict | None = None
    truncated: bool = False


@dataclass(frozen=True)
class SegmentTrace:
    """One analysed segment: its metrics plus the samples the plots need."""

    segment: metrics.Segment
    robot: str
    times: np.ndarray  # seconds since the segment's t0
    positions: np.ndarray  # the path (N, 3) in {H}
    distance: np.ndarray  # distance to the target at `times`
    start: np.ndarray
    target: np.ndarray

    def to_dict(self) -> dict:
        """JSON-able metrics of the segment."""
        return {"robot": self.robot, **self.segment.to_dict()}


@dataclass
class SessionAnalysis:
    """The measures of one session."""

    path: str
    info: dict
    task: str
    track_source: str
    segmentation: str
    segments: list[SegmentTrace]
    landing: metrics.LandingError | None = None
    localization: list[LocalizationTrace] = field(default_factory=list)
    targets: dict[str, np.ndarray] = field(default_factory=dict)
    tracks: dict[str, Track] = field(default_factory=dict)
    truncated: bool = False

    @property
    def name(self) -> str:
        """The recording's file name without extension."""
        return Path(self.path).stem

    def summary(self) -> dict:
        """Median/mean/min/max per metric over the segments (pointd.core.metrics)."""
        return metrics.summarize_segments([s.segment for s in self.segments])

    def to_dict(self) -> dict:
        """JSON-able form of everything but the sample arrays."""
        return {
            "path": self.path,
            "info": {k: v for k, v in self.info.items() if k != "engine_config"},
            "task": self.task,
            "track_source": self.track_source,
            "segmentation": self.segmentation,
            "truncated": self.truncated,
            "segments": [s.to_dict() for s in self.segments],
            "summary": self.summary(),
            "landing": None if self.landing is None else asdict(self.landing),
            "localization": [loc.final() for loc in self.localization],
        }


# ----------------------------------------------------------------------------- reading


def _array(rows: Sequence[Sequence[float]], width: int) -> np.ndarray:
    return np.asarray(rows, dtype=float).reshape(-1, width)


def _track(times: list[float], points: list[list[float]], source: str) -> Track:
    t = np.asarray(times, dtype=float)
    p = _array(points, 3)
    order = np.argsort(t, kind="stable")
    return Track(t[order], p[order], source)


def _localization(
    states: Sequence[tuple[float, Mapping]], events: Sequence[dict], truth: Mapping[str, tuple]
) -> list[LocalizationTrace]:
    """Localization traces from `/state` snapshots and `identified` events."""
    rows: dict[str, list[tuple[float, float, list[float], float]]] = {}
    for t, snap in states:
        for robot, loc in (snap.get("localization") or {}).items():
            est = loc.get("estimate")
            if est is None or loc.get("residual_deg") is None:
                continue
            unc = loc.get("uncertainty")
            rows.setdefault(robot, []).append(
                (t, float(loc["residual_deg"]), list(est), math.nan if unc is None else float(unc))
            )
    ident: dict[str, dict] = {}
    started: dict[str, float] = {}
    ended: dict[str, float] = {}
    for e in events:
        d = e.get("data") or {}
        if e["kind"] == "localizing":
            for robot in d.get("robots") or []:
                started.setdefault(robot, float(e["t"]))
        elif e["kind"] == "identified" and d.get("robot") is not None:
            ident.setdefault(d["robot"], e)
            for other in d.get("others") or {}:
                ended.setdefault(other, float(e["t"]))
    out = []
    for robot in sorted(set(rows) | set(ident)):
        e = ident.get(robot)
        end = float(e["t"]) if e is not None else ended.get(robot)
        # /state keeps showing the last estimate after the localization ended: cut it there
        r = [x for x in rows.get(robot, []) if end is None or x[0] <= end + 1e-9]
        frame = None if e is None or e["data"].get("frame") is None else e["data"]["frame"]
        out.append(
            LocalizationTrace(
                robot,
                np.asarray([x[0] for x in r], dtype=float),
                np.asarray([x[1] for x in r], dtype=float),
                _array([x[2] for x in r], 4),
                np.asarray([x[3] for x in r], dtype=float),
                truth=truth.get(robot),
                started_t=started.get(robot),
                ended_t=end,
                identified_t=None if e is None else float(e["t"]),
                identified_frame=None if frame is None else tuple(float(v) for v in frame),
                identified_residual_deg=None if e is None else e["data"].get("residual_deg"),
            )
        )
    return out


def load_session(path: str | Path, progress: Callable[[float], None] | None = None) -> SessionData:
    """Read a recording into a `SessionData` (`progress(fraction)` while reading).

    A file cut short keeps what was written (`truncated`); ValueError if nothing is readable.
    """
    from pointd.record.recorder import read_recording

    rec = read_recording(path, progress=progress)
    if rec.truncated and not rec.messages:
        raise ValueError(f"{path}: no messages (not an MCAP recording?)")
    info = dict(rec.session)
    for name, meta in rec.metadata.items():  # the MCAP metadata record mirrors the session
        if name == "pointd":
            for k, v in meta.items():
                info.setdefault(k, v)
    truth_t: dict[str, list[float]] = {}
    truth_p: dict[str, list[list[float]]] = {}
    est_t: dict[str, list[float]] = {}
    est_p: dict[str, list[list[float]]] = {}
    events: list[dict] = []
    states: list[tuple[float, Mapping]] = []
    scenario: dict = {}
    result = None
    for m in rec.messages:
        topic, data = m.topic, m.data
        if m.encoding != "json" or not isinstance(data, dict):
            continue
        if topic.startswith("/sim/truth/") and data.get("position_h") is not None:
            robot = topic[len("/sim/truth/") :]
            truth_t.setdefault(robot, []).append(float(data["t"]))
            truth_p.setdefault(robot, []).append(data["position_h"])
        elif topic.startswith("/robot/") and topic.endswith("/state"):
            if data.get("position_h") is not None:
                robot = topic[len("/robot/") : -len("/state")]
                est_t.setdefault(robot, []).append(float(data["t"]))
                est_p.setdefault(robot, []).append(data["position_h"])
        elif topic == "/events":
            events.append(data)
        elif topic == "/state":
            states.append((float(data.get("t", 0.0)), data))
        elif topic == "/sim/scenario":
            scenario = data
        elif topic == "/sim/result":
            result = data
    tracks = {r: _track(truth_t[r], truth_p[r], "truth") for r in truth_t}
    for r in est_t:
        tracks.setdefault(r, _track(est_t[r], est_p[r], "estimate"))
    targets = scenario.get("targets") or info.get("targets") or {}
    truth_frames = {
        r["name"]: tuple(float(v) for v in r["frame"])
        for r in scenario.get("robots", [])
        if r.get("frame") is not None
    }
    truth_frames.update(
        {k: tuple(float(x) for x in v) for k, v in (info.get("truth_frames") or {}).items()}
    )
    spot = scenario.get("landing_spot") or info.get("landing_spot")
    if "scenario" in info and isinstance(info["scenario"], str):
        info.setdefault("task_hint", info["scenario"])
    events.sort(key=lambda e: e.get("t", 0.0))
    return SessionData(
        path=str(path),
        info=info,
        tracks=tracks,
        events=events,
        targets={k: np.asarray(v, dtype=float) for k, v in targets.items()},
        order=tuple(scenario.get("order") or info.get("order") or ()),
        landing_spot=None if spot is None else np.asarray(spot, dtype=float),
        localization=_localization(states, events, truth_frames),
        result=result,
        truncated=rec.truncated,
    )


# ----------------------------------------------------------------------------- pure parts


def frame_errors(estimates: np.ndarray, truth: Sequence[float]) -> dict[str, np.ndarray]:
    """Errors of T_hr estimates (N, 4) against the true frame.

    `translation_m`: horizontal distance of the translations; `yaw_deg`: wrapped yaw
    difference (absolute); `head_m`: the ch. 4.4.4 metric, the horizontal distance between
    the user's head top (0, 0, 1.83) and that point taken into {R} with the true frame and
    back into {H} with the estimate.
    """
    est = np.asarray(estimates, dtype=float).reshape(-1, 4)
    tr = tuple(float(v) for v in truth)
    head_r = to_r(tr, HEAD)
    trans = np.hypot(est[:, 0] - tr[0], est[:, 1] - tr[1])
    yaw = np.abs((est[:, 3] - tr[3] + math.pi) % (2 * math.pi) - math.pi)
    head = np.array([math.hypot(*(to_h(tuple(e), head_r)[:2] - HEAD[:2])) for e in est])
    return {"translation_m": trans, "yaw_deg": np.degrees(yaw), "head_m": head}


def zone_clears(
    times: np.ndarray,
    positions: np.ndarray,
    targets: Sequence[tuple[str, np.ndarray]],
    *,
    start: float = -math.inf,
    horizontal: float = ZONE_HORIZONTAL,
    vertical: float = ZONE_VERTICAL,
    hold_s: float = CLEAR_HOLD_S,
) -> list[tuple[str, float]]:
    """When each target (in order) was cleared: `hold_s` continuously inside its zone.

    The zone is the 3D study's confirmation zone (ch. 3.4 step 6): within `horizontal` of
    the target's centre in the horizontal plane and within `vertical` along z. Targets are
    cleared one after the other; the search for the next one starts after the previous
    clear (and after `start`). Stops at the first target never cleared.
    """
    t = np.asarray(times, dtype=float)
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    out: list[tuple[str, float]] = []
    after = start
    for name, target in targets:
        c = np.asarray(target, dtype=float)
        inside = (np.hypot(p[:, 0] - c[0], p[:, 1] - c[1]) <= horizontal) & (
            np.abs(p[:, 2] - c[2]) <= vertical
        )
        entered = None
        cleared = None
        for i in np.flatnonzero(t > after + 1e-9):
            if not inside[i]:
                entered = None
                continue
            if entered is None:
                entered = t[i]
            if t[i] - entered >= hold_s - 1e-9:
                cleared = float(t[i])
                break
        if cleared is None:
            break
        out.append((name, cleared))
        after = cleared
    return out


def _trace(
    seg: metrics.Segment,
    robot: str,
    track: Track,
    t0: float,
    t1: float,
    path_end: float,
    start: np.ndarray,
    target: np.ndarray,
    horizontal: bool,
) -> SegmentTrace:
    """A SegmentTrace with the distance-to-target curve over [t0, t1]."""
    tt, pp = track.between(t0, t1)
    d = pp - target
    dist = np.hypot(d[:, 0], d[:, 1]) if horizontal else np.linalg.norm(d, axis=1)
    _, path = track.between(t0, path_end)
    return SegmentTrace(seg, robot, tt - t0, path, dist, start, target)


def target_segments(
    track: Track, robot: str, targets: Mapping[str, np.ndarray], clears: Sequence[tuple[str, float]]
) -> list[SegmentTrace]:
    """Segments of the 3D study between consecutively cleared targets (ch. 3.4.1).

    `clears` are (target, time) in order: recorded ones (`recorded_clears`) or those of the
    zone rule (`zone_clears`).
    """
    out = []
    for i in range(1, len(clears)):
        (a, t0), (b, t1) = clears[i - 1], clears[i]
        _, path = track.between(t0, t1)
        seg = metrics.segment(i, (a, b), path, targets[a], targets[b], t0, t1)
        out.append(_trace(seg, robot, track, t0, t1, t1, targets[a], targets[b], False))
    return out


def recorded_clears(data: SessionData) -> list[tuple[str, float]]:
    """Target clear times the recording states itself, in order ([] if none).

    `target_cleared` events (data: {target}) win; else the simulator's result (`cleared`),
    the equivalent of the thesis's logged target state transitions.
    """
    ev = [
        (str(e["data"]["target"]), float(e["t"]))
        for e in data.events
        if e["kind"] == "target_cleared" and "target" in (e.get("data") or {})
    ]
    if ev:
        return ev
    result = data.result or {}
    t0 = float(result.get("clock_start_s") or 0.0)  # result times count from the run's start
    cleared = result.get("cleared") or []
    return [(str(c["target"]), t0 + float(c["t"])) for c in cleared if "target" in c and "t" in c]


def landing_segments(
    track: Track,
    robot: str,
    events: Sequence[dict],
    targets: Mapping[str, np.ndarray],
    order: Sequence[str],
    user: Sequence[float] = (0.0, 0.0),
) -> list[SegmentTrace]:
    """Segments of the landing study (ch. 6.4.1), one per landing of `robot`.

    Segment k goes from target order[k-1] to order[k]. Its start pose is where the robot
    was when it was engaged (else when it became airborne) after the previous landing;
    t_0 is when it first was `DEPARTURE_M` away from it, t_1 the land command (the
    `landing` event; the touchdown if there is none). The path runs from t_0 to touchdown,
    where the landing error is taken.
    """
    mine = [e for e in events if (e.get("data") or {}).get("robot") == robot]
    out: list[SegmentTrace] = []
    begin = -math.inf
    k = 1
    for e in mine:
        if e["kind"] != "landed" or k >= len(order):
            continue
        t_land = float(e["t"])
        window = [x for x in mine if begin < x["t"] <= t_land]
        engaged = [x["t"] for x in window if x["kind"] == "engaged"]
        airborne = [x["t"] for x in window if x["kind"] == "airborne"]
        t_start = engaged[-1] if engaged else (airborne[0] if airborne else begin)
        if not math.isfinite(t_start):
            t_start = float(track.times[0])
        origin = track.at(t_start)
        tt, pp = track.between(t_start, t_land)
        t0 = metrics.departure_time(tt, pp, origin, DEPARTURE_M)
        cmd = [x["t"] for x in window if x["kind"] == "landing" and x["t"] >= t_start]
        t1 = float(cmd[-1]) if cmd else t_land
        begin = t_land
        if t0 is None or t1 < t0:
            log.info("segment %d of %s: no departure before the land command; skipped", k, robot)
            k += 1
            continue
        a, b = order[k - 1], order[k]
        _, path = track.between(t0, t_land)
        seg = metrics.segment(k, (a, b), path, targets[a], targets[b], t0, t1)
        le = metrics.landing_error(track.at(t_land), targets[b], user)
        seg = replace(seg, landing=le)
        out.append(_trace(seg, robot, track, t0, t1, t_land, targets[a], targets[b], True))
        k += 1
    return out


def detect_task(data: SessionData) -> str:
    """ "landing" (floor targets, ch. 6.4.1), "targets" (3D study) or "none" (no targets)."""
    hint = str(data.info.get("task") or data.info.get("task_hint") or "")
    if hint in ("landing", "targets"):
        return hint
    if hint == "study3d":
        return "targets"
    if not data.targets or len(data.order) < 2:
        return "none"
    zs = [float(v[2]) for v in data.targets.values()]
    return "landing" if max(abs(z) for z in zs) < 0.05 else "targets"


def _main_robot(data: SessionData) -> str | None:
    engaged = [e["data"].get("robot") for e in data.events if e["kind"] == "engaged"]
    for r in engaged:
        if r in data.tracks:
            return r
    return next(iter(data.tracks), None)


def analyze_session(data: SessionData) -> SessionAnalysis:
    """Per-segment metrics, landing error and localization of one session."""
    task = detect_task(data)
    robot = _main_robot(data)
    segments: list[SegmentTrace] = []
    landing = None
    source = "none"
    segmentation = "none"
    if robot is not None:
        track = data.tracks[robot]
        source = track.source
        if task == "targets":
            clears = recorded_clears(data)
            segmentation = "recorded clears"
            if not clears:
                engaged = [
                    e["t"]
                    for e in data.events
                    if e["kind"] == "engaged" and e["data"].get("robot") == robot
                ]
                start = float(engaged[0]) if engaged else -math.inf
                order = [(n, data.targets[n]) for n in data.order if n in data.targets]
                clears = zone_clears(track.times, track.positions, order, start=start)
                segmentation = "zone rule"
            missing = sorted({n for n, _ in clears} - set(data.targets))
            if missing:  # clears of targets whose positions were never recorded: no segments
                segmentation = f"none (no position recorded for target {', '.join(missing)})"
            else:
                segments = target_segments(track, robot, data.targets, clears)
            landed = [
                e["t"]
                for e in data.events
                if e["kind"] == "landed" and e["data"].get("robot") == robot
            ]
            if data.landing_spot is not None and landed:
                landing = metrics.landing_error(track.at(float(landed[-1])), data.landing_spot)
        elif task == "landing":
            segmentation = "landings"
            segments = landing_segments(track, robot, data.events, data.targets, data.order)
    return SessionAnalysis(
        path=data.path,
        info=data.info,
        task=task,
        track_source=source,
        segmentation=segmentation,
        segments=segments,
        landing=landing,
        localization=data.localization,
        targets=data.targets,
        tracks=data.tracks,
        truncated=data.truncated,
    )


def analyze_recording(
    path: str | Path, progress: Callable[[float], None] | None = None
) -> SessionAnalysis:
    """`analyze_session(load_session(path))`."""
    return analyze_session(load_session(path, progress))


# ----------------------------------------------------------------------------- curves


def mean_curve(
    curves: Sequence[tuple[np.ndarray, np.ndarray]], dt: float = 0.1, hold: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mean of curves (times, values) on a common grid of step `dt` from 0.

    Each curve is linearly interpolated. With `hold` a curve that ended keeps its last value
    (the robot stays at the target it reached), so the mean does not jump when the shorter
    segments end; without, a curve contributes only while it lasts. Returns the grid, the
    mean and the number of curves still running at each grid time.
    """
    curves = [(np.asarray(t, float), np.asarray(v, float)) for t, v in curves if len(t)]
    if not curves:
        return np.zeros(0), np.zeros(0), np.zeros(0, dtype=int)
    end = max(float(t[-1]) for t, _ in curves)
    grid = np.arange(0.0, end + dt / 2, dt)
    total = np.zeros_like(grid)
    used = np.zeros(grid.shape, dtype=int)
    running = np.zeros(grid.shape, dtype=int)
    for t, v in curves:
        live = (grid >= t[0] - 1e-9) & (grid <= t[-1] + 1e-9)
        take = (grid >= t[0] - 1e-9) if hold else live
        total[take] += np.interp(grid[take], t, v)  # np.interp holds the end values
        used[take] += 1
        running[live] += 1
    mean = np.full(grid.shape, np.nan)
    np.divide(total, used, out=mean, where=used > 0)
    return grid, mean, running


# ----------------------------------------------------------------------------- across sessions


def meta_value(info: Mapping, key: str) -> object | None:
    """A session value by dotted key (e.g. "subject", "engine_config.interaction.clutch")."""
    cur: object = info
    for part in key.split("."):
        if isinstance(cur, Mapping) and part in cur:
            cur = cur[part]
        elif isinstance(cur, str) and cur[:1] in "{[":  # MCAP metadata values are JSON text
            import json

            try:
                cur = json.loads(cur)
            except ValueError:
                return None
            if not isinstance(cur, Mapping) or part not in cur:
                return None
            cur = cur[part]
        else:
            return None
    return cur


def session_values(a: SessionAnalysis) -> dict[str, list[float]]:
    """The per-segment values of every compared metric in one session."""
    out = {k: [getattr(s.segment, attr) for s in a.segments] for k, attr in SEGMENT_METRICS.items()}
    lands = [s.segment.landing for s in a.segments if s.segment.landing is not None]
    if lands:
        out["landing_error_m"] = [x.error for x in lands]
        out["landing_radial_abs_m"] = [abs(x.radial) for x in lands]
        out["landing_tangential_abs_m"] = [abs(x.tangential) for x in lands]
    return out


def group_label(a: SessionAnalysis, key: str | None, default: str = "all") -> str:
    """The metadata value of `key` for session `a` as a label (`default` if absent or no key)."""
    if key is None:
        return default
    v = meta_value(a.info, key)
    return default if v is None else str(v)


def wilcoxon(x: Sequence[float], y: Sequence[float]) -> dict:
    """Paired Wilcoxon signed-rank test of x vs y (scipy); statistic, p-value and n.

    Pairs where either side is missing are dropped; with fewer than two pairs, or when all
    differences are zero, no test is possible (p is None, with the reason).
    """
    from scipy.stats import wilcoxon as _wilcoxon

    pairs = [
        (a, b)
        for a, b in zip(x, y, strict=True)
        if a is not None and b is not None and math.isfinite(a) and math.isfinite(b)
    ]
    res: dict = {"n": len(pairs), "statistic": None, "p": None}
    if len(pairs) < 2:
        res["reason"] = "fewer than two pairs"
        return res
    xa, ya = np.array(pairs).T
    if np.allclose(xa, ya):
        res["reason"] = "all differences are zero"
        return res
    r = _wilcoxon(xa, ya)
    res.update(statistic=float(r.statistic), p=float(r.pvalue))
    return res


def _stats(values: Sequence[float]) -> dict:
    """metrics.summarize plus the 25th and 75th percentiles (Fig 3.8's error bars)."""
    out = metrics.summarize(values)
    finite = [x for x in values if x is not None and math.isfinite(x)]
    out["p25"] = float(np.percentile(finite, 25)) if finite else None
    out["p75"] = float(np.percentile(finite, 75)) if finite else None
    return out


def compare(
    analyses: Sequence[SessionAnalysis], group: str | None = None, subject: str = "subject"
) -> dict:
    """Per-subject medians and means per group (Table 3.1) and paired Wilcoxon tests.

    Sessions are grouped by the metadata value of `group` (e.g. "interface"; all in one group
    if None) and by `subject` (the file name when a session has no such value). Segments of
    all sessions of a subject in a group are pooled. For each metric the test pairs subjects'
    medians between the first two groups (sorted) that have values of it.
    """
    pooled: dict[str, dict[str, dict[str, list[float]]]] = {}
    for a in analyses:
        g = group_label(a, group, "all")
        s = group_label(a, subject, a.name)
        dst = pooled.setdefault(g, {}).setdefault(s, {})
        for k, v in session_values(a).items():
            dst.setdefault(k, []).extend(v)
    groups = sorted(pooled)
    subjects = sorted({s for g in pooled.values() for s in g})
    table: dict[str, dict[str, dict[str, dict]]] = {}
    for g in groups:
        for s, vals in pooled[g].items():
            table.setdefault(s, {})[g] = {k: _stats(v) for k, v in vals.items()}
    overall = {
        g: {
            k: metrics.summarize([x for vals in pooled[g].values() for x in vals.get(k, [])])
            for k in (*SEGMENT_METRICS, *LANDING_METRICS)
        }
        for g in groups
    }
    tests: dict[str, dict] = {}
    for k in (*SEGMENT_METRICS, *LANDING_METRICS):
        having = [g for g in groups if overall[g][k]["n"]]
        if len(having) < 2:
            continue
        ga, gb = having[0], having[1]

        def med(g: str, s: str, k: str = k) -> float | None:
            return table.get(s, {}).get(g, {}).get(k, {}).get("median")

        x = [med(ga, s) for s in subjects]
        y = [med(gb, s) for s in subjects]
        tests[k] = {"a": ga, "b": gb, "on": "per-subject medians", **wilcoxon(x, y)}
    return {
        "group": group,
        "subject": subject,
        "groups": groups,
        "subjects": subjects,
        "per_subject": table,
        "overall": overall,
        "wilcoxon": tests,
    }
