"""The boom in 3D for Foxglove: '/boom/scene' (foxglove.SceneUpdate) and '/boom/transforms'
(foxglove.FrameTransforms), JSON-encoded, from the piston positions and the boom geometry alone.

Frames (Foxglove's 3D panel, z up): ``base`` is the tip frame of thesis 7.1 (``machine/boom.py``: x forward,
y up) turned so that its y is Foxglove's z; the boom's plane is the x-z plane. ``lift_arm`` turns about the
base joint O by q1, ``tilt_arm`` about the tilt joint by q2 (both counter-clockwise in the plane, a rotation
about -y here), ``tip`` sits at the tilt link's end (the load point). A point (s, n) of a link frame of
``machine/data/boom.toml`` is (s, 0, n) in its Foxglove frame.

The joint angles come from the piston positions by the closed-form inverse of ``machine.boom``
(``joints_from_cylinders``), so the scene shows what the encoders measure; the entities: both links (rods of
the App. C diameter), both cylinders pin to pin (the barrel of the retracted length, the rod out of it by the
stroke x), the tip load (a sphere, its mass as text), the reference point (the tip at the reference piston
positions) and the tip's trace (the last ``trace_s``, 2 s, a point every 0.1 s; coordinates to the micrometre,
few points: the JSON is short to write at 50 Hz). Every message carries the whole scene, so a viewer that
joins or seeks shows it at once.
"""

from __future__ import annotations

import math
from collections import deque

from machine import boom
from recordings.channels import LOOP, STANDARD
from recordings.schemas import time_object

SCENE = "/boom/scene"
TRANSFORMS = "/boom/transforms"
FRAMES = ("base", "lift_arm", "tilt_arm", "tip")
RATE_HZ = 50.0                       # the scene's rate: the motion-control step of 20 ms (control.toml)
TRACE_DT_S = 0.1                     # the tip's trace: a point every 0.1 s

_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_TIME = {"type": "object", "title": "time", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                          "nsec": {"type": "integer", "minimum": 0,
                                                                   "maximum": 999_999_999}}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_SHAPE = {"type": "object", "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR,
                                           "bottom_scale": {"type": "number"}, "top_scale": {"type": "number"}}}
_LINE = {"type": "object", "properties": {"type": {"type": "integer"}, "pose": _POSE, "thickness": {"type": "number"},
                                          "scale_invariant": {"type": "boolean"},
                                          "points": {"type": "array", "items": _VEC3}, "color": _COLOR,
                                          "colors": {"type": "array", "items": _COLOR},
                                          "indices": {"type": "array", "items": {"type": "integer"}}}}
_TEXT = {"type": "object", "properties": {"pose": _POSE, "billboard": {"type": "boolean"},
                                          "font_size": {"type": "number"}, "scale_invariant": {"type": "boolean"},
                                          "color": _COLOR, "text": {"type": "string"}}}
_ARRAY = {"type": "array", "items": {"type": "object"}}

#: foxglove.SceneUpdate as JSON (the fields this module writes; Foxglove knows the type by the schema's name)
SCENE_SCHEMA = {
    "title": "foxglove.SceneUpdate", "type": "object",
    "description": "The boom: links, cylinders, load, reference point and tip trace (recordings/scene.py)",
    "properties": {
        "deletions": _ARRAY,
        "entities": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _TIME,
            "frame_locked": {"type": "boolean"}, "metadata": _ARRAY, "arrows": _ARRAY,
            "cubes": {"type": "array", "items": _SHAPE}, "spheres": {"type": "array", "items": _SHAPE},
            "cylinders": {"type": "array", "items": _SHAPE}, "lines": {"type": "array", "items": _LINE},
            "triangles": _ARRAY, "texts": {"type": "array", "items": _TEXT}, "models": _ARRAY}}}},
}
#: foxglove.FrameTransforms as JSON
TRANSFORMS_SCHEMA = {
    "title": "foxglove.FrameTransforms", "type": "object",
    "description": "base -> lift_arm -> tilt_arm -> tip of the boom (recordings/scene.py)",
    "properties": {"transforms": {"type": "array", "items": {"type": "object", "properties": {
        "timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
        "translation": _VEC3, "rotation": _QUAT}}}},
}

_GREY = {"r": 0.55, "g": 0.57, "b": 0.6, "a": 1.0}
_YELLOW = {"r": 0.95, "g": 0.75, "b": 0.1, "a": 1.0}
_STEEL = {"r": 0.85, "g": 0.87, "b": 0.9, "a": 1.0}
_BLUE = {"r": 0.15, "g": 0.45, "b": 0.9, "a": 1.0}
_GREEN = {"r": 0.1, "g": 0.8, "b": 0.3, "a": 1.0}
_RED = {"r": 0.9, "g": 0.2, "b": 0.15, "a": 0.9}
_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def _vec(x: float, z: float) -> dict:
    """A point (x, y) of the boom's plane in Foxglove's frame: (x, 0, y), to the micrometre (short JSON)."""
    return {"x": round(float(x), 6), "y": 0.0, "z": round(float(z), 6)}


def _turn(q: float) -> dict:
    """The quaternion of a counter-clockwise turn by q in the boom's plane (about -y)."""
    return {"x": 0.0, "y": round(-math.sin(0.5 * q), 9), "z": 0.0, "w": round(math.cos(0.5 * q), 9)}


def _along(p0, p1) -> tuple[dict, float]:
    """Pose of a Foxglove cylinder (axis z) from plane point p0 to p1, and its length."""
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    length = math.hypot(dx, dy)
    # z turned onto the direction (dx, dy) of the plane, i.e. a turn about +y by atan2(dx, dy)
    a = math.atan2(dx, dy)
    pose = {"position": _vec(0.5 * (p0[0] + p1[0]), 0.5 * (p0[1] + p1[1])),
            "orientation": {"x": 0.0, "y": round(math.sin(0.5 * a), 9), "z": 0.0, "w": round(math.cos(0.5 * a), 9)}}
    return pose, length


class BoomScene:
    """Scene and transforms of the boom at piston positions ``x`` (lift, tilt) [m]; ``update`` per message.

    ``P``: the machine parameters (``machine.params.load``); ``load_kg`` the tip load (``set_load`` when a
    load_change fault changes it); the trace keeps the tip's last ``trace_s``."""

    def __init__(self, P: dict, load_kg: float = 0.0, trace_s: float = 2.0, rate_hz: float = RATE_HZ):
        self.g = boom.geometry_vector(P)
        b, cyl = P["boom"], P["cylinders"]
        self.rod_d = float(b["bodies"]["rod_diameter_m"])
        self.bore, self.rod = float(cyl["common"]["bore_m"]), float(cyl["common"]["rod_m"])
        self.lmin = (float(cyl["lift"]["min_length_m"]), float(cyl["tilt"]["min_length_m"]))
        self.lift_base = tuple(b["lift_cylinder"]["base_point_m"])
        self.lift_link = tuple(b["lift_cylinder"]["link_point_m"])
        self.tilt_lift = tuple(b["tilt_cylinder"]["lift_link_point_m"])
        self.tilt_link = tuple(b["tilt_cylinder"]["tilt_link_point_m"])
        self.load_kg = float(load_kg)
        self.period_ns = int(round(1e9 / rate_hz))
        self.trace_every = max(1, int(round(rate_hz * TRACE_DT_S)))
        self.trace: deque = deque(maxlen=max(2, int(round(trace_s / TRACE_DT_S))))
        self._scenes = 0
        self._next_ns: int | None = None

    def set_load(self, mass_kg: float) -> None:
        self.load_kg = float(mass_kg)

    def due(self, t_ns: int) -> bool:
        """True once per ``1 / rate_hz`` of message time (the first message is due)."""
        if self._next_ns is not None and t_ns < self._next_ns:
            return False
        self._next_ns = (t_ns // self.period_ns + 1) * self.period_ns
        return True

    def joints(self, x) -> tuple[float, float]:
        return boom.joints_from_cylinders(self.g, float(x[0]), float(x[1]))

    def tip(self, x) -> tuple[float, float]:
        """The tip (load point) in the tip frame of 7.1 at piston positions ``x``."""
        return boom.tip_position(self.g, *self.joints(x))

    def transforms(self, t_ns: int, x) -> dict:
        """foxglove.FrameTransforms: base -> lift_arm -> tilt_arm -> tip at piston positions ``x``."""
        q1, q2 = self.joints(x)
        g, ts = self.g, time_object(t_ns)

        def tf(parent, child, tx, tz, q):
            return {"timestamp": ts, "parent_frame_id": parent, "child_frame_id": child,
                    "translation": _vec(tx, tz), "rotation": _turn(q) if q else dict(_IDENTITY)}

        return {"transforms": [tf("base", "lift_arm", g[boom.OX], g[boom.OY], q1),
                               tf("lift_arm", "tilt_arm", g[boom.L1], 0.0, q2),
                               tf("tilt_arm", "tip", g[boom.L2], 0.0, 0.0)]}

    def _cylinder(self, fixed, moving, lmin: float, name: str, ts) -> dict:
        """One cylinder in the base frame, pin ``fixed`` to pin ``moving``: barrel lmin long, the rod the rest."""
        length = math.hypot(moving[0] - fixed[0], moving[1] - fixed[1])
        u = ((moving[0] - fixed[0]) / length, (moving[1] - fixed[1]) / length)
        end = (fixed[0] + u[0] * min(lmin, length), fixed[1] + u[1] * min(lmin, length))
        barrel_pose, barrel_len = _along(fixed, end)
        rod_pose, rod_len = _along(end, moving)
        prims = [{"pose": barrel_pose, "size": {"x": self.bore + 0.03, "y": self.bore + 0.03, "z": barrel_len},
                  "bottom_scale": 1.0, "top_scale": 1.0, "color": _BLUE}]
        if rod_len > 1e-6:
            prims.append({"pose": rod_pose, "size": {"x": self.rod, "y": self.rod, "z": rod_len},
                          "bottom_scale": 1.0, "top_scale": 1.0, "color": _STEEL})
        return _entity(ts, "base", name, cylinders=prims)

    def scene(self, t_ns: int, x, x_ref=None) -> dict:
        """foxglove.SceneUpdate of the boom at piston positions ``x`` (reference ``x_ref``, optional); adds the
        tip to the trace."""
        g, ts = self.g, time_object(t_ns)
        q1, q2 = self.joints(x)
        o = (g[boom.OX], g[boom.OY])

        def in_base(point, q, origin):
            c, s = math.cos(q), math.sin(q)
            return origin[0] + c * point[0] - s * point[1], origin[1] + s * point[0] + c * point[1]

        tilt_joint = in_base((g[boom.L1], 0.0), q1, o)
        lift_fixed = (o[0] + self.lift_base[0], o[1] + self.lift_base[1])
        lift_moving = in_base(self.lift_link, q1, o)
        tilt_fixed = in_base(self.tilt_lift, q1, tilt_joint)
        tilt_moving = in_base(self.tilt_link, q1 + q2, tilt_joint)
        tip = boom.tip_position(g, q1, q2)
        if self._scenes % self.trace_every == 0:
            self.trace.append(_vec(*tip))
        self._scenes += 1
        points = [*self.trace, _vec(*tip)]
        d = self.rod_d

        def link(length):
            return {"pose": {"position": {"x": 0.5 * length, "y": 0.0, "z": 0.0}, "orientation": dict(_IDENTITY)},
                    "size": {"x": length, "y": d, "z": d}, "color": _YELLOW}

        r = 0.05 + 0.15 * (self.load_kg / 300.0) ** (1.0 / 3.0)
        entities = [
            _entity(ts, "base", "base", cubes=[{"pose": {"position": _vec(o[0], o[1] - 0.05), "orientation":
                                                         dict(_IDENTITY)}, "size": {"x": 0.4, "y": 0.3, "z": 0.1},
                                                "color": _GREY}]),
            _entity(ts, "lift_arm", "lift_arm", cubes=[link(g[boom.L1])]),
            _entity(ts, "tilt_arm", "tilt_arm", cubes=[link(g[boom.L2])]),
            self._cylinder(lift_fixed, lift_moving, self.lmin[0], "lift_cylinder", ts),
            self._cylinder(tilt_fixed, tilt_moving, self.lmin[1], "tilt_cylinder", ts),
            _entity(ts, "tip", "load",
                    spheres=[{"pose": {"position": _vec(0, 0), "orientation": dict(_IDENTITY)},
                              "size": {"x": 2 * r, "y": 2 * r, "z": 2 * r}, "color": _GREY}],
                    texts=[{"pose": {"position": _vec(0, r + 0.1), "orientation": dict(_IDENTITY)},
                            "billboard": True, "font_size": 14.0, "scale_invariant": True, "color": _STEEL,
                            "text": f"{self.load_kg:g} kg"}]),
            _entity(ts, "base", "trace", lines=[{"type": 0, "pose": {"position": _vec(0, 0),
                                                                     "orientation": dict(_IDENTITY)},
                                                 "thickness": 3.0, "scale_invariant": True,
                                                 "points": points, "color": _GREEN, "colors": [],
                                                 "indices": []}]),
        ]
        if x_ref is not None and all(math.isfinite(float(v)) for v in x_ref):
            ref = self.tip(x_ref)
            entities.append(_entity(ts, "base", "reference", spheres=[
                {"pose": {"position": _vec(*ref), "orientation": dict(_IDENTITY)},
                 "size": {"x": 0.06, "y": 0.06, "z": 0.06}, "color": _RED}]))
        return {"deletions": [], "entities": entities}


def _entity(ts, frame: str, eid: str, **prims) -> dict:
    e = {"timestamp": ts, "frame_id": frame, "id": eid, "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": True,
         "metadata": []}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        e[kind] = prims.get(kind, [])
    return e


def declare(rec) -> dict:
    """Declare '/boom/scene' and '/boom/transforms' on a ``recordings.writer.Recorder``: topic -> handle."""
    return {SCENE: rec.channel(SCENE, json_schema=SCENE_SCHEMA, kind="json", schema_name="foxglove.SceneUpdate",
                               description="the boom in 3D at 50 Hz (recordings/scene.py)"),
            TRANSFORMS: rec.channel(TRANSFORMS, json_schema=TRANSFORMS_SCHEMA, kind="json",
                                    schema_name="foxglove.FrameTransforms",
                                    description="the boom's frames base, lift_arm, tilt_arm, tip at 50 Hz")}


def frame_position(transforms: dict, frame: str) -> tuple[float, float, float]:
    """The origin of ``frame`` in ``base`` from a FrameTransforms message (the chain composed)."""
    by_child = {t["child_frame_id"]: t for t in transforms["transforms"]}
    chain = []
    while frame != "base":
        t = by_child[frame]
        chain.append(t)
        frame = t["parent_frame_id"]
    p = (0.0, 0.0, 0.0)
    for t in chain:                                    # from the frame up to base
        p = _rotate(t["rotation"], p)
        tr = t["translation"]
        p = (p[0] + tr["x"], p[1] + tr["y"], p[2] + tr["z"])
    return p


def _rotate(q: dict, v) -> tuple[float, float, float]:
    """v rotated by the unit quaternion q."""
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    vx, vy, vz = v
    # t = 2 q_vec x v; v' = v + w t + q_vec x t
    tx, ty, tz = 2 * (y * vz - z * vy), 2 * (z * vx - x * vz), 2 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx))


class LoopScene:
    """The scene from the bench's '/loop' records (measured and reference piston positions, every I/O period):
    ``take(t_ns, payload)`` gives (scene, transforms) at ``rate_hz`` of message time, else None. A
    'load_change' fault's event (``event``) changes the load shown."""

    def __init__(self, P: dict, load_kg: float, rate_hz: float = RATE_HZ):
        self.layout = STANDARD[LOOP].layout
        names = self.layout.names
        self._x = names.index("x")
        self._x_ref = names.index("x_ref")
        self.boom = BoomScene(P, load_kg, rate_hz=rate_hz)

    def take(self, t_ns: int, payload: bytes):
        if not self.boom.due(t_ns):
            return None
        rec = self.layout.decode(payload)
        x, x_ref = rec["x"], rec["x_ref"]
        return self.boom.scene(t_ns, x, x_ref), self.boom.transforms(t_ns, x)

    def event(self, ev: dict) -> None:
        mass = (ev.get("details") or {}).get("mass_kg")
        if ev.get("kind") == "fault_start" and ev.get("fault") == "load_change" and mass is not None:
            self.boom.set_load(mass)
