"""Localization trials on the daemon's own path: the real Engine, one simulated person, one robot.

A trial is one session of the thesis's protocol as pointd runs it: a robot whose frame is
unknown takes off to 1.0-1.5 m, 1.2-4 m from the person at a bearing within +-60 deg of where
they face (the distances of the thesis's sessions, fig. 4.6); the person (a pointd.sim.population
Person) watches and follows it; `command("localize")` starts the pattern, and the trial ends
when the engine accepts a frame (the `identified` event) or gives up. Scored with the 4.4.4
head-error metric against the robot's true frame. The samples and odometry of the same session
are kept, so the thesis method (4.4.2: BFGS from zero on the first `thesis_window_s` seconds,
rays paired with the odometry at their own times) runs on exactly the data the engine saw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from pointd.core.calibration import BodyCalibration
from pointd.core.engine import Engine, InteractionConfig
from pointd.core.interaction import to_h, to_r
from pointd.core.localization import pair_by_time
from pointd.core.pointing import BodyModel, PointingModel
from pointd.core.settings import SafetyConfig
from pointd.runtime import calibrations
from pointd.sim.population import Person
from pointd.sim.scenarios import USER, RobotSetup, Scenario, World

ROBOT = "cf1"
DISTANCE = (1.2, 4.0)
BEARING_DEG = 60.0
ALTITUDE = (1.0, 1.5)
#: Odometry noise per 30 Hz step: the thesis's "bad" VO (4.4.3), the one its figures stress.
ODOMETRY_SIGMA = 0.005


@dataclass
class Trial:
    """What one trial produced: the engine's decision and the session's raw data."""

    person: int
    session: int
    accepted: bool
    time_to_accept_s: float | None
    head_error_m: float | None
    lag_s: float | None
    ray_t: np.ndarray = field(repr=False)
    quats: np.ndarray = field(repr=False)
    pose_t: np.ndarray = field(repr=False)
    poses: np.ndarray = field(repr=False)
    frame: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    height: float = 1.83


def head_error(true_frame: tuple, est_frame: tuple, height: float) -> float:
    """4.4.4: horizontal distance from the user of their head mapped through the estimate."""
    head_r = to_r(true_frame, np.array([0.0, 0.0, height]))
    p = to_h(tuple(est_frame), head_r)
    return float(math.hypot(p[0], p[1]))


def _setup(rng: np.random.Generator) -> tuple[RobotSetup, float]:
    dist = float(rng.uniform(*DISTANCE))
    bearing = math.radians(float(rng.uniform(-BEARING_DEG, BEARING_DEG)))
    altitude = float(rng.uniform(*ALTITUDE))
    frame = (
        float(rng.uniform(-5.0, 5.0)),
        float(rng.uniform(-5.0, 5.0)),
        0.0,
        float(rng.uniform(-math.pi, math.pi)),
    )
    start = (dist * math.cos(bearing), dist * math.sin(bearing), 0.0)
    setup = RobotSetup(
        ROBOT, start, frame, known=False, odometry_sigma=ODOMETRY_SIGMA, takeoff_height=altitude
    )
    return setup, altitude


def calibrate_person(person: Person, seed: int = 99) -> dict | None:
    """Body calibration of `person` through the real engine flow (the user gave their height,
    then ran `pointctl calibrate`): a robot with a known frame 2.5 m away visits 4 positions.
    The stored-calibration dict, or None if the engine refused the fit."""
    rng = np.random.default_rng([0xCA1, person.seed, seed])
    bearing = float(rng.uniform(-0.6, 0.6))
    start = (2.5 * math.cos(bearing), 2.5 * math.sin(bearing), 0.0)
    setup = RobotSetup(ROBOT, start, (0.0, 0.0, 0.0, 0.0), known=True, takeoff_height=1.3)
    sc = Scenario(
        name="calibration",
        description="body calibration",
        robots=(setup,),
        targets=(),
        order=(),
        interaction=InteractionConfig(land_by_pointing=False),
        safety=SafetyConfig(geofence_min=(-6.0, -6.0, 0.0), geofence_max=(6.0, 6.0, 3.0)),
        true_body=person.body,
        model_body=BodyModel.from_height(person.height, person.handedness),
        person=person.traits(),
    )
    world = World(sc, seed=int(rng.integers(2**31)))
    world.engine.command("takeoff", {"robot": ROBOT}, world.t)
    world.watch = ROBOT
    world.person.follow()
    started = False
    while world.t < 90.0:
        world.step()
        if not started and world.state(ROBOT) == "autonomous":
            world.engine.command("calibrate", {"body": True}, world.t)
            started = True
        for e in world.new_events:
            if e.kind == "body_calibrated":
                return e.data["calibration"]
            if e.kind == "refused" and started:
                return None
    return None


def run_trial(
    person: Person,
    session: int,
    interaction: InteractionConfig | None = None,
    model_body: BodyModel | None = None,
    *,
    follow_lead_s: float = 1.5,
    record_s: float | None = None,
    calibration: dict | None = None,
) -> Trial:
    """One session of `person` (seeded by person and session) through the real Engine.

    `model_body` is the body the engine is configured with (default: from the person's
    stature, as `[users.body] height = ...` gives); `interaction` its interaction settings.
    With `record_s`, the engine is kept from accepting and the session is recorded for that
    many seconds of pattern instead: the data the same session gives any other method (the
    simulation is deterministic, so up to the engine's acceptance both runs are identical).
    `calibration` (calibrate_person's result) configures the user as a stored one would.
    """
    rng = np.random.default_rng([0x7A1, person.seed, session])
    setup, altitude = _setup(rng)
    ic = interaction if interaction is not None else InteractionConfig()
    if record_s is not None:
        ic = replace(ic, loc_residual_deg=1e-9, loc_max_duration_s=max(record_s + 1.0, 2.0))
    body = model_body if model_body is not None else BodyModel.from_height(
        person.height, person.handedness
    )
    traits = person.traits()
    sc = Scenario(
        name="trial",
        description="localization trial",
        robots=(setup,),
        targets=(),
        order=(),
        interaction=replace(ic, land_by_pointing=False),
        safety=SafetyConfig(geofence_min=(-6.0, -6.0, 0.0), geofence_max=(6.0, 6.0, 3.0)),
        true_body=person.body,
        model_body=body,
        person=traits,
        time_limit_s=ic.loc_max_duration_s + 15.0,
    )
    config = sc.engine_config()
    if calibration is not None:
        spec = calibrations.apply(config.users[0], BodyCalibration.from_dict(calibration))
        config = replace(config, users=(spec,))
    world = World(sc, seed=int(rng.integers(2**31)), engine=Engine(config))
    eng = world.engine
    eng.command("takeoff", {"robot": ROBOT}, world.t)
    world.watch = ROBOT
    world.person.follow()
    t_loc = None
    while world.t < sc.time_limit_s:
        world.step()
        if t_loc is None:
            if world.state(ROBOT) == "autonomous":
                t_loc = world.t + follow_lead_s
            continue
        if world.t >= t_loc:
            break
    if t_loc is None:
        raise RuntimeError(f"robot did not take off (person {person.seed}, session {session})")
    eng.command("localize", {"user": USER}, world.t)
    t0 = world.t
    ray_t, quats, pose_t, poses = [], [], [], []
    found: dict | None = None
    robot = world.robots[ROBOT]
    end = t0 + (ic.loc_max_duration_s + 1.0 if record_s is None else record_s + 2 * world.dt)
    while world.t < end:
        world.step()
        u = eng.core.users[USER]
        if u.sample is not None:
            ray_t.append(u.sample.t)
            quats.append(u.sample.q)
        pose_t.append(world.t - world.dt)  # the pose the robot reported this step
        poses.append(robot.odometry_position.copy())
        kinds = world.kinds()
        if "identified" in kinds:
            found = next(e.data | {"t": e.t} for e in world.new_events if e.kind == "identified")
            break
        if "refused" in kinds and u.phase != "localizing":
            break
    accepted = found is not None
    return Trial(
        person=person.seed,
        session=session,
        accepted=accepted,
        time_to_accept_s=(found["t"] - t0) if accepted else None,
        head_error_m=head_error(setup.frame, found["frame"], person.height) if accepted else None,
        lag_s=found.get("lag_s") if accepted else None,
        ray_t=np.asarray(ray_t) - t0,
        quats=np.asarray(quats).reshape(-1, 4),
        pose_t=np.asarray(pose_t) - t0,
        poses=np.asarray(poses).reshape(-1, 3),
        frame=setup.frame,
        height=person.height,
    )


def session_pairs(
    trial: Trial, model: PointingModel, window_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(times, origins, directions, robot positions) of the first `window_s` seconds of a
    trial's localization, rays through `model`, paired with the odometry at their times."""
    keep = trial.ray_t <= window_s + 1e-9
    t, q = trial.ray_t[keep], trial.quats[keep]
    _, ui = np.unique(t, return_index=True)  # one ray per sample (a tick may repeat one)
    t, q = t[ui], q[ui]
    origins, dirs = model.rays(q)
    valid, pts = pair_by_time(t, trial.pose_t, trial.poses, 0.0, 0.5)
    return t[valid], origins[valid], dirs[valid], pts
