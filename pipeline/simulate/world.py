"""Geometry and game dynamics of the simulated SPL match, free of any pixel code.

Units are metres, radians and seconds. World frame: x along the field towards the opponent
goal, y to the left, z up, origin on the centre mark. Keeping the game logic apart from the
renderer lets the dynamics stay deterministic and independent of the image sizes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# SPL field (rule book dimensions).
FIELD_LENGTH = 9.0
FIELD_WIDTH = 6.0
BORDER_STRIP = 0.7
LINE_WIDTH = 0.05
CENTER_CIRCLE_RADIUS = 0.75
PENALTY_AREA = (1.65, 4.0)  # depth along x, width along y
GOAL_AREA = (0.6, 2.2)
PENALTY_MARK_DISTANCE = 1.3  # goal line to the centre of the mark
MARK_SIZE = 0.1
GOAL_INNER_WIDTH = 1.5
GOAL_POST_RADIUS = 0.05
GOAL_HEIGHT = 0.8
GOAL_DEPTH = 0.5
CARPET_HALF = (FIELD_LENGTH / 2 + BORDER_STRIP, FIELD_WIDTH / 2 + BORDER_STRIP)

BALL_RADIUS = 0.05
ROBOT_HEIGHT = 0.58

# NAO V6 head cameras: offset from the neck joint (head frame) and downward tilt.
H_FOV = math.radians(56.3)
NECK_HEIGHT = 0.445
CAMERA_MOUNTS = {
    "upper": (np.array([0.058, 0.0, 0.063]), math.radians(1.2)),
    "lower": (np.array([0.050, 0.0, 0.017]), math.radians(39.7)),
}
HEAD_YAW_LIMIT = math.radians(100.0)
HEAD_PITCH_LIMITS = (math.radians(-30.0), math.radians(29.0))  # positive looks down

# Camera axes (x right, y down, z forward) expressed in the head frame (x forward, y left, z up).
_CAM_IN_HEAD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Positive angles tip the x axis downwards, as NAO head pitch does."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rodrigues(axis_angle: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis * angle)."""
    angle = float(np.linalg.norm(axis_angle))
    if angle < 1e-12:
        return np.eye(3)
    k = axis_angle / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def clamp(x: float, lo: float, hi: float) -> float:
    """Scalar clip (np.clip costs microseconds per call, and the game loop makes many)."""
    return lo if x < lo else hi if x > hi else x


@dataclass(frozen=True)
class Camera:
    """Pinhole camera. Pixel coordinates are continuous: the image spans [0, W] x [0, H] and
    the centre of pixel column j lies at x = j + 0.5 (OpenCV drawing uses x - 0.5)."""

    name: str
    width: int
    height: int
    f: float
    cx: float
    cy: float
    rot: np.ndarray  # world -> camera
    pos: np.ndarray  # optical centre in world coordinates

    def to_cam(self, pts: np.ndarray) -> np.ndarray:
        return (np.asarray(pts, float) - self.pos) @ self.rot.T

    def project(self, pc: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) with z > 0 to pixel coordinates (..., 2)."""
        z = pc[..., 2:3]
        return np.concatenate([self.f * pc[..., 0:1] / z + self.cx, self.f * pc[..., 1:2] / z + self.cy], -1)

    def rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Unnormalised world directions through pixel coordinates u, v."""
        d = np.stack([(u - self.cx) / self.f, (v - self.cy) / self.f, np.ones_like(u, dtype=float)], -1)
        return d @ self.rot

    def plane_homography(self, origin: np.ndarray, du: np.ndarray, dv: np.ndarray) -> np.ndarray:
        """Homography from texture pixels (column c, row r; OpenCV centres) of a planar texture
        whose texel (c, r) covers the world point origin + (c + 0.5) du + (r + 0.5) dv, to
        OpenCV image pixels."""
        k = np.array([[self.f, 0.0, self.cx - 0.5], [0.0, self.f, self.cy - 0.5], [0.0, 0.0, 1.0]])
        o = self.rot @ (origin + 0.5 * du + 0.5 * dv - self.pos)
        return k @ np.stack([self.rot @ du, self.rot @ dv, o], 1)


def clip_near(pc: np.ndarray, near: float = 0.02) -> np.ndarray:
    """Clip a convex polygon (N, 3) in camera coordinates to z >= near (Sutherland-Hodgman)."""
    inside = pc[:, 2] >= near
    if inside.all():
        return pc
    out = []
    n = len(pc)
    for i in range(n):
        a, b = pc[i], pc[(i + 1) % n]
        ia, ib = inside[i], inside[(i + 1) % n]
        if ia:
            out.append(a)
        if ia != ib:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if len(out) >= 3 else np.zeros((0, 3))


@dataclass
class Ball:
    pos: np.ndarray  # (2,) contact point on the ground
    vel: np.ndarray  # (2,) m/s
    orient: np.ndarray  # body -> world rotation, turned by rolling
    friction: float  # rolling deceleration, m/s^2

    @property
    def center(self) -> np.ndarray:
        return np.array([self.pos[0], self.pos[1], BALL_RADIUS])


@dataclass
class Robot:
    pos: np.ndarray
    heading: float
    team: int  # 0: observer's team, 1: opponents
    role: str  # "observer", "striker", "supporter", "defender", "keeper", "walker" or "idle"
    max_speed: float
    vel: np.ndarray = field(default_factory=lambda: np.zeros(2))
    turn_rate: float = 0.0
    phase: float = 0.0  # gait phase
    gait: float = 0.0  # gait amplitude 0..1, follows the walking speed
    target: np.ndarray = field(default_factory=lambda: np.zeros(2))
    timer: float = 0.0
    kick_cooldown: float = 0.0
    fall: float = 0.0  # 0 upright .. 1 lying on the ground
    fall_dir: float = 1.0  # +1 falls forward, -1 backward
    fall_timer: float = 0.0
    mode: str = "walk"
    head_yaw: float = 0.0
    head_pitch: float = 0.15
    head_vel: np.ndarray = field(default_factory=lambda: np.zeros(2))
    gaze: np.ndarray = field(default_factory=lambda: np.zeros(2))  # look-around head angles (yaw, pitch)
    offset: np.ndarray = field(default_factory=lambda: np.zeros(2))  # where supporters/defenders stand, from the ball
    upper_first: bool = True  # track close balls with the upper camera as long as possible


@dataclass(frozen=True)
class Sphere:
    center: np.ndarray
    radius: float
    forward: np.ndarray  # where the face plate looks


@dataclass(frozen=True)
class RobotMesh:
    """A NAO-like robot as boxes: corners (N, 8, 3) in world coordinates, where bit 2 of the
    corner index is the box's +x side, bit 1 its +y side and bit 0 its +z side (robot frame)."""

    corners: np.ndarray
    rot: np.ndarray  # robot frame -> world; its columns are the box face normals
    materials: tuple[str, ...]  # "shell", "joint", "jersey" or "sole" per box
    head: Sphere | None


# Robot model: centre in the robot frame, half sizes, material, swing group ("L"/"R" legs move
# with the gait, "AL"/"AR" arms swing against them).
_NAO_BOXES = [
    ((0.015, 0.050, 0.020), (0.080, 0.045, 0.020), "sole", "L"),
    ((0.015, -0.050, 0.020), (0.080, 0.045, 0.020), "sole", "R"),
    ((0.000, 0.050, 0.100), (0.035, 0.035, 0.060), "shell", "L"),
    ((0.000, -0.050, 0.100), (0.035, 0.035, 0.060), "shell", "R"),
    ((0.010, 0.050, 0.170), (0.032, 0.030, 0.018), "joint", "L"),
    ((0.010, -0.050, 0.170), (0.032, 0.030, 0.018), "joint", "R"),
    ((0.000, 0.050, 0.235), (0.045, 0.040, 0.050), "shell", "L"),
    ((0.000, -0.050, 0.235), (0.045, 0.040, 0.050), "shell", "R"),
    ((0.000, 0.000, 0.295), (0.045, 0.090, 0.025), "joint", ""),
    ((0.000, 0.000, 0.385), (0.052, 0.078, 0.080), "jersey", ""),
    ((0.000, 0.105, 0.440), (0.032, 0.028, 0.028), "shell", "AL"),
    ((0.000, -0.105, 0.440), (0.032, 0.028, 0.028), "shell", "AR"),
    ((0.005, 0.110, 0.375), (0.026, 0.024, 0.045), "shell", "AL"),
    ((0.005, -0.110, 0.375), (0.026, 0.024, 0.045), "shell", "AR"),
    ((0.030, 0.110, 0.300), (0.034, 0.026, 0.036), "shell", "AL"),
    ((0.030, -0.110, 0.300), (0.034, 0.026, 0.036), "shell", "AR"),
    ((0.000, 0.000, 0.470), (0.020, 0.020, 0.012), "joint", ""),
]
_NAO_MEDIUM = [  # a few metres away: one box per leg and arm
    ((0.015, 0.050, 0.020), (0.080, 0.045, 0.020), "sole", "L"),
    ((0.015, -0.050, 0.020), (0.080, 0.045, 0.020), "sole", "R"),
    ((0.000, 0.050, 0.165), (0.045, 0.040, 0.125), "shell", "L"),
    ((0.000, -0.050, 0.165), (0.045, 0.040, 0.125), "shell", "R"),
    ((0.000, 0.000, 0.365), (0.052, 0.080, 0.100), "jersey", ""),
    ((0.010, 0.110, 0.370), (0.030, 0.027, 0.095), "shell", "AL"),
    ((0.010, -0.110, 0.370), (0.030, 0.027, 0.095), "shell", "AR"),
]
_NAO_COARSE = [  # far away a handful of boxes looks the same and is much cheaper
    ((0.015, 0.000, 0.150), (0.060, 0.095, 0.150), "shell", ""),
    ((0.000, 0.000, 0.385), (0.052, 0.078, 0.080), "jersey", ""),
    ((0.005, 0.000, 0.370), (0.030, 0.135, 0.070), "shell", ""),
]
_GROUPS = ("L", "R", "AL", "AR", "")
_SIGNS = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], float) * 2.0 - 1.0


def _model_arrays(parts) -> tuple[np.ndarray, np.ndarray, tuple[str, ...], np.ndarray]:
    centres = np.array([p[0] for p in parts])
    halves = np.array([p[1] for p in parts])
    groups = np.array([_GROUPS.index(p[3]) for p in parts])
    return centres, halves, tuple(p[2] for p in parts), groups


_MODELS = {0: _model_arrays(_NAO_BOXES), 1: _model_arrays(_NAO_MEDIUM), 2: _model_arrays(_NAO_COARSE)}
HEAD_CENTER_Z = 0.52
HEAD_RADIUS = 0.06


def robot_model(robot: Robot, detail: int = 0) -> RobotMesh:
    """World-space boxes and head of a NAO-like robot in its current gait/fall pose; detail
    0 is the full model, 1 and 2 are coarser levels of detail for distant robots."""
    swing = 0.035 * robot.gait * math.sin(robot.phase)
    lift_l = 0.018 * robot.gait * max(0.0, math.sin(robot.phase + math.pi / 2))
    lift_r = 0.018 * robot.gait * max(0.0, math.sin(robot.phase - math.pi / 2))
    bob = 0.006 * robot.gait * math.cos(2 * robot.phase)
    offsets = np.array([  # per swing group, in _GROUPS order
        [swing, 0.0, lift_l], [-swing, 0.0, lift_r], [-0.8 * swing, 0.0, bob], [0.8 * swing, 0.0, bob], [0.0, 0.0, bob],
    ])
    centres, halves, materials, groups = _MODELS[detail]
    local = (centres + offsets[groups])[:, None, :] + _SIGNS[None] * halves[:, None, :]
    # Falling tips the whole body about a ground axis under the feet.
    body = rot_z(robot.heading) @ rot_y(robot.fall_dir * robot.fall * math.radians(88.0))
    pivot = np.array([robot.pos[0], robot.pos[1], 0.0])
    head_centre = body @ np.array([0.0, 0.0, HEAD_CENTER_Z + bob]) + pivot
    head = Sphere(head_centre, HEAD_RADIUS, body @ rot_z(robot.head_yaw)[:, 0])
    return RobotMesh(local @ body.T + pivot, body, materials, head)


def body_end(robot: Robot) -> np.ndarray:
    """Ground position (x, y) of the head end of a robot's body when it lies fully down."""
    return robot.pos + robot.fall_dir * 0.5 * np.array([math.cos(robot.heading), math.sin(robot.heading)])


def goal_posts() -> list[np.ndarray]:
    """Ground centres (x, y) of the four goal posts."""
    half = GOAL_INNER_WIDTH / 2 + GOAL_POST_RADIUS
    x = FIELD_LENGTH / 2 + LINE_WIDTH / 2 + GOAL_POST_RADIUS  # posts stand just behind the line
    return [np.array([sx * x, sy * half]) for sx in (-1.0, 1.0) for sy in (-1.0, 1.0)]


class World:
    """The game state at one instant plus its 30 Hz update rule.

    The observer (robots[0]) walks, chases and kicks the ball and moves its head with
    velocity/acceleration limits, so the two head cameras move smoothly like on a NAO.
    """

    def __init__(self, rng: np.random.Generator, room_half: tuple[float, float]):
        self.rng = rng
        self.time = 0.0
        self.room_half = room_half
        lx, ly = FIELD_LENGTH / 2, FIELD_WIDTH / 2
        self.ball = Ball(
            pos=np.array([rng.uniform(-lx + 0.3, lx - 0.3), rng.uniform(-ly + 0.3, ly - 0.3)]),
            vel=rng.normal(0.0, 0.4, 2),
            orient=rodrigues(rng.normal(0.0, 2.0, 3)),
            friction=float(rng.uniform(0.35, 0.8)),
        )
        # The observer starts somewhere in front of the ball or far from it, facing roughly at it.
        dist = float(np.exp(rng.uniform(np.log(0.5), np.log(7.0))))
        ang = rng.uniform(-math.pi, math.pi)
        opos = np.clip(self.ball.pos + dist * np.array([math.cos(ang), math.sin(ang)]), [-lx, -ly], [lx, ly])
        to_ball = self.ball.pos - opos
        observer = Robot(
            pos=opos,
            heading=math.atan2(to_ball[1], to_ball[0]) + rng.normal(0.0, 0.5),
            team=0,
            role="observer",
            max_speed=float(rng.uniform(0.22, 0.32)),
        )
        observer.mode = "chase" if rng.random() < 0.5 else "watch"
        observer.target = opos.copy()
        observer.timer = float(rng.uniform(3.0, 8.0))
        observer.upper_first = bool(rng.random() < 0.7)
        self.robots = [observer]
        # Both teams have a striker; the others crowd the ball, guard it, keep goal or stand by.
        roles = ("supporter", "defender", "keeper", "walker")
        extra = [(role, team) for role in roles for team in (0, 1)] + [("idle", 1)]
        chosen = rng.permutation(len(extra))[: int(rng.integers(1, 6))]
        cast = [("striker", 0), ("striker", 1)] + [extra[k] for k in chosen]
        for role, team in cast:
            if role == "keeper":
                gx = (-lx + 0.35) if team == 0 else (lx - 0.35)
                pos = np.array([gx, rng.uniform(-0.6, 0.6)])
            elif role == "idle" and rng.random() < 0.5:
                pos = np.array([rng.uniform(-3.5, 3.5), rng.choice([-1.0, 1.0]) * (ly + 0.3)])  # penalised at the side
            elif role in ("striker", "supporter", "defender"):  # the game is on: close to the ball
                ang = rng.uniform(-math.pi, math.pi)
                pos = self.ball.pos + rng.uniform(0.4, 2.0) * np.array([math.cos(ang), math.sin(ang)])
            else:
                pos = np.array([rng.uniform(-lx + 0.5, lx - 0.5), rng.uniform(-ly + 0.3, ly - 0.3)])
            self.robots.append(
                Robot(
                    pos=pos,
                    heading=float(rng.uniform(-math.pi, math.pi)),
                    team=team,
                    role=str(role),
                    max_speed=float(rng.uniform(0.18, 0.33)),
                    phase=float(rng.uniform(0, 2 * math.pi)),
                    target=pos.copy(),
                    timer=float(rng.uniform(0.0, 3.0)),
                )
            )
        self._meshes: dict[tuple[int, int], RobotMesh] = {}

    def mesh(self, index: int, detail: int = 0) -> RobotMesh:
        """Robot ``index``'s mesh at the current step, built once and shared by both cameras
        and the shadow pass."""
        key = (index, detail)
        if key not in self._meshes:
            self._meshes[key] = robot_model(self.robots[index], detail)
        return self._meshes[key]

    # ------------------------------------------------------------------ cameras
    def camera(
        self, name: str, width: int, height: int, f_scale: float = 1.0, principal: tuple[float, float] = (0.0, 0.0)
    ) -> Camera:
        """Pose of one head camera of the observer now (walking sway included)."""
        r = self.robots[0]
        offset, tilt = CAMERA_MOUNTS[name]
        sway_roll = 0.025 * r.gait * math.sin(r.phase) + 0.004 * math.sin(1.7 * self.time)
        sway_pitch = 0.012 * r.gait * math.sin(2 * r.phase + 0.5) + 0.003 * math.sin(1.1 * self.time)
        body = rot_z(r.heading) @ rot_y(sway_pitch) @ rot_x(sway_roll)
        head = body @ rot_z(r.head_yaw) @ rot_y(r.head_pitch)
        neck = np.array([r.pos[0], r.pos[1], NECK_HEIGHT + 0.007 * r.gait * math.cos(2 * r.phase)])
        pos = neck + head @ offset
        cam_to_world = head @ rot_y(tilt) @ _CAM_IN_HEAD
        f = f_scale * (width / 2) / math.tan(H_FOV / 2)
        cx, cy = width / 2 + principal[0], height / 2 + principal[1]
        return Camera(name, width, height, f, cx, cy, cam_to_world.T.copy(), pos)

    # ------------------------------------------------------------------ dynamics
    def step(self, dt: float) -> None:
        self.time += dt
        self._meshes.clear()
        for robot in self.robots:
            self._behave(robot, dt)
        self._separate()
        self._move_ball(dt)

    def _behave(self, r: Robot, dt: float) -> None:
        rng = self.rng
        r.timer -= dt
        r.kick_cooldown -= dt
        ball = self.ball.pos
        if r.fall > 0.0 or (r.role != "observer" and r.vel @ r.vel > 0.01 and rng.random() < 0.0004):  # ~1 %/s walking
            self._fall(r, dt)
            return
        goal = np.array([FIELD_LENGTH / 2 if r.team == 0 else -FIELD_LENGTH / 2, 0.0])
        if r.role == "observer":
            self._observer(r, dt)
            return
        if r.role == "striker":
            # The striker nearest to the ball goes for it (the chasing observer counts as one).
            mates = [o for o in self.robots if o.team == r.team and (o.role == "striker" or o.mode == "chase")]
            nearest = min(mates, key=lambda o: float(np.linalg.norm(o.pos - ball)))
            if nearest is r:
                self._approach_and_kick(r, goal, dt)
                return
            r.target = 0.5 * (ball + goal * 0.3) + np.array([0.0, 1.2 if r.pos[1] > 0 else -1.2])
        elif r.role in ("supporter", "defender"):
            # Supporters hover around the ball; defenders stand between it and their goal.
            if r.timer <= 0.0:
                r.timer = float(rng.uniform(1.5, 4.0))
                ang = rng.uniform(-math.pi, math.pi)
                r.offset = rng.uniform(0.6, 1.3) * np.array([math.cos(ang), math.sin(ang)])
            if r.role == "defender":
                back = -goal - ball  # towards the own goal
                back /= max(1e-6, float(np.linalg.norm(back)))
                r.target = ball + back * float(np.linalg.norm(r.offset)) + 0.3 * r.offset
            else:
                r.target = ball + r.offset
            to_ball = ball - r.pos
            near = float(np.linalg.norm(r.target - r.pos)) < 0.25
            to = r.target - r.pos
            self._walk(r, r.target, math.atan2(to_ball[1], to_ball[0]) if near else math.atan2(to[1], to[0]), dt)
            return
        elif r.role == "keeper":
            gx = -goal[0] * (FIELD_LENGTH / 2 - 0.3) / (FIELD_LENGTH / 2)
            r.target = np.array([gx, float(np.clip(ball[1] * 0.3, -0.6, 0.6))])
            if np.linalg.norm(ball - r.pos) < 0.6:
                self._approach_and_kick(r, goal, dt)
                return
        elif r.role == "walker":
            if r.timer <= 0.0:
                r.timer = float(rng.uniform(2.0, 6.0))
                r.target = np.array([rng.uniform(-4.0, 4.0), rng.uniform(-2.7, 2.7)])
        else:  # idle robots turn on the spot now and then
            if r.timer <= 0.0:
                r.timer = float(rng.uniform(2.0, 6.0))
                r.target = r.pos + rng.normal(0.0, 0.15, 2)
        to = r.target - r.pos
        self._walk(r, r.target, math.atan2(to[1], to[0]) if to @ to > 0.04 else r.heading, dt)

    def _fall(self, r: Robot, dt: float) -> None:
        """Fall over (0.6 s), lie a few seconds, get up again (2 s)."""
        if r.fall == 0.0:
            r.fall_dir = 1.0 if self.rng.random() < 0.5 else -1.0
            r.fall_timer = float(self.rng.uniform(3.0, 7.0))
            r.mode = "falling"
        r.vel = np.zeros(2)
        r.gait = max(0.0, r.gait - 3.0 * dt)
        if r.mode == "falling":
            r.fall = min(1.0, r.fall + dt / 0.6)
            if r.fall >= 1.0:
                r.mode = "lying"
        elif r.mode == "lying":
            r.fall_timer -= dt
            if r.fall_timer <= 0.0:
                r.mode = "getup"
        else:
            r.fall = max(0.0, r.fall - dt / 2.0)
            if r.fall == 0.0:
                r.mode = "walk"

    def _walk(self, r: Robot, target: np.ndarray, heading: float, dt: float, speed: float | None = None) -> None:
        """Omnidirectional walk with limited acceleration and turn rate; robots stay on the carpet."""
        limit = np.array(CARPET_HALF) - 0.3
        to = np.clip(target, -limit, limit) - r.pos
        dist = float(np.linalg.norm(to))
        vmax = r.max_speed if speed is None else speed
        want = to / dist * min(vmax, 1.2 * dist) if dist > 0.03 else np.zeros(2)
        facing = abs(wrap_angle(math.atan2(to[1], to[0]) - r.heading)) if dist > 0.03 else 0.0
        want *= max(0.35, math.cos(min(facing, math.pi / 2)))  # sideways/backwards is slower
        dv = want - r.vel
        amax = 0.5 * dt
        n = float(np.linalg.norm(dv))
        r.vel = r.vel + (dv if n < amax else dv / n * amax)
        r.pos = r.pos + r.vel * dt
        turn = clamp(2.0 * wrap_angle(heading - r.heading), -1.0, 1.0)
        r.turn_rate += clamp(turn - r.turn_rate, -4.0 * dt, 4.0 * dt)
        r.heading = wrap_angle(r.heading + r.turn_rate * dt)
        moving = min(1.0, float(np.linalg.norm(r.vel)) / 0.12 + abs(r.turn_rate) / 0.6)
        r.gait += (moving - r.gait) * min(1.0, 3.0 * dt)
        if r.gait > 0.05:
            r.phase = (r.phase + 2 * math.pi * 1.8 * dt) % (2 * math.pi)

    def _approach_and_kick(self, r: Robot, goal: np.ndarray, dt: float) -> bool:
        """Walk behind the ball (seen from the goal) and kick it; returns True on a kick."""
        ball = self.ball.pos
        aim = goal - ball
        aim /= max(1e-6, float(np.linalg.norm(aim)))
        to_ball = ball - r.pos
        dist = float(np.linalg.norm(to_ball))
        spot = ball - aim * 0.17 if dist < 0.8 else ball - to_ball / max(dist, 1e-6) * 0.17
        heading = math.atan2(to_ball[1], to_ball[0]) if dist > 0.05 else r.heading
        self._walk(r, spot, heading, dt)
        facing = abs(wrap_angle(math.atan2(to_ball[1], to_ball[0]) - r.heading))
        if dist < 0.24 and facing < 0.45 and r.kick_cooldown <= 0.0:
            direction = r.heading + self.rng.normal(0.0, 0.25)
            speed = float(self.rng.uniform(0.8, 4.0))
            self.ball.vel = speed * np.array([math.cos(direction), math.sin(direction)]) + 0.3 * r.vel
            r.kick_cooldown = float(self.rng.uniform(1.5, 3.0))
            return True
        return False

    def _observer(self, r: Robot, dt: float) -> None:
        rng = self.rng
        ball = self.ball.pos
        if r.timer <= 0.0:
            # chase: walk to the ball and kick it; watch: take up a position somewhere on the
            # field, facing and tracking the ball (often from far away); scan: stand and sweep
            # the head; roam: walk somewhere and look around.
            r.mode = ("chase", "watch", "scan", "roam")[int(rng.choice(4, p=[0.35, 0.35, 0.12, 0.18]))]
            r.timer = float(rng.uniform(2.5, 7.0))
            r.upper_first = bool(rng.random() < 0.7)
            r.target = np.array([rng.uniform(-4.2, 4.2), rng.uniform(-2.8, 2.8)])
            r.gaze = np.array([rng.uniform(-1.2, 1.2), rng.uniform(-0.2, 0.45)])
        to_ball = ball - r.pos
        if r.mode == "chase":
            goal = np.array([FIELD_LENGTH / 2, 0.0])
            if self._approach_and_kick(r, goal, dt):
                r.mode, r.timer = "watch", float(rng.uniform(1.0, 3.0))
                r.target = r.pos.copy()
        elif r.mode == "watch":
            to = r.target - r.pos
            near = float(np.linalg.norm(to)) < 0.3
            self._walk(r, r.target, math.atan2(to_ball[1], to_ball[0]) if near else math.atan2(to[1], to[0]), dt)
        elif r.mode == "roam":
            to = r.target - r.pos
            self._walk(r, r.target, math.atan2(to[1], to[0]), dt)
        else:
            self._walk(r, r.pos, r.heading, dt, speed=0.0)
        # Head: track the ball, sweep, or look at random points.
        if r.mode in ("chase", "watch"):
            yaw, pitch = self._head_angles_to(r, ball)
            vmax = (2.0, 1.5)
        elif r.mode == "scan":
            amp = 1.1
            yaw = amp * math.sin(self.time * 2 * math.pi / 4.0 + r.gaze[0])  # gaze[0] as a phase
            pitch = 0.15 + 0.18 * math.sin(self.time * 2 * math.pi / 2.7)
            vmax = (1.2, 0.8)
        else:
            if rng.random() < dt / 1.2:
                r.gaze = np.array([rng.uniform(-1.2, 1.2), rng.uniform(-0.2, 0.45)])
            yaw, pitch = r.gaze
            vmax = (2.0, 1.5)
        # Velocity- and acceleration-limited P control of both joints.
        target = (clamp(yaw, -HEAD_YAW_LIMIT, HEAD_YAW_LIMIT), clamp(pitch, *HEAD_PITCH_LIMITS))
        current = (r.head_yaw, r.head_pitch)
        for k in range(2):
            want = clamp(5.0 * (target[k] - current[k]), -vmax[k], vmax[k])
            r.head_vel[k] += clamp(want - r.head_vel[k], -15.0 * dt, 15.0 * dt)  # rad/s^2
        r.head_yaw = clamp(r.head_yaw + r.head_vel[0] * dt, -HEAD_YAW_LIMIT, HEAD_YAW_LIMIT)
        r.head_pitch = clamp(r.head_pitch + r.head_vel[1] * dt, *HEAD_PITCH_LIMITS)

    def _head_angles_to(self, r: Robot, point: np.ndarray) -> tuple[float, float]:
        """Head angles that centre a ground point in the upper camera, or in the lower one
        when it is close (how soon depends on the robot's tracking style)."""
        d = point - r.pos
        yaw = wrap_angle(math.atan2(d[1], d[0]) - r.heading)
        dist = float(np.linalg.norm(d))
        depression = math.atan2(NECK_HEIGHT + 0.05 - BALL_RADIUS, max(dist - 0.05, 0.05))
        if r.upper_first or dist > 0.9:
            pitch = depression - CAMERA_MOUNTS["upper"][1]
        else:
            pitch = depression - CAMERA_MOUNTS["lower"][1]
        return yaw, pitch

    def _separate(self) -> None:
        """Robots do not walk through each other."""
        for i, a in enumerate(self.robots):
            for b in self.robots[i + 1 :]:
                d = b.pos - a.pos
                n = float(np.linalg.norm(d))
                if 1e-6 < n < 0.35:
                    push = (0.35 - n) / 2 * d / n
                    a.pos = a.pos - push
                    b.pos = b.pos + push

    def _move_ball(self, dt: float) -> None:
        b = self.ball
        speed = float(np.linalg.norm(b.vel))
        if speed > 1e-4:
            b.vel = b.vel * max(0.0, speed - b.friction * dt) / speed
        b.pos = b.pos + b.vel * dt
        # Robots (their feet, or the whole body of a lying one) and goal posts deflect the ball.
        obstacles = [(r.pos, 0.11) for r in self.robots if r.fall < 0.5]
        for r in self.robots:
            if r.fall >= 0.5:
                a, e = r.pos, body_end(r)
                t = clamp(float((b.pos - a) @ (e - a)) / max(1e-9, float((e - a) @ (e - a))), 0.0, 1.0)
                obstacles.append((a + t * (e - a), 0.1))
        obstacles += [(p, GOAL_POST_RADIUS) for p in goal_posts()]
        for centre, radius in obstacles:
            d = b.pos - centre
            n = float(np.linalg.norm(d))
            reach = radius + BALL_RADIUS
            if 1e-6 < n < reach:
                normal = d / n
                b.pos = centre + normal * reach
                vn = float(b.vel @ normal)
                if vn < 0.0:
                    b.vel = b.vel - 1.5 * vn * normal
        # The ball stays on the carpet (the referee would put it back anyway).
        for axis, half in enumerate(CARPET_HALF):
            lim = half - BALL_RADIUS
            if abs(b.pos[axis]) > lim:
                b.pos[axis] = math.copysign(lim, b.pos[axis])
                b.vel[axis] *= -0.3
        # Inside a goal the net stops it.
        if abs(b.pos[0]) > FIELD_LENGTH / 2 + GOAL_DEPTH - 0.1 and abs(b.pos[1]) < GOAL_INNER_WIDTH / 2:
            b.vel *= 0.2
        # Rolling without slipping: angular velocity z x v / R.
        v3 = np.array([b.vel[0], b.vel[1], 0.0])
        omega = np.cross([0.0, 0.0, 1.0], v3) / BALL_RADIUS
        b.orient = rodrigues(omega * dt) @ b.orient
