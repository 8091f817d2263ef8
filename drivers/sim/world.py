"""The simulated picking cell: belt, waste, gantry gripper, camera, chute.

``World`` is the one facade every simulated device (sim backends, wire
emulators) talks to. It owns a private pybullet client (DIRECT by default),
so several worlds can live in one process. Every facade call and ``step``
hold ``world.lock``. Units: metres, radians, seconds; gantry frame (x along
travel, y across, z up, belt surface z = 0).

Decisions (measured, see docs/sim.md):
- Belt (``belt_frame``, the default): pybullet's coordinates travel with
  the belt (pybullet x = gantry x - belt travel), so objects resting on the
  running belt stand still there and can sleep and freeze; the fingers, the
  camera and the belt's ends move against the belt. Facade calls take and
  give gantry-frame positions. Without it: a heavy dynamic slab whose
  velocity is set to the belt speed every sub-step carries objects by
  friction (every object awake while the belt runs).
- Gripper: two finger bodies, each pulled to its pose by a fixed constraint
  whose force is limited to the grip force, so fingers stop on objects
  (compliant, force-limited, position-controlled). Holding is decided by a
  grasp model from the finger contacts (normals, contact patch, lever arm of
  the mass, gripper acceleration); see ``grasp_capacity``.
- Merry-go-round: objects in the chute, on the floor or off the belt end are
  parked (static, far away) and re-dropped upstream after ``return_delay``.
"""

from __future__ import annotations

import collections
import functools
import math
import threading
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull

from drivers.sim.quiet import stdout_silenced

with stdout_silenced():            # its build banner is no log line
    import pybullet as p
    from pybullet_utils import bullet_client

from drivers.camera.base import Intrinsics
from drivers.sim.config import WorldConfig
from drivers.sim.kinematics import AXES, GantryModel
from drivers.sim.waste import ObjectMix, WasteSpec, generate, random_orientation

G = 9.81
_PARK_Z = -50.0
_BELT_MASS = 1e5
_PARKED = ("in_chute", "floor", "lost", "cleared")
_END_ZONE = 0.3   # m from a belt end where bodies are kept awake in the belt frame
_REBASE = 5.0     # m of belt travel after which the belt frame is moved back


@dataclass
class _Obj:
    body: int
    spec: WasteSpec
    inertia: tuple[float, float, float]
    where: str = "working"  # working upstream downstream held in_chute floor lost cleared
    parked_until: float | None = None
    in_chute: int = 0
    lost: int = 0
    returned: int = 0
    frozen: bool = False
    frozen_at: tuple[float, float, float] = (0.0, 0.0, 0.0)   # pybullet coordinates


@dataclass
class _Grasp:
    body: int
    cid: int
    rel_pos: tuple
    rel_orn: tuple
    capacity_force: float
    capacity_torque: float
    arm: float
    luck: float
    width: float = 0.0   # the opening when it was gripped (m): the fingers stop there


def grasp_capacity(
    normals: list[np.ndarray], patches: list[float], edge: bool, mu: float, force: float,
) -> tuple[float, float]:
    """Holding capacity of a two-finger grasp.

    normals: per finger, the mean contact normal on the object (3,), pointing
    from the object to the finger (unit). patches: per finger, the grasp depth
    (m) the pad holds along the object's side (clipped to [3, 30] mm). edge:
    a shallow grasp (< 10 mm) on the object's upper edge. mu: finger-object
    friction; force: squeeze per finger (N).

    Each finger holds ``F (mu cos a - sin a)`` where ``a`` is the elevation of
    the contact normal (a surface that faces upward, a slope, squeezes the
    object out downward). Returns (force capacity N, torsional capacity N m
    about the grasp axis = mu F * patch summed over the fingers, x 0.3 on an
    edge).
    """
    cap_f = 0.0
    for n in normals:
        a = math.asin(float(np.clip(n[2], -1.0, 1.0)))
        cap_f += max(0.0, force * (mu * math.cos(a) - math.sin(a)))
    patch = sum(min(max(pt, 0.003), 0.03) for pt in patches)
    cap_t = mu * force * patch * (0.3 if edge else 1.0)
    return cap_f, cap_t


_COS_HALF_25DEG = math.cos(math.radians(12.5))   # quaternion dot of a 25 degree tilt


def _finger_hull(s: float, he: tuple[float, float, float], taper: float = 0.12,
                 tip: float = 0.004) -> np.ndarray:
    """Vertices of finger ``s`` (-1 or +1) in its body frame (box half extents
    ``he``): a bar whose lowest ``taper`` metres narrow to an edge ``tip`` long
    on the inner face, so the closed tip is a small, visible point (calibration)."""
    t, w, h = he
    xin, xout = -s * t, s * t
    top = [(x, y, h) for x in (xin, xout) for y in (-w, w)]
    mid = [(x, y, -h + taper) for x in (xin, xout) for y in (-w, w)]
    bot = [(xin, -0.5 * tip, -h), (xin, 0.5 * tip, -h)]
    return np.array(top + mid + bot, dtype=float)


def _hull_triangles(v: np.ndarray) -> list[int]:
    """Outward-wound triangle indices of the convex hull of vertices (N, 3)."""
    hull = ConvexHull(v)
    c = v.mean(axis=0)
    out = []
    for tri in hull.simplices:
        a, b, d = v[tri]
        if np.dot(np.cross(b - a, d - a), a - c) < 0:
            tri = tri[::-1]
        out.extend(int(i) for i in tri)
    return out


class World:
    """The simulated cell. See the module docstring; the facade is the contract."""

    # (body, radius m, offset m) of the mounted calibration sphere, or None
    _calib_sphere: tuple[int, float, float] | None = None

    def __init__(self, config: WorldConfig | None = None, seed: int = 0,
                 objects: ObjectMix | None = None) -> None:
        self.config = cfg = config or WorldConfig()
        self.seed = seed
        self.lock = threading.RLock()
        ss = np.random.SeedSequence(seed)
        r_drop, r_cam, r_sens, r_grasp = (np.random.default_rng(s) for s in ss.spawn(4))
        self._rng_drop, self._rng_cam = r_drop, r_cam
        self._rng_sens, self._rng_grasp = r_sens, r_grasp
        with stdout_silenced():    # pybullet's C code prints: not a log line
            self._pb = bullet_client.BulletClient(
                connection_mode=p.GUI if cfg.gui else p.DIRECT)
        pb = self._pb
        cid = pb._client
        # the hot calls bound once (the client's __getattr__ wraps every call)
        self._pose_of = functools.partial(p.getBasePositionAndOrientation, physicsClientId=cid)
        self._vel_of = functools.partial(p.getBaseVelocity, physicsClientId=cid)
        self._move_constraint = functools.partial(p.changeConstraint, physicsClientId=cid)
        pb.setPhysicsEngineParameter(fixedTimeStep=cfg.physics_dt,
                                     numSolverIterations=cfg.solver_iterations,
                                     deterministicOverlappingPairs=1)
        pb.setGravity(0, 0, -G)
        self._steps = 0
        self._t_cmd = 0.0
        self._belt_speed = 0.0
        self._belt_pos = 0.0
        # belt frame: pybullet x = gantry x - self._shift (the belt travel
        # since the frame was last moved), see ``_substep``
        self._shift = 0.0
        self._slab_shift = 0.0
        self._frame_v = 0.0
        self.estop = False
        self.chute_count = 0
        self.plc_watchdog_s: float | None = None
        self._last_feed = 0.0
        self._build_belt()
        self.gantry = GantryModel(limits=self._limits_dict())
        self.gantry.position.update(dict(zip(AXES, cfg.park.as_tuple(), strict=True)))
        self._build_gripper()
        self._build_camera()
        self._objs: dict[int, _Obj] = {}
        self._grasp: _Grasp | None = None
        self.releases: collections.deque[tuple[float, int]] = collections.deque(maxlen=1000)
        """(sim time s, object id) of each object the gripper let go (opened or
        slipped): ground truth for scoring which pick put what into the chute."""
        self._rejected: int | None = None   # body whose grasp failed the model, until reopened
        self._prev_vel = np.zeros(3)
        self._acc = np.zeros(3)
        mix = objects if objects is not None else ObjectMix.load()
        self._mix = mix
        specs = generate(mix, self._rng_drop)
        self._drop_pile(specs)
        if specs and cfg.settle_s > 0:
            self.step(cfg.settle_s)
            if cfg.pile_on_belt:
                self._redrop_spilled()

    # ------------------------------------------------------------------ build
    def _limits_dict(self) -> dict[str, tuple[float, float]]:
        lim = self.config.limits
        return {"x": (lim.v_xy, lim.a_xy), "y": (lim.v_xy, lim.a_xy), "z": (lim.v_z, lim.a_z),
                "yaw": (lim.v_yaw, lim.a_yaw)}

    def _build_belt(self) -> None:
        b = self.config.belt
        pb = self._pb
        self._belt_he = (0.5 * (b.x_end - b.x_start), 0.5 * (b.y_max - b.y_min), 0.05)
        self._belt_home = (0.5 * (b.x_start + b.x_end), 0.5 * (b.y_min + b.y_max), -0.05)
        cs = pb.createCollisionShape(p.GEOM_BOX, halfExtents=self._belt_he)
        self._belt = pb.createMultiBody(0.0, cs, -1, self._belt_home)
        pb.changeDynamics(self._belt, -1, lateralFriction=b.friction, restitution=0.0)
        self._belt_inertia = pb.getDynamicsInfo(self._belt, -1)[2]
        self._belt_dynamic = False
        # the parking lot: a static shelf far below, parked objects are static too
        cs = pb.createCollisionShape(p.GEOM_BOX, halfExtents=(5, 5, 0.1))
        pb.createMultiBody(0.0, cs, -1, (0, 0, _PARK_Z - 0.1))

    def _build_gripper(self) -> None:
        g = self.config.gripper
        geo = g.geometry
        pb = self._pb
        he = (0.5 * geo.finger_thickness, 0.5 * geo.finger_width, 0.5 * geo.finger_length)
        self._fingers = []
        self._finger_cids = []
        self.finger_resets = 0
        self._w_cmd = 0.0
        self._w_last = 0.0
        self._squeeze_t = 0.0
        self.gripper_target = 0.0
        for s in (-1.0, 1.0):
            hv = _finger_hull(s, he)
            cs = pb.createCollisionShape(p.GEOM_MESH, vertices=hv.tolist())
            vs = pb.createVisualShape(p.GEOM_MESH, vertices=hv.tolist(),
                                      indices=_hull_triangles(hv))
            pos, orn = self._finger_pose(s, 0.0)
            body = pb.createMultiBody(g.finger_mass, cs, vs, pos, orn)
            pb.changeDynamics(body, -1, lateralFriction=g.finger_friction,
                              activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING)
            cid = pb.createConstraint(body, -1, -1, -1, p.JOINT_FIXED, (0, 0, 0), (0, 0, 0), pos,
                                      childFrameOrientation=orn)
            pb.changeConstraint(cid, pos, orn, maxForce=g.force)
            self._fingers.append(body)
            self._finger_cids.append(cid)
        pb.setCollisionFilterPair(self._fingers[0], self._fingers[1], -1, -1, 0)

    def _gripper_frame(self) -> tuple[np.ndarray, float]:
        """The gripper's centre (3,) in pybullet coordinates, and its yaw."""
        pos = self.gantry.position
        return np.array([pos["x"] - self._shift, pos["y"], pos["z"]]), pos["yaw"]

    def _to_pb(self, pos) -> tuple[float, float, float]:
        """Gantry-frame point -> pybullet coordinates (the belt frame)."""
        return (float(pos[0]) - self._shift, float(pos[1]), float(pos[2]))

    def _from_pb(self, pos) -> tuple[float, float, float]:
        """pybullet coordinates -> gantry-frame point."""
        return (float(pos[0]) + self._shift, float(pos[1]), float(pos[2]))

    def _finger_pose(self, s: float, w: float) -> tuple[tuple, tuple]:
        """Pose of finger ``s`` (-1 or +1) at opening ``w``: tip inner edge at
        s*w/2 along the closing direction, lifted on the arc by ``lift(w)``.
        Parallelogram fingers: the pads stay vertical while the tips swing."""
        geo = self.config.gripper.geometry
        g = self.gantry.position
        yaw = g["yaw"]
        off = s * (0.5 * w + 0.5 * geo.finger_thickness)
        L = geo.finger_length
        wc = min(max(w, 0.0), geo.max_opening)
        lift = L - math.sqrt(L * L - 0.25 * wc * wc)          # FingerGeometry.lift
        centre = (g["x"] - self._shift + math.cos(yaw) * off, g["y"] + math.sin(yaw) * off,
                  g["z"] + lift + 0.5 * L)
        return centre, (0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw))

    def _keep_finger_on_guide(self, s: float, body: int, pos: tuple, orn: tuple) -> None:
        """A real finger moves only along its closing direction, up to the
        mechanism's stops; the constraint that drives it here is as soft as
        the grip force in every direction, so a heavy object lying on a finger
        can pin it while the gantry goes on. A finger well beyond the lag a
        fast move gives (measured: up to 9 cm off the guide, 7 degrees of
        tilt, 5 cm past a stop) -- 12 cm off its guide, tilted 25 degrees, or
        8 cm past its stops -- is put back where the valve drives it and
        counted in ``finger_resets``."""
        pb = self._pb
        geo = self.config.gripper.geometry
        cur, cur_orn = self._pose_of(body)
        c, yaw = self._gripper_frame()
        dx, dy = math.cos(yaw), math.sin(yaw)
        ex, ey, ez = cur[0] - pos[0], cur[1] - pos[1], cur[2] - pos[2]
        along = ex * dx + ey * dy
        off2 = (ex - along * dx) ** 2 + (ey - along * dy) ** 2 + ez * ez
        # the finger's tip along d as a half opening (m)
        half = s * ((cur[0] - c[0]) * dx + (cur[1] - c[1]) * dy) - 0.5 * geo.finger_thickness
        dot = abs(sum(a * b for a, b in zip(cur_orn, orn, strict=True)))
        on_guide = off2 < 0.12 ** 2 and dot > _COS_HALF_25DEG
        if on_guide and -0.08 <= half <= 0.5 * geo.max_opening + 0.08:
            return
        pb.resetBasePositionAndOrientation(body, pos, orn)
        pb.resetBaseVelocity(body, (-self._frame_v, 0.0, 0.0), (0.0, 0.0, 0.0))
        self.finger_resets += 1

    def grip_force(self, w: float) -> float:
        """Squeeze per finger (N) at opening ``w``: the linkage's lever falls
        as the fingers swing out, F = force * (1 - 0.6 (w / max_opening)^2)."""
        g = self.config.gripper
        r = min(max(w, 0.0), g.geometry.max_opening) / g.geometry.max_opening
        return g.force * (1.0 - 0.6 * r * r)

    def _build_camera(self) -> None:
        cc = self.config.camera
        eye, tgt = np.array(cc.position, float), np.array(cc.target, float)
        f = tgt - eye
        f /= np.linalg.norm(f)
        right = np.cross(f, (0.0, 0.0, 1.0))
        right /= np.linalg.norm(right)
        down = np.cross(f, right)
        pose = np.eye(4)
        pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, f, eye
        self.camera_pose = pose
        fy = 0.5 * cc.height / math.tan(math.radians(cc.fov_v_deg) / 2)
        # principal point in the renderer's own pixel convention (measured: with
        # the textbook (W - 1) / 2, (H - 1) / 2 back-projected belt and wall
        # pixels land 0.5 px off, ~1.7 mm at 2 m; the tiny renderer samples pixel
        # corners, image rows flipped)
        self.camera_intrinsics = Intrinsics(cc.width, cc.height, fy, fy,
                                            0.5 * cc.width, 0.5 * cc.height - 1.0)
        self._near, self._far = 0.3 * cc.min_range, cc.max_range * 1.2
        self._eye, self._tgt, self._up = tuple(eye), tuple(tgt), tuple(-down)
        self._view = self._pb.computeViewMatrix(self._eye, self._tgt, self._up)
        self._view_shift = 0.0
        self._proj = self._pb.computeProjectionMatrixFOV(cc.fov_v_deg, cc.width / cc.height,
                                                         self._near, self._far)

    def true_projective_matrix(self) -> np.ndarray:
        """(4, 4) M with [x y z 1] ~ M [u v 1/z' 1] from the true camera pose
        and intrinsics: the exact calibration (ground truth, for tests/tools)."""
        K = self.camera_intrinsics
        Kinv = np.array([[1 / K.fx, 0, -K.cx / K.fx], [0, 1 / K.fy, -K.cy / K.fy], [0, 0, 1]])
        A = self.camera_pose[:3, :3] @ Kinv
        M = np.zeros((4, 4))
        M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = A[:, 0], A[:, 1], self.camera_pose[:3, 3], A[:, 2]
        M[3, 2] = 1.0
        return M

    # ------------------------------------------------------------------ objects
    def _create_body(self, spec: WasteSpec, pos, orn) -> int:
        pb = self._pb
        vs = -1
        if len(spec.parts) == 1 and spec.parts[0].geom == "hull":
            hv = spec.parts[0].vertices
            cs = pb.createCollisionShape(p.GEOM_MESH, vertices=hv.tolist())
            vs = pb.createVisualShape(p.GEOM_MESH, vertices=hv.tolist(),
                                      indices=_hull_triangles(hv))
            com = (0.0, 0.0, 0.0)
        else:
            vols = np.array([np.prod(pt.half_extents) for pt in spec.parts])
            offs = np.array([pt.offset for pt in spec.parts])
            com_v = (vols[:, None] * offs).sum(0) / vols.sum()
            cs = pb.createCollisionShapeArray(
                [p.GEOM_BOX] * len(spec.parts),
                halfExtents=[list(pt.half_extents) for pt in spec.parts],
                collisionFramePositions=[list(o - com_v) for o in offs],
            )
            com = (0.0, 0.0, 0.0)
        body = pb.createMultiBody(spec.mass, cs, vs, pos, orn, baseInertialFramePosition=com)
        act = p.ACTIVATION_STATE_ENABLE_SLEEPING if self.config.sleeping else \
            p.ACTIVATION_STATE_DISABLE_SLEEPING
        pb.changeDynamics(body, -1, lateralFriction=spec.friction, restitution=0.05,
                          rollingFriction=0.002, spinningFriction=0.002,
                          linearDamping=0.05, angularDamping=0.1, activationState=act)
        return body

    def _drop_pile(self, specs: list[WasteSpec]) -> None:
        """Drop objects into ``mix.piles`` random piles in the pile region: each
        object at a random spot near a pile centre, just above whatever was
        placed there before (by bounding box), then let physics settle them."""
        rng = self._rng_drop
        (x0, x1), (y0, y1) = self.config.pile_region
        n_p = self._mix.piles
        centres = np.column_stack([rng.uniform(x0, x1, n_p), rng.uniform(y0, y1, n_p)])
        spread = 0.5 * min(x1 - x0, y1 - y0) / math.sqrt(n_p)
        boxes: list[tuple[float, float, float, float, float]] = []
        for spec in specs:
            c = centres[rng.integers(n_p)]
            xy = np.clip(c + rng.normal(scale=spread, size=2), (x0, y0), (x1, y1))
            r = 0.5 * max(spec.extent)
            top = 0.0
            for bx, by, br, _bz0, bz1 in boxes:
                if abs(bx - xy[0]) < br + r and abs(by - xy[1]) < br + r:
                    top = max(top, bz1)
            z = top + 0.5 * max(spec.extent) + 0.01
            orn = random_orientation(rng, flat=spec.kind in ("sheet", "wood", "metal"))
            body = self._create_body(spec, self._to_pb((xy[0], xy[1], z)), orn)
            self._objs[body] = _Obj(body, spec, self._pb.getDynamicsInfo(body, -1)[2])
            boxes.append((float(xy[0]), float(xy[1]), r, z - r, z + r))

    def _redrop_spilled(self, rounds: int = 6) -> None:
        """Drop again, from 0.3-0.45 m over the pile region, every object the
        initial drop spilled (off the belt, into the chute, out of the working
        area), until none is; then zero the counters. A tall pile collapsing
        spilled 5-13 of 80 objects on seeds 0-2."""
        rng = self._rng_drop
        (x0, x1), (y0, y1) = self.config.pile_region
        for _ in range(rounds):
            self.step(1.0)            # let the last spills land and be counted
            spilled = [o for o in self._objs.values() if o.where not in ("working", "upstream")]
            if not spilled:
                break
            for o in spilled:
                pos = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)),
                       float(rng.uniform(0.3, 0.45)))
                self._unpark(o, pos, "working")
            self.step(self.config.settle_s)
        for o in self._objs.values():
            o.in_chute = o.lost = o.returned = 0
        self.chute_count = 0

    def add_object(self, spec: WasteSpec, pos, yaw: float = 0.0) -> int:
        """Place one object (for tests and experiments); returns its id."""
        with self.lock:
            orn = self._pb.getQuaternionFromEuler((0.0, 0.0, yaw))
            body = self._create_body(spec, self._to_pb(pos), orn)
            self._objs[body] = _Obj(body, spec, self._pb.getDynamicsInfo(body, -1)[2])
            return body

    def _park(self, o: _Obj, where: str, hold: bool = False) -> None:
        pb = self._pb
        if self._grasp is not None and self._grasp.body == o.body:
            self._release()
        k = list(self._objs).index(o.body)
        pb.resetBasePositionAndOrientation(o.body, (-4.5 + 0.5 * (k % 19), -4.5 + 0.5 * (k // 19),
                                                    _PARK_Z + 0.3), (0, 0, 0, 1))
        pb.resetBaseVelocity(o.body, (0, 0, 0), (0, 0, 0))
        pb.changeDynamics(o.body, -1, mass=0.0)
        o.frozen = False
        o.where = where
        o.parked_until = None if hold else self.t + self.config.return_delay
        if where == "in_chute":
            o.in_chute += 1
            self.chute_count += 1
        elif where in ("floor", "lost"):
            o.lost += 1

    def _return(self, o: _Obj) -> None:
        """Merry-go-round: re-drop ``o`` at a random spot upstream."""
        b = self.config.belt
        rng = self._rng_drop
        pos = (float(rng.uniform(b.x_start + 0.25, b.work_x0 - 0.25)),
               float(rng.uniform(b.y_min + 0.15, b.y_max - 0.15)),
               float(rng.uniform(0.2, 0.35)))
        self._unpark(o, pos, "upstream")
        o.returned += 1

    def _unpark(self, o: _Obj, pos: tuple[float, float, float], where: str) -> None:
        """Put a parked object back into the world at ``pos`` (gantry frame;
        random orientation, at rest, awake)."""
        orn = random_orientation(self._rng_drop, flat=o.spec.kind in ("sheet", "wood", "metal"))
        pb = self._pb
        pb.changeDynamics(o.body, -1, mass=o.spec.mass, localInertiaDiagonal=o.inertia)
        pb.resetBasePositionAndOrientation(o.body, self._to_pb(pos), orn)
        # at rest in the gantry frame: in the belt frame it moves against the belt
        pb.resetBaseVelocity(o.body, (-self._frame_v, 0, 0), (0, 0, 0))
        # a parked body sleeps; giving it its mass back does not wake it, and
        # a sleeping body would hang in the air forever
        pb.changeDynamics(o.body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP)
        o.where, o.parked_until = where, None

    def clear_belt(self, hold: bool = True) -> None:
        """Test helper: take every object off the belt (as if the belt ran
        empty). ``hold``: keep them (and those already parked) parked until
        ``release_parked``."""
        with self.lock:
            for o in self._objs.values():
                if o.where in _PARKED:
                    if hold:
                        o.parked_until = None
                else:
                    self._park(o, "cleared", hold=hold)

    def release_parked(self) -> None:
        """Let held-back parked objects return by the merry-go-round."""
        with self.lock:
            for o in self._objs.values():
                if o.parked_until is None and o.where in _PARKED:
                    o.parked_until = self.t + self.config.return_delay

    # ------------------------------------------------------------------ time
    @property
    def t(self) -> float:
        """Simulated time, seconds."""
        return self._steps * self.config.physics_dt

    def step(self, dt: float) -> None:
        """Advance physics, belt, gantry and gripper by ``dt`` simulated seconds."""
        if dt < 0:
            raise ValueError(f"step dt {dt} s < 0")
        with self.lock:
            h = self.config.physics_dt
            self._t_cmd = max(self._t_cmd, self.t) + dt
            n = math.floor((self._t_cmd - self.t) / h + 0.5)
            for _ in range(n):
                self._substep()

    def run_realtime(self, stop_event: threading.Event, rate: float = 1.0,
                     chunk: float = 0.01) -> None:
        """Step the world against the wall clock (``rate`` sim s per wall s)
        until ``stop_event`` is set; for wire emulators in threads. The wall
        clock paces the stepping only; physics steps stay fixed."""
        w0, t0 = time.monotonic(), self.t
        while not stop_event.is_set():
            lag = t0 + rate * (time.monotonic() - w0) - self.t
            if lag > 0:
                self.step(min(lag, chunk))
            else:
                stop_event.wait(min(chunk, -lag / rate))

    def _substep(self) -> None:
        cfg = self.config
        h = cfg.physics_dt
        pb = self._pb
        if self._shift > _REBASE:
            self._rebase()
        if self.estop:
            self.gantry.halt()
            self._belt_speed = 0.0
        if (self.plc_watchdog_s is not None and self._belt_speed > 0
                and self.t - self._last_feed > self.plc_watchdog_s):
            self._belt_speed = 0.0
        v_prev = np.array([self.gantry.velocity()[a] for a in ("x", "y", "z")])
        self.gantry.step(h)
        v_now = np.array([self.gantry.velocity()[a] for a in ("x", "y", "z")])
        self._acc = (v_now - v_prev) / h
        if self._calib_sphere is not None:
            self._place_calibration_sphere()
        # finger valve: the commanded opening ramps to the target
        dw = self.gripper_target - self._w_cmd
        step = cfg.gripper.speed * h
        self._w_cmd += max(-step, min(step, dw))
        f_grip = self.grip_force(self._w_last)
        # a gripped object is rigid: the fingers stop where they gripped it
        # (the squeeze otherwise drives them into thin objects, and the
        # opening sensor reads 'closed on nothing' for a held stick)
        w_drive = self._w_cmd if self._grasp is None else max(self._w_cmd, self._grasp.width)
        for s, cid, body in zip((-1.0, 1.0), self._finger_cids, self._fingers, strict=True):
            pos, orn = self._finger_pose(s, w_drive)
            self._move_constraint(cid, pos, orn, maxForce=f_grip)
            self._keep_finger_on_guide(s, body, pos, orn)
        self._drive_belt()
        if self._grasp is not None:
            gp, go = self._gripper_pose_world()
            wp, wo = pb.multiplyTransforms(gp, go, self._grasp.rel_pos, self._grasp.rel_orn)
            pb.changeConstraint(self._grasp.cid, wp, wo, maxForce=2000.0)
        pb.stepSimulation()
        self._steps += 1
        self._belt_pos += self._belt_speed * h
        if self.config.belt_frame:
            self._shift += self._belt_speed * h
        self._grasp_logic()
        if self._steps % 4 == 0:
            self._bookkeeping()

    def _drive_belt(self) -> None:
        if self.config.belt_frame:
            self._drive_belt_frame()
            return
        pb = self._pb
        v = self._belt_speed
        if v > 0 and not self._belt_dynamic:
            self._thaw_all()
            pb.changeDynamics(self._belt, -1, mass=_BELT_MASS)
            pb.changeDynamics(self._belt, -1, activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING)
            self._belt_dynamic = True
            for o in self._objs.values():   # wake resting bodies on the belt
                if o.parked_until is None and o.where in ("working", "upstream", "downstream"):
                    pb.changeDynamics(o.body, -1,
                                      activationState=p.ACTIVATION_STATE_WAKE_UP)
        if self._belt_dynamic:
            pb.resetBasePositionAndOrientation(self._belt, self._belt_home, (0, 0, 0, 1))
            pb.resetBaseVelocity(self._belt, (v, 0.0, 0.0), (0, 0, 0))
            if v == 0.0:
                pb.changeDynamics(self._belt, -1, mass=0.0)
                pb.changeDynamics(self._belt, -1,
                                  activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING)
                self._belt_dynamic = False

    def _rebase(self) -> None:
        """Move the belt frame back onto the gantry frame: every body in the
        cell (not the parked ones) moves by the travel so far, velocities
        kept, so nothing moves relative to anything else; pybullet's
        coordinates (and the renderer's floats) stay small in long runs."""
        pb, dx = self._pb, self._shift
        bodies = [o for o in self._objs.values() if o.where not in _PARKED]
        for o in bodies:
            pos, orn = self._pose_of(o.body)
            pb.resetBasePositionAndOrientation(o.body, (pos[0] + dx, pos[1], pos[2]), orn)
            if o.frozen:
                fx, fy, fz = o.frozen_at
                o.frozen_at = (fx + dx, fy, fz)
        for body in self._fingers:
            pos, orn = self._pose_of(body)
            pb.resetBasePositionAndOrientation(body, (pos[0] + dx, pos[1], pos[2]), orn)
        self._shift = 0.0
        if self._calib_sphere is not None:
            self._place_calibration_sphere()

    def _drive_belt_frame(self) -> None:
        """The belt frame: pybullet's coordinates travel with the belt, so the
        belt surface and everything resting on it stand still (and sleep, and
        freeze) while the belt runs; what stands in the gantry frame (the
        fingers, the camera, the belt's ends) moves against it. The slab, a
        static box, is moved back along its own length each sub-step, so its
        ends stay where the belt's ends are. On a change of belt speed, bodies
        touching nothing (in flight) keep their velocity in the gantry frame."""
        pb = self._pb
        v = self._belt_speed
        if v != self._frame_v:
            dv = v - self._frame_v
            for o in self._objs.values():
                if o.where in _PARKED or o.where == "held" or o.frozen:
                    continue
                if not pb.getContactPoints(bodyA=o.body):
                    lin, ang = pb.getBaseVelocity(o.body)
                    pb.resetBaseVelocity(o.body, (lin[0] - dv, lin[1], lin[2]), ang)
            self._frame_v = v
        if self._shift != self._slab_shift:
            pb.resetBasePositionAndOrientation(self._belt, self._to_pb(self._belt_home),
                                               (0, 0, 0, 1))
            self._slab_shift = self._shift

    # ------------------------------------------------------------------ gripper
    def _gripper_pose_world(self):
        c, yaw = self._gripper_frame()
        return tuple(float(v) for v in c), self._pb.getQuaternionFromEuler((0.0, 0.0, yaw))

    def set_gripper_opening(self, target_m: float) -> None:
        """Command the opening (m), clipped to [0, max_opening]."""
        with self.lock:
            mx = self.config.gripper.geometry.max_opening
            self.gripper_target = float(min(max(target_m, 0.0), mx))

    # ------------------------------------------------------------------ calibration sphere
    def mount_calibration_sphere(self, radius: float = 0.025, offset: float = 0.03) -> None:
        """Clip a calibration sphere of ``radius`` m on the closed fingers, its
        centre ``offset`` m straight below the closed tips (gantry (x, y, z -
        offset)). Visual only: no collision shape, so it pushes nothing and
        only the camera sees it. It follows the gantry every sub-step.
        Mounting again replaces the sphere."""
        if not (math.isfinite(radius) and 0.0 < radius <= 0.1):
            raise ValueError(f"calibration sphere radius must be in (0, 0.1] m, got {radius}")
        if not (math.isfinite(offset) and offset >= radius):
            raise ValueError(f"calibration sphere offset must be >= its radius {radius} m "
                             f"(below the tips), got {offset}")
        with self.lock:
            self.unmount_calibration_sphere()
            pb = self._pb
            vs = pb.createVisualShape(p.GEOM_SPHERE, radius=radius,
                                      rgbaColor=(0.9, 0.5, 0.1, 1.0))
            body = pb.createMultiBody(0.0, -1, vs, (0.0, 0.0, _PARK_Z))
            self._calib_sphere = (body, float(radius), float(offset))
            self._place_calibration_sphere()

    def unmount_calibration_sphere(self) -> None:
        """Remove the calibration sphere (no-op when none is mounted)."""
        with self.lock:
            if self._calib_sphere is not None:
                self._pb.removeBody(self._calib_sphere[0])
                self._calib_sphere = None

    @property
    def calibration_sphere(self) -> tuple[tuple[float, float, float], float] | None:
        """((x, y, z) centre in gantry metres, radius m) of the mounted sphere, or None."""
        with self.lock:
            if self._calib_sphere is None:
                return None
            c, _ = self._gripper_frame()
            centre = self._from_pb((c[0], c[1], c[2] - self._calib_sphere[2]))
            return centre, self._calib_sphere[1]

    def _place_calibration_sphere(self) -> None:
        body, _, offset = self._calib_sphere
        c, _ = self._gripper_frame()
        self._pb.resetBasePositionAndOrientation(
            body, (float(c[0]), float(c[1]), float(c[2] - offset)), (0.0, 0.0, 0.0, 1.0))

    def _opening_true(self) -> float:
        geo = self.config.gripper.geometry
        yaw = self.gantry.position["yaw"]
        h = 0.5 * geo.finger_length
        tips = []
        for body in self._fingers:
            (px, py, _), (qx, qy, qz, qw) = self._pose_of(body)
            # tip = centre - h * (the body's z axis), z axis from the quaternion
            tips.append((px - h * 2.0 * (qx * qz + qw * qy), py - h * 2.0 * (qy * qz - qw * qx)))
        along = ((tips[1][0] - tips[0][0]) * math.cos(yaw)
                 + (tips[1][1] - tips[0][1]) * math.sin(yaw))
        return max(0.0, along - geo.finger_thickness)

    def gripper_opening(self) -> float:
        """The opening sensor: tip-to-tip opening (m) with Gaussian noise."""
        with self.lock:
            w = self._opening_true() + self._rng_sens.normal(0.0, self.config.gripper.sensor_noise)
            return float(max(0.0, w))

    @property
    def gripper_busy(self) -> bool:
        """True while the finger valve still ramps or the fingers still move
        (the I/O node's 'in motion' bit)."""
        with self.lock:
            if abs(self._w_cmd - self.gripper_target) > 1e-6:
                return True
            # the opening changes only when the fingers move relative to each
            # other: fingers squeezing an object that the belt drags move
            # together, and that is settled, not busy
            va, vb = (np.asarray(self._pb.getBaseVelocity(b)[0]) for b in self._fingers)
            return float(np.linalg.norm(va - vb)) > 0.01

    def _grasp_logic(self) -> None:
        w = self._w_last = self._opening_true()
        if self._grasp is not None:
            if self.gripper_target > w + 0.005:
                self._release()
                return
            g = self._grasp
            o = self._objs[g.body]
            a = self._acc + np.array([0.0, 0.0, G])
            need_f = o.spec.mass * float(np.linalg.norm(a))
            if need_f > g.capacity_force * g.luck or need_f * g.arm > g.capacity_torque * g.luck:
                self._release()
                self._rejected = g.body
            return
        if self.gripper_target > w + 0.005:   # opening: a new grasp may be tried
            self._rejected = None
            self._squeeze_t = 0.0
            return
        if self._w_cmd > w - 0.003:           # not squeezing anything
            self._squeeze_t = 0.0
            return
        self._squeeze_t += self.config.physics_dt
        if self._squeeze_t < 0.05:           # let the contact manifold build up
            return
        pb = self._pb
        c0 = pb.getContactPoints(bodyA=self._fingers[0])
        if not c0:
            return
        c1 = pb.getContactPoints(bodyA=self._fingers[1])
        both = {c[2] for c in c0} & {c[2] for c in c1} & set(self._objs)
        if not both:
            return
        body = max(both, key=lambda b: self._objs[b].spec.mass)
        if body == self._rejected:
            return
        self._try_attach(body, [c for c in c0 if c[2] == body], [c for c in c1 if c[2] == body])

    def _try_attach(self, body: int, c0: list, c1: list) -> None:
        pb = self._pb
        o = self._objs[body]
        normals, mids = [], []
        for cs in (c0, c1):
            n = np.mean([c[7] for c in cs], axis=0)    # normal on B (object) toward A (finger)
            normals.append(n / (np.linalg.norm(n) + 1e-12))
            mids.append(np.array([c[6] for c in cs]).mean(axis=0))   # positionOnB
        # grasp depth: how far down the object's side the finger tips reach
        z_top = pb.getAABB(body)[1][2]
        tip_z = self.gantry.position["z"] + float(self.config.gripper.geometry.lift(self._w_last))
        depth = max(0.0, z_top - max(tip_z, min(m[2] for m in mids) - 0.01))
        patches = [depth, depth]
        edge = depth < 0.01
        cap_f, cap_t = grasp_capacity(normals, patches, edge, o.spec.friction,
                                      self.grip_force(self._w_last))
        com = np.array(pb.getBasePositionAndOrientation(body)[0])
        axis = mids[1] - mids[0]
        axis[2] = 0.0
        axis /= np.linalg.norm(axis) + 1e-12
        perp = np.cross(axis, (0.0, 0.0, 1.0))
        arm = abs(float(np.dot(com - 0.5 * (mids[0] + mids[1]), perp)))
        luck = float(np.exp(self._rng_grasp.normal(0.0, 0.25)))
        need = o.spec.mass * G
        if need > cap_f * luck or need * arm > cap_t * luck:
            self._rejected = body
            return
        gp, go = self._gripper_pose_world()
        op, oo = pb.getBasePositionAndOrientation(body)
        ip, io = pb.invertTransform(gp, go)
        rp, ro = pb.multiplyTransforms(ip, io, op, oo)
        cid = pb.createConstraint(body, -1, -1, -1, p.JOINT_FIXED, (0, 0, 0), (0, 0, 0), op,
                                  childFrameOrientation=oo)
        pb.changeConstraint(cid, op, oo, maxForce=2000.0)
        self._grasp = _Grasp(body, cid, rp, ro, cap_f, cap_t, arm, luck, self._w_last)
        o.where = "held"

    def _release(self) -> None:
        g = self._grasp
        if g is None:
            return
        self._pb.removeConstraint(g.cid)
        self._grasp = None
        self.releases.append((self.t, g.body))
        # the fingers start from where they held it: from the valve's closed
        # command they would squeeze the object out at metres per second
        self._w_cmd = max(self._w_cmd, g.width)
        o = self._objs[g.body]
        if o.where == "held":
            o.where = "working"

    # ------------------------------------------------------------------ belt / plc
    def set_belt_speed(self, v: float) -> None:
        """Belt speed (m/s, 0 <= v <= max_speed); ignored (stays 0) under e-stop."""
        mx = self.config.belt.max_speed
        if not 0.0 <= v <= mx:
            raise ValueError(f"belt speed {v} m/s not in [0, {mx}]")
        with self.lock:
            self._belt_speed = 0.0 if self.estop else float(v)

    @property
    def belt_speed(self) -> float:
        return self._belt_speed

    @property
    def belt_position(self) -> float:
        """Belt encoder: metres travelled since start."""
        return self._belt_pos

    def feed_plc_watchdog(self) -> None:
        """The PLC dead-man: with ``plc_watchdog_s`` set, the belt halts when
        this is not called for that long (sim time)."""
        with self.lock:
            self._last_feed = self.t

    # ------------------------------------------------------------------ bookkeeping
    def _bookkeeping(self) -> None:
        b, ch = self.config.belt, self.config.chute
        pb = self._pb
        tip = tuple(float(v) for v in self._gripper_frame()[0])
        for o in self._objs.values():
            if o.where in _PARKED:
                # the merry-go-round is part of the line: it delivers only
                # while the belt runs (a halted line, e.g. for calibration,
                # stays clear)
                if (o.parked_until is not None and self.t >= o.parked_until
                        and self._belt_speed > 0):
                    self._return(o)
                continue
            if o.where == "held":
                continue
            # a frozen body is static: it stays where it froze
            xp, y, z = o.frozen_at if o.frozen else self._pose_of(o.body)[0]
            x = xp + self._shift
            at_end = (self._belt_speed > 0 and self.config.belt_frame
                      and not b.x_start + _END_ZONE < x < b.x_end - _END_ZONE)
            if at_end:
                # near an end of the running belt the slab moves under a body
                # in the belt frame: it must not sleep there (it would hang
                # in the air)
                if o.frozen:
                    self._thaw(o)
                pb.changeDynamics(o.body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP)
            elif self.config.freeze_distance > 0:
                self._freeze_lever(o, (xp, y, z), tip)
            if z < -0.06:
                if ch.x[0] <= x <= ch.x[1] and ch.y[0] <= y <= ch.y[1]:
                    self._park(o, "in_chute")
                elif x > b.x_end:
                    self._park(o, "lost")
                else:
                    self._park(o, "floor")
            elif x < b.work_x0:
                o.where = "upstream"
            elif x > b.work_x1:
                o.where = "downstream"
            else:
                o.where = "working"

    def _freeze_lever(self, o: _Obj, pos: tuple, tip: tuple) -> None:
        """Speed lever: an object at rest (in the belt frame) farther than
        ``freeze_distance`` from the gripper tip (``pos``, ``tip`` in pybullet
        coordinates) is made static; it thaws when the gripper comes within
        0.75 of that distance. Without ``belt_frame`` a running belt thaws
        every object (they ride on the slab by friction)."""
        pb = self._pb
        d = math.dist(pos, tip)
        lim = self.config.freeze_distance
        moving = self._belt_speed > 0 and not self.config.belt_frame
        if o.frozen:
            if moving or d < 0.75 * lim:
                self._thaw(o)
            return
        if moving or d < lim:
            return
        v, w = self._vel_of(o.body)
        if sum(c * c for c in v) < 4e-4 and sum(c * c for c in w) < 0.05:
            pb.resetBaseVelocity(o.body, (0, 0, 0), (0, 0, 0))
            pb.changeDynamics(o.body, -1, mass=0.0)
            o.frozen = True
            o.frozen_at = pos

    def _thaw(self, o: _Obj) -> None:
        pb = self._pb
        pb.changeDynamics(o.body, -1, mass=o.spec.mass, localInertiaDiagonal=o.inertia)
        pb.changeDynamics(o.body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP)
        o.frozen = False

    def _thaw_all(self) -> None:
        for o in self._objs.values():
            if o.frozen:
                self._thaw(o)

    # ------------------------------------------------------------------ camera
    def render_depth(self) -> tuple[np.ndarray, float]:
        """Render the depth camera: ((H, W) float32 metres, 0 = invalid; t)."""
        with self.lock:
            cc = self.config.camera
            if self._view_shift != self._shift:     # the camera stands in the gantry frame
                self._view = self._pb.computeViewMatrix(self._to_pb(self._eye),
                                                        self._to_pb(self._tgt), self._up)
                self._view_shift = self._shift
            _, _, _, zbuf, _ = self._pb.getCameraImage(
                cc.width, cc.height, self._view, self._proj, renderer=p.ER_TINY_RENDERER,
                flags=p.ER_NO_SEGMENTATION_MASK)
            t = self.t
            zb = np.asarray(zbuf, dtype=np.float64).reshape(cc.height, cc.width)
            rng = self._rng_cam
        n, f = self._near, self._far
        z = f * n / (f - (f - n) * zb)
        valid = (zb < 1.0 - 1e-7) & (z >= cc.min_range) & (z <= cc.max_range)
        valid &= ~self._grazing(z, math.cos(math.radians(cc.grazing_deg)))
        valid &= rng.random(z.shape) >= cc.dropout
        noisy = z + rng.normal(size=z.shape) * (cc.noise_k * z * z)
        noisy = np.round(noisy / cc.quantum) * cc.quantum
        out = np.where(valid, noisy, 0.0).astype(np.float32)
        return out, t

    def _grazing(self, z: np.ndarray, cos_max: float) -> np.ndarray:
        """(H, W) bool: pixels whose surface normal (from back-projected
        neighbours) is more than acos(cos_max) from the ray, and the border
        (no normal there). Per component, on the interior only: the stacked
        (H, W, 3) arrays with np.cross took two thirds of a capture."""
        K = self.camera_intrinsics
        h, w = z.shape
        u = (np.arange(w) - K.cx) / K.fx
        v = (np.arange(h) - K.cy) / K.fy
        X, Y = z * u[None, :], z * v[:, None]
        c = (slice(1, -1), slice(1, -1))

        def diff(a, axis, fwd):
            # one-sided difference along axis (1: u, 0: v) on the interior
            if axis == 1:
                return a[1:-1, 2:] - a[1:-1, 1:-1] if fwd else a[1:-1, 1:-1] - a[1:-1, :-2]
            return a[2:, 1:-1] - a[1:-1, 1:-1] if fwd else a[1:-1, 1:-1] - a[:-2, 1:-1]

        d = []
        for axis in (1, 0):
            # toward the neighbour of closer depth, so that depth edges (an
            # object in front of the belt) are not taken as surfaces
            fz, bz = diff(z, axis, True), diff(z, axis, False)
            m = np.abs(fz) < np.abs(bz)
            d.append([np.where(m, diff(X, axis, True), diff(X, axis, False)),
                      np.where(m, diff(Y, axis, True), diff(Y, axis, False)),
                      np.where(m, fz, bz)])
        (a0, a1, a2), (b0, b1, b2) = d
        n0, n1, n2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
        P0, P1, P2 = X[c], Y[c], z[c]
        norms = (np.sqrt(n0 * n0 + n1 * n1 + n2 * n2) * np.sqrt(P0 * P0 + P1 * P1 + P2 * P2)
                 + 1e-12)
        out = np.ones(z.shape, dtype=bool)
        out[c] = np.abs(n0 * P0 + n1 * P1 + n2 * P2) / norms < cos_max
        return out

    # ------------------------------------------------------------------ truth
    def ground_truth(self) -> dict[int, dict]:
        """Per object id: kind, mass, where, counts. For scoring only."""
        with self.lock:
            return {
                b: {"kind": o.spec.kind, "mass": o.spec.mass, "where": o.where,
                    "in_chute": o.in_chute, "lost": o.lost, "returned": o.returned}
                for b, o in self._objs.items()
            }

    def held_object(self) -> int | None:
        with self.lock:
            return None if self._grasp is None else self._grasp.body

    def object_pose(self, body: int) -> tuple[tuple, tuple]:
        """Ground-truth pose (position of the centre of mass in the gantry
        frame, quaternion xyzw)."""
        with self.lock:
            pos, orn = self._pb.getBasePositionAndOrientation(body)
            return self._from_pb(pos), orn

    def object_ids(self) -> list[int]:
        return list(self._objs)

    def object_aabb(self, body: int) -> tuple[tuple, tuple]:
        """Axis-aligned bounding box (lo (3,), hi (3,)) in the gantry frame, m."""
        with self.lock:
            lo, hi = self._pb.getAABB(body)
            return self._from_pb(lo), self._from_pb(hi)

    def object_spec(self, body: int) -> WasteSpec:
        return self._objs[body].spec

    def count_where(self) -> dict[str, int]:
        with self.lock:
            out: dict[str, int] = {}
            for o in self._objs.values():
                out[o.where] = out.get(o.where, 0) + 1
            return out

    def close(self) -> None:
        with self.lock:
            if self._pb is not None:
                self._pb.disconnect()
                self._pb = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
