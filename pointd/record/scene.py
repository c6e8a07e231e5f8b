"""The 3D scene Foxglove shows: user, ray, active surface, robots, localization, safety zones.

`SceneBuilder.update(t, snapshot, setpoints)` turns one engine snapshot (see
`Engine.snapshot`) into a list of plain `Entity` values, all in the user frame
{H} (frame id "H"; several users share it, since their relative pose is unknown).
The builder keeps only what the picture needs over time: each robot's trail and
the rays a localizing user pointed with. `to_scene_update()` encodes entities as
a foxglove `SceneUpdate` (protobuf, schema "foxglove.SceneUpdate") that first
deletes every older entity, so each message is the whole picture and a
recording opens in Foxglove with the same picture as the live view.

Entity ids (stable, so each update replaces the previous one):
``user/<name>`` (body model), ``ray/<name>``, ``surface/<name>`` (the active
workspace surface as a triangle mesh: cylinder, horizontal plane, sphere or
vertical plane), ``robot/<name>`` (body, heading, label), ``trail/<name>``,
``target/<name>`` (the robot's setpoint, mapped into {H}), ``loc/<robot>``
(localization rays of its user and the estimated robot track),
``geofence``, ``keepout``, ``marker/<name>`` (static markers such as scenario
targets) and ``truth/<robot>`` (ground truth, simulation only).

Pure: no I/O, no clock; the mesh helpers are exercised by property tests.
"""

from __future__ import annotations

import functools
import logging
import math
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from pointd.core.types import Setpoint, Vec3

log = logging.getLogger(__name__)

FRAME = "H"
#: Length (m) of a drawn ray when it hits nothing.
RAY_LENGTH = 6.0
#: Height (m) of the drawn cylinder and keep-out zone when no geofence is known.
DEFAULT_HEIGHT = 2.5


@dataclass(frozen=True)
class Color:
    """RGBA in [0, 1]."""

    r: float
    g: float
    b: float
    a: float = 1.0


USER_C = Color(0.9, 0.9, 0.9)
RAY_C = Color(1.0, 0.85, 0.1)
SURFACE_C = Color(0.2, 0.6, 1.0, 0.18)
ROBOT_C = Color(0.1, 0.8, 0.3)
TRAIL_C = Color(0.1, 0.8, 0.3, 0.6)
TARGET_C = Color(1.0, 0.3, 0.9, 0.9)
LOC_RAY_C = Color(1.0, 0.6, 0.1, 0.25)
LOC_EST_C = Color(1.0, 0.4, 0.0)
FENCE_C = Color(1.0, 0.2, 0.2, 0.8)
KEEPOUT_C = Color(1.0, 0.1, 0.1, 0.12)
MARKER_C = Color(0.6, 0.3, 1.0, 0.8)
TRUTH_C = Color(0.6, 0.6, 0.6, 0.5)
#: Robot body colour per engine mode (the LED states of the feedback mapping).
MODE_C = {
    "autonomous": Color(0.2, 0.4, 1.0),
    "localizing": Color(1.0, 0.6, 0.1),
    "following": ROBOT_C,
    "paused": Color(0.9, 0.9, 0.2),
    "countdown": Color(1.0, 0.2, 0.2),
    "approach": Color(1.0, 0.2, 0.2),
    "landing": Color(1.0, 0.2, 0.2),
    "hold": Color(0.9, 0.9, 0.2),
    "emergency": Color(1.0, 0.0, 0.0),
    "lost": Color(0.4, 0.4, 0.4),
    "landed": Color(0.5, 0.5, 0.5),
}


@dataclass(frozen=True)
class Line:
    """Connected points: "strip" (polyline), "loop" (closed) or "list" (pairs)."""

    points: tuple[Vec3, ...]
    color: Color
    thickness: float = 0.02
    kind: str = "strip"


@dataclass(frozen=True)
class Triangles:
    """A triangle list: every three points make one triangle."""

    points: tuple[Vec3, ...]
    color: Color


@dataclass(frozen=True)
class Sphere:
    """A sphere of `diameter` at `center`."""

    center: Vec3
    diameter: float
    color: Color


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder: base centre, diameter, height."""

    base: Vec3
    diameter: float
    height: float
    color: Color


@dataclass(frozen=True)
class Arrow:
    """An arrow from `origin` along the unit `direction`, `length` long."""

    origin: Vec3
    direction: Vec3
    length: float
    color: Color


@dataclass(frozen=True)
class Text:
    """A billboard label."""

    position: Vec3
    text: str
    color: Color = USER_C
    size: float = 14.0


Primitive = Line | Triangles | Sphere | Cylinder | Arrow | Text


@dataclass(frozen=True)
class Entity:
    """One scene entity: an id (replaced on each update) and its primitives, in `frame`."""

    id: str
    primitives: tuple[Primitive, ...]
    frame: str = FRAME
    meta: Mapping[str, str] = field(default_factory=dict)


# ----------------------------------------------------------------------------- geometry


def _p(v: Iterable[float]) -> Vec3:
    x, y, z = (float(c) for c in v)
    return (x, y, z)


def grid_mesh(f: Callable[[float, float], Vec3], nu: int, nv: int) -> tuple[Vec3, ...]:
    """Triangle list tiling the parametric patch f(u, v), u, v in [0, 1], with nu x nv quads."""
    if nu < 1 or nv < 1:
        raise ValueError("nu and nv must be >= 1")
    pts: list[Vec3] = []
    for i in range(nu):
        u0, u1 = i / nu, (i + 1) / nu
        for j in range(nv):
            v0, v1 = j / nv, (j + 1) / nv
            a, b, c, d = f(u0, v0), f(u1, v0), f(u1, v1), f(u0, v1)
            pts += [a, b, c, a, c, d]
    return tuple(pts)


@functools.lru_cache(maxsize=64)
def cylinder_mesh(
    axis: tuple[float, float], radius: float, z0: float, z1: float, segments: int = 48
) -> tuple[Vec3, ...]:
    """Side of a vertical cylinder of `radius` around `axis` (x, y), from z0 to z1."""
    ax, ay = axis

    def f(u: float, v: float) -> Vec3:
        a = 2 * math.pi * u
        return (ax + radius * math.cos(a), ay + radius * math.sin(a), z0 + (z1 - z0) * v)

    return grid_mesh(f, segments, 1)  # one row: a straight side gains nothing from more


@functools.lru_cache(maxsize=64)
def hplane_mesh(center: tuple[float, float], half: float, z: float) -> tuple[Vec3, ...]:
    """A horizontal square of half-size `half` around `center` (x, y) at height z."""
    cx, cy = center
    return grid_mesh(lambda u, v: (cx - half + 2 * half * u, cy - half + 2 * half * v, z), 4, 4)


@functools.lru_cache(maxsize=64)
def vplane_mesh(
    point: Vec3, normal: tuple[float, float], half: float, z0: float, z1: float
) -> tuple[Vec3, ...]:
    """A vertical rectangle through `point`, perpendicular to the horizontal `normal`."""
    nx, ny = normal
    tx, ty = -ny, nx  # horizontal tangent

    def f(u: float, v: float) -> Vec3:
        s = -half + 2 * half * u
        return (point[0] + s * tx, point[1] + s * ty, z0 + (z1 - z0) * v)

    return grid_mesh(f, 4, 4)


@functools.lru_cache(maxsize=64)
def sphere_mesh(center: Vec3, radius: float, nu: int = 32, nv: int = 16) -> tuple[Vec3, ...]:
    """A latitude-longitude sphere mesh."""
    cx, cy, cz = center

    def f(u: float, v: float) -> Vec3:
        a, e = 2 * math.pi * u, math.pi * (v - 0.5)
        return (
            cx + radius * math.cos(e) * math.cos(a),
            cy + radius * math.cos(e) * math.sin(a),
            cz + radius * math.sin(e),
        )

    return grid_mesh(f, nu, nv)


def box_edges(lo: Vec3, hi: Vec3) -> tuple[Vec3, ...]:
    """The 12 edges of an axis-aligned box as a line list (24 points)."""
    corners = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    pts: list[Vec3] = []
    for i, a in enumerate(corners):
        for b in corners[i + 1 :]:
            if sum(1 for k in range(3) if a[k] != b[k]) == 1:
                pts += [_p(a), _p(b)]
    return tuple(pts)


def _to_h(frame: list[float] | tuple[float, ...], p_r: Iterable[float]) -> Vec3:
    x, y, z, yaw = frame
    px, py, pz = p_r
    c, s = math.cos(yaw), math.sin(yaw)
    return (c * px - s * py + x, s * px + c * py + y, pz + z)


def surface_entity(
    user: str, kind: str, origin: Vec3, anchor: Vec3, height: float, half: float
) -> Entity | None:
    """The active workspace `kind` through `anchor` (the pointed target), seen from `origin`.

    The target lies on the active surface, so it fixes the cylinder's radius, the plane's
    height and the sphere's radius exactly; None if the surface is undefined there. The
    sizes are rounded to a micrometre so that a surface that stays put (a user steering on
    one cylinder) is the same cached mesh from update to update (the meshes are cached).
    """
    dx, dy = anchor[0] - origin[0], anchor[1] - origin[1]
    rho = round(math.hypot(dx, dy), 6)
    origin = (round(origin[0], 6), round(origin[1], 6), round(origin[2], 6))
    anchor = (anchor[0], anchor[1], round(anchor[2], 6))
    if kind == "cylinder" and rho > 1e-6:
        pts = cylinder_mesh((origin[0], origin[1]), rho, 0.0, height)
    elif kind in ("hplane", "ground"):
        pts = hplane_mesh((origin[0], origin[1]), half, anchor[2])
    elif kind == "sphere":
        r = round(math.dist(origin, anchor), 6)
        if r < 1e-6:
            return None
        pts = sphere_mesh(origin, r)
    elif kind == "vplane" and rho > 1e-6:
        pts = vplane_mesh(anchor, (dx / rho, dy / rho), half, 0.0, height)
    else:
        return None
    return Entity(f"surface/{user}", (Triangles(pts, SURFACE_C),), meta={"kind": kind})


# ----------------------------------------------------------------------------- the builder


@dataclass
class _Track:
    """What the builder remembers of one robot or user between updates."""

    trail: deque = field(default_factory=lambda: deque(maxlen=600))
    rays: deque = field(default_factory=lambda: deque(maxlen=150))
    poses_r: deque = field(default_factory=lambda: deque(maxlen=600))


class SceneBuilder:
    """Builds the scene entities from engine snapshots; keeps trails and localization rays.

    `safety` (an engine SafetyConfig) draws the geofence and keep-out zone; `bodies` maps user
    names to BodyModels for the stick figure (else a default figure at the ray origin).
    """

    def __init__(
        self,
        safety: object | None = None,
        bodies: Mapping[str, object] | None = None,
        trail_s: float = 10.0,
    ) -> None:
        self.safety = safety
        self.bodies = dict(bodies or {})
        self.trail_s = trail_s
        self.markers: dict[str, Vec3] = {}
        self.truth: dict[str, Vec3] = {}
        self._robots: dict[str, _Track] = {}
        self._users: dict[str, _Track] = {}
        lo = getattr(safety, "geofence_min", None)
        hi = getattr(safety, "geofence_max", None)
        self.height = float(hi[2]) if hi is not None else DEFAULT_HEIGHT
        self.half = (
            max(abs(float(v)) for v in (*lo[:2], *hi[:2]))
            if lo is not None and hi is not None
            else 4.0
        )

    @classmethod
    def from_engine_config(cls, config: object) -> SceneBuilder:
        """A builder for an EngineConfig: its safety zones and each user's body model."""
        users = getattr(config, "users", ())
        return cls(getattr(config, "safety", None), {u.name: u.body for u in users})

    def set_markers(self, markers: Mapping[str, Iterable[float]]) -> None:
        """Static labelled markers in {H} (e.g. a scenario's targets)."""
        self.markers = {k: _p(v) for k, v in markers.items()}

    def set_truth(self, positions: Mapping[str, Iterable[float]]) -> None:
        """Ground-truth robot positions in {H} (simulation), drawn as grey ghosts."""
        self.truth = {k: _p(v) for k, v in positions.items()}

    # -- pieces -------------------------------------------------------------------------

    def _user(self, name: str, u: Mapping) -> list[Entity]:
        ray = u.get("ray")
        body = self.bodies.get(name)
        prims: list[Primitive] = []
        origin: Vec3 | None = _p(ray["origin"]) if ray else None
        if body is not None:
            eyes, shoulder = _p(body.eyes), _p(body.shoulder)
            feet = (0.0, 0.0, 0.0)
            hip = (0.0, 0.0, shoulder[2] * 0.55)
            prims += [
                Line((feet, hip, (0.0, 0.0, shoulder[2]), eyes), USER_C, 0.04),
                Line(((0.0, 0.0, shoulder[2]), shoulder), USER_C, 0.04),
                Sphere(eyes, 0.22, USER_C),
            ]
            if ray:
                tip = _fingertip(shoulder, body.arm_length, ray)
                if tip is not None:
                    prims.append(Line((shoulder, tip), USER_C, 0.035))
        elif origin is not None:
            prims += [Line(((origin[0], origin[1], 0.0), origin), USER_C, 0.04)]
            prims.append(Sphere(origin, 0.22, USER_C))
        label_at = _p(body.eyes) if body is not None else origin or (0.0, 0.0, 1.8)
        prims.append(
            Text((label_at[0], label_at[1], label_at[2] + 0.3), f"{name}: {u.get('state')}")
        )
        out = [Entity(f"user/{name}", tuple(prims), meta={"state": str(u.get("state"))})]
        target = u.get("target")
        if ray:
            d = _p(ray["direction"])
            end = (
                _p(target)
                if target
                else tuple(o + RAY_LENGTH * c for o, c in zip(origin, d, strict=True))
            )
            out.append(Entity(f"ray/{name}", (Line((origin, end), RAY_C, 0.015),)))
            if target:
                out.append(Entity(f"ray/{name}/hit", (Sphere(_p(target), 0.08, RAY_C),)))
        ws = u.get("workspace")
        if ws and target and origin is not None:
            ent = surface_entity(name, ws, origin, _p(target), self.height, self.half)
            if ent is not None:
                out.append(ent)
        return out

    def _robot(self, t: float, name: str, r: Mapping, setpoint: Setpoint | None) -> list[Entity]:
        tr = self._robots.setdefault(name, _Track())
        pose = r.get("pose")
        frame = (r.get("frame") or {}).get("T_hr")
        if pose is None:
            return []
        if str(r.get("state")) == "localizing":
            tr.poses_r.append(_p(pose["position"]))
        else:
            tr.poses_r.clear()
        if frame is None:
            return []
        p = _to_h(frame, pose["position"])
        tr.trail.append((t, p))
        while tr.trail and tr.trail[0][0] < t - self.trail_s:
            tr.trail.popleft()
        yaw = float(pose.get("yaw") or 0.0) + float(frame[3])
        color = MODE_C.get(str(r.get("state")), ROBOT_C)
        label = f"{name}: {r.get('state')}"
        if r.get("owner"):
            label += f" ({r['owner']})"
        body = Entity(
            f"robot/{name}",
            (
                Cylinder((p[0], p[1], p[2] - 0.03), 0.3, 0.06, color),
                Arrow(p, (math.cos(yaw), math.sin(yaw), 0.0), 0.3, color),
                Text((p[0], p[1], p[2] + 0.25), label, color),
            ),
            meta={"state": str(r.get("state"))},
        )
        out = [body]
        if len(tr.trail) >= 2:
            out.append(
                Entity(f"trail/{name}", (Line(tuple(q for _, q in tr.trail), TRAIL_C, 0.01),))
            )
        if setpoint is not None:
            sp = _to_h(frame, setpoint.position)
            out.append(
                Entity(
                    f"target/{name}",
                    (Sphere(sp, 0.1, TARGET_C), Line((p, sp), TARGET_C, 0.005)),
                )
            )
        return out

    def _localization(self, snapshot: Mapping) -> list[Entity]:
        out = []
        for name, rep in (snapshot.get("localization") or {}).items():
            user = rep.get("user")
            ut = self._users.get(user) if user else None
            if ut is None or not ut.rays:
                continue
            pts: list[Vec3] = []
            for o, d in ut.rays:
                pts += [o, tuple(oc + 4.0 * dc for oc, dc in zip(o, d, strict=True))]
            prims: list[Primitive] = [Line(tuple(pts), LOC_RAY_C, 0.005, "list")]
            est = rep.get("estimate")
            tr = self._robots.get(name)
            if est is not None and len(est) == 4 and tr is not None and tr.poses_r:
                track = tuple(_to_h(est, q) for q in tr.poses_r)
                prims.append(Line(track, LOC_EST_C, 0.015))
                res = rep.get("residual_deg")
                text = f"{name}: residual {res:.1f} deg" if res is not None else name
                if rep.get("good_enough"):
                    text += " (good)"
                prims.append(Sphere(track[-1], 0.15, LOC_EST_C))
                prims.append(
                    Text((track[-1][0], track[-1][1], track[-1][2] + 0.3), text, LOC_EST_C)
                )
            out.append(Entity(f"loc/{name}", tuple(prims)))
        return out

    def static(self) -> list[Entity]:
        """Geofence, keep-out zone and markers: what does not change from tick to tick."""
        out = []
        s = self.safety
        if s is not None:
            out.append(
                Entity(
                    "geofence",
                    (Line(box_edges(s.geofence_min, s.geofence_max), FENCE_C, 0.01, "list"),),
                )
            )
            r = float(s.keep_out_radius)
            if r > 0:
                out.append(
                    Entity("keepout", (Cylinder((0.0, 0.0, 0.0), 2 * r, self.height, KEEPOUT_C),))
                )
        for name, p in self.markers.items():
            out.append(
                Entity(
                    f"marker/{name}",
                    (Sphere(p, 0.2, MARKER_C), Text((p[0], p[1], p[2] + 0.25), name, MARKER_C)),
                )
            )
        return out

    # -- the update ---------------------------------------------------------------------

    def update(
        self, t: float, snapshot: Mapping, setpoints: Mapping[str, Setpoint] | None = None
    ) -> list[Entity]:
        """All entities for the snapshot at `t`; `setpoints` are the latest per robot (in {R})."""
        setpoints = setpoints or {}
        out = self.static()
        for name, u in (snapshot.get("users") or {}).items():
            ut = self._users.setdefault(name, _Track())
            ray = u.get("ray")
            if str(u.get("state")) == "localizing" and ray:
                ut.rays.append((_p(ray["origin"]), _p(ray["direction"])))
            elif str(u.get("state")) != "localizing":
                ut.rays.clear()
            out += self._user(name, u)
        for name, r in (snapshot.get("robots") or {}).items():
            out += self._robot(t, name, r, setpoints.get(name))
        out += self._localization(snapshot)
        for name, p in self.truth.items():
            out.append(Entity(f"truth/{name}", (Sphere(p, 0.12, TRUTH_C),)))
        return out


def _fingertip(shoulder: Vec3, arm: float, ray: Mapping) -> Vec3 | None:
    """Where the eye-finger ray passes at arm's length from the shoulder (the fingertip)."""
    o, d = np.asarray(ray["origin"], float), np.asarray(ray["direction"], float)
    w = o - np.asarray(shoulder, float)
    b, c = float(w @ d), float(w @ w) - arm * arm
    disc = b * b - c
    if disc < 0:
        return None
    s = -b + math.sqrt(disc)
    return _p(o + s * d) if s > 0 else None


# ----------------------------------------------------------------------------- encoding


_ENCODED_MESHES: dict[tuple[int, Color], tuple[tuple, object]] = {}


def to_scene_update(entities: Iterable[Entity], t: float | None = None) -> object:
    """Encode entities as a foxglove.messages.SceneUpdate (timestamp `t`, epoch seconds)."""
    from foxglove.messages import (
        ArrowPrimitive,
        CylinderPrimitive,
        KeyValuePair,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        Pose,
        Quaternion,
        SceneEntity,
        SceneEntityDeletion,
        SceneEntityDeletionType,
        SceneUpdate,
        SpherePrimitive,
        TextPrimitive,
        Timestamp,
        TriangleListPrimitive,
        Vector3,
    )
    from foxglove.messages import Color as FColor

    kinds = {
        "strip": LinePrimitiveLineType.LineStrip,
        "loop": LinePrimitiveLineType.LineLoop,
        "list": LinePrimitiveLineType.LineList,
    }
    stamp = Timestamp.from_epoch_secs(t) if t is not None else None

    def col(c: Color) -> FColor:
        return FColor(r=c.r, g=c.g, b=c.b, a=c.a)

    def pose(p: Vec3, q: Quaternion | None = None) -> Pose:
        return Pose(position=Vector3(x=p[0], y=p[1], z=p[2]), orientation=q or Quaternion(w=1.0))

    def pts(points: Iterable[Vec3]) -> list[Point3]:
        return [Point3(x=x, y=y, z=z) for x, y, z in points]

    out = []
    for e in entities:
        lines, tris, spheres, cyls, arrows, texts = [], [], [], [], [], []
        for p in e.primitives:
            if isinstance(p, Line):
                lines.append(
                    LinePrimitive(
                        type=kinds[p.kind],
                        thickness=p.thickness,
                        scale_invariant=False,
                        points=pts(p.points),
                        color=col(p.color),
                        pose=pose((0.0, 0.0, 0.0)),
                    )
                )
            elif isinstance(p, Triangles):
                # meshes are cached (a surface that stays put is the same tuple): so is their
                # encoding, a thousand points of it
                key = (id(p.points), p.color)
                hit = _ENCODED_MESHES.get(key)
                if hit is None or hit[0] is not p.points:
                    if len(_ENCODED_MESHES) >= 64:
                        _ENCODED_MESHES.clear()
                    hit = _ENCODED_MESHES[key] = (
                        p.points,
                        TriangleListPrimitive(
                            points=pts(p.points), color=col(p.color), pose=pose((0.0, 0.0, 0.0))
                        ),
                    )
                tris.append(hit[1])
            elif isinstance(p, Sphere):
                d = p.diameter
                spheres.append(
                    SpherePrimitive(
                        pose=pose(p.center), size=Vector3(x=d, y=d, z=d), color=col(p.color)
                    )
                )
            elif isinstance(p, Cylinder):
                c = (p.base[0], p.base[1], p.base[2] + p.height / 2)
                cyls.append(
                    CylinderPrimitive(
                        pose=pose(c),
                        size=Vector3(x=p.diameter, y=p.diameter, z=p.height),
                        bottom_scale=1.0,
                        top_scale=1.0,
                        color=col(p.color),
                    )
                )
            elif isinstance(p, Arrow):
                yaw = math.atan2(p.direction[1], p.direction[0])
                pitch = -math.asin(max(-1.0, min(1.0, p.direction[2])))
                q = _quat_yaw_pitch(yaw, pitch)
                arrows.append(
                    ArrowPrimitive(
                        pose=pose(p.origin, Quaternion(w=q[0], x=q[1], y=q[2], z=q[3])),
                        shaft_length=0.7 * p.length,
                        shaft_diameter=0.03,
                        head_length=0.3 * p.length,
                        head_diameter=0.08,
                        color=col(p.color),
                    )
                )
            elif isinstance(p, Text):
                texts.append(
                    TextPrimitive(
                        pose=pose(p.position),
                        billboard=True,
                        font_size=p.size,
                        scale_invariant=True,
                        color=col(p.color),
                        text=p.text,
                    )
                )
        out.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=e.frame,
                id=e.id,
                frame_locked=False,
                metadata=[KeyValuePair(key=k, value=v) for k, v in e.meta.items()],
                lines=lines,
                triangles=tris,
                spheres=spheres,
                cylinders=cyls,
                arrows=arrows,
                texts=texts,
            )
        )
    # Each update is the whole picture: first delete everything older (what is no longer there).
    clear = SceneEntityDeletion(timestamp=stamp, type=SceneEntityDeletionType.All)
    return SceneUpdate(deletions=[clear], entities=out)


def _quat_yaw_pitch(yaw: float, pitch: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of Rz(yaw) Ry(pitch): turns +x into the arrow's direction."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    return (cy * cp, -sy * sp, cy * sp, sy * cp)
