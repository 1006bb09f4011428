"""Carrier trajectories: how the vehicle, belt, rail, tray or turntable moves (the paper's Section
5.1 and appendix "Real-World Task Suite").

A carrier is a platform with four prescribed joints (x, y, z, yaw) and, for turntables, a spinning
disc. A ``Trajectory`` gives the platform's pose and velocity at any time; the simulator writes
them into the carrier's joints at every physics step, so the target on top is carried by contact
and friction, never welded or teleported.

Also here: the DOMINO-style target-motion generator (levels 1-3, dynamic coefficient c).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class CarrierState:
    """Pose and velocity of a carrier at one instant."""

    pos: np.ndarray  # (3,) m, platform origin
    yaw: float  # rad
    vel: np.ndarray  # (3,) m/s
    yaw_rate: float  # rad/s
    spin: float = 0.0  # turntable disc angle, rad
    spin_rate: float = 0.0  # rad/s


class Trajectory:
    """Base class: ``state(t)`` for t >= 0 seconds."""

    def state(self, t: float) -> CarrierState:  # pragma: no cover - abstract
        raise NotImplementedError

    def positions(self, times: np.ndarray) -> np.ndarray:
        """(N, 3) platform positions, for plots."""
        return np.stack([self.state(float(t)).pos for t in times])


@dataclass(frozen=True)
class Static(Trajectory):
    """A carrier that does not move (a turntable's base, for example)."""

    pos: tuple[float, float, float]
    yaw: float = 0.0
    spin_rate: float = 0.0  # a turntable disc may still spin
    spin0: float = 0.0

    def state(self, t: float) -> CarrierState:
        return CarrierState(
            np.asarray(self.pos, float),
            self.yaw,
            np.zeros(3),
            0.0,
            self.spin0 + self.spin_rate * t,
            self.spin_rate,
        )


@dataclass(frozen=True)
class Linear(Trajectory):
    """Straight-line motion ``p(t) = p0 + u (v0 t + a t^2 / 2)`` along the unit vector u.

    ``acceleration`` > 0 models a ball rolling down an inclined rail; the speed is capped at
    ``max_speed``. The platform's yaw is the heading (fixed). ``spin_rate`` spins a mounted disc
    (a turntable riding on a conveyor).
    """

    start: tuple[float, float, float]
    direction: tuple[float, float, float]
    speed: float
    acceleration: float = 0.0
    max_speed: float = math.inf
    yaw: float | None = None  # default: the heading of ``direction``
    spin_rate: float = 0.0
    spin0: float = 0.0

    def _s(self, t: float) -> tuple[float, float]:
        """Distance travelled and speed at t."""
        v0, a = self.speed, self.acceleration
        if a == 0.0 or self.max_speed == math.inf:
            return v0 * t + 0.5 * a * t * t, v0 + a * t
        t_cap = max((self.max_speed - v0) / a, 0.0)
        if t <= t_cap:
            return v0 * t + 0.5 * a * t * t, v0 + a * t
        s_cap = v0 * t_cap + 0.5 * a * t_cap * t_cap
        return s_cap + self.max_speed * (t - t_cap), self.max_speed

    def state(self, t: float) -> CarrierState:
        u = np.asarray(self.direction, float)
        u = u / np.linalg.norm(u)
        s, v = self._s(t)
        yaw = math.atan2(u[1], u[0]) if self.yaw is None else self.yaw
        return CarrierState(
            np.asarray(self.start, float) + s * u,
            yaw,
            v * u,
            0.0,
            self.spin0 + self.spin_rate * t,
            self.spin_rate,
        )


@dataclass(frozen=True)
class Polynomial(Trajectory):
    """Planar motion along polynomials x(t), y(t) (coefficients, highest power first).

    The platform's yaw follows the direction of travel (a vehicle) unless ``yaw`` is fixed.
    """

    cx: tuple[float, ...]
    cy: tuple[float, ...]
    z: float
    yaw: float | None = None
    t0: float = 0.0  # time offset: the polynomial is evaluated at t + t0

    @cached_property
    def _coeffs(self) -> tuple[np.ndarray, ...]:
        cx, cy = np.asarray(self.cx, float), np.asarray(self.cy, float)
        dx, dy = np.polyder(cx), np.polyder(cy)
        return cx, cy, dx, dy, np.polyder(dx), np.polyder(dy)

    def state(self, t: float) -> CarrierState:
        tt = t + self.t0
        cx, cy, dx, dy, ddx, ddy = self._coeffs
        vx, vy = float(np.polyval(dx, tt)), float(np.polyval(dy, tt))
        if self.yaw is not None:
            yaw, rate = self.yaw, 0.0
        else:
            ax, ay = float(np.polyval(ddx, tt)), float(np.polyval(ddy, tt))
            sp2 = vx * vx + vy * vy
            yaw = math.atan2(vy, vx) if sp2 > 1e-12 else 0.0
            rate = (vx * ay - vy * ax) / sp2 if sp2 > 1e-12 else 0.0
        return CarrierState(
            np.array([np.polyval(cx, tt), np.polyval(cy, tt), self.z]),
            yaw,
            np.array([vx, vy, 0.0]),
            rate,
        )


@dataclass(frozen=True)
class Arc(Trajectory):
    """Motion at constant speed along a circular arc (a curved path), yaw along the tangent."""

    centre: tuple[float, float]
    radius: float
    angle0: float
    speed: float  # m/s; the sign gives the direction of travel
    z: float

    def state(self, t: float) -> CarrierState:
        w = self.speed / self.radius
        a = self.angle0 + w * t
        c = np.asarray(self.centre, float)
        pos = np.array([c[0] + self.radius * math.cos(a), c[1] + self.radius * math.sin(a), self.z])
        vel = np.array([-self.radius * w * math.sin(a), self.radius * w * math.cos(a), 0.0])
        yaw = math.atan2(vel[1], vel[0])
        return CarrierState(pos, yaw, vel, w)


@dataclass(frozen=True)
class Piecewise(Trajectory):
    """Segments one after another; each segment's local time starts at 0 at its start."""

    segments: tuple[Trajectory, ...]
    durations: tuple[float, ...]  # the last one may be inf

    def state(self, t: float) -> CarrierState:
        start = 0.0
        for seg, dur in zip(self.segments, self.durations, strict=True):
            if t < start + dur or seg is self.segments[-1]:
                return seg.state(t - start)
            start += dur
        raise AssertionError("unreachable")


@dataclass
class Workspace:
    """The region where targets move and the arm can reach them (metres, robot base frame)."""

    x: tuple[float, float] = (0.30, 0.75)
    y: tuple[float, float] = (-0.38, 0.38)

    def contains(self, p: np.ndarray, margin: float = 0.0) -> bool:
        return (
            self.x[0] - margin <= p[0] <= self.x[1] + margin
            and self.y[0] - margin <= p[1] <= self.y[1] + margin
        )


# --------------------------------------------------------------------------------------------
# DOMINO-style target motion (the paper's appendix "DOMINO Benchmark and Task Definitions")
# --------------------------------------------------------------------------------------------


def domino_speed(rng: np.random.Generator, c: float = 0.1) -> float:
    """|v| ~ |N(0.8 c, c / 3)| clipped to [0.01, c]."""
    return float(np.clip(abs(rng.normal(0.8 * c, c / 3.0)), 0.01, c))


def _domino_level1(rng, start, z, c, duration):
    speed = domino_speed(rng, c)
    ang = rng.uniform(0, 2 * math.pi)
    v = speed * np.array([math.cos(ang), math.sin(ang)])
    cx = (float(v[0]), float(start[0]))
    cy = (float(v[1]), float(start[1]))
    return Polynomial(cx, cy, z, yaw=None)


def _domino_level2(rng, start, z, c, duration):
    """A polynomial through 3-5 jittered control points, degree <= 5.

    The jitter is +-0.1 m for a segment of 10 s or longer and shrinks in proportion for shorter
    ones (a deliberate deviation: +-0.1 m over a 1 s segment would mean speeds far above c).
    """
    n = int(rng.integers(3, 6))
    speed = domino_speed(rng, c)
    ang = rng.uniform(0, 2 * math.pi)
    length = speed * duration
    base = np.asarray(start[:2], float)
    d = np.array([math.cos(ang), math.sin(ang)])
    s = np.linspace(0.0, 1.0, n)
    pts = base[None] + (s[:, None] * length) * d[None]
    jitter = 0.1 * min(1.0, duration / 10.0)
    pts[1:] += rng.uniform(-jitter, jitter, size=(n - 1, 2))  # the start point stays put
    times = s * duration
    deg = min(n - 1, 5)
    cx = np.polyfit(times, pts[:, 0], deg)
    cy = np.polyfit(times, pts[:, 1], deg)
    return Polynomial(tuple(cx), tuple(cy), z, yaw=None)


def domino_trajectory(
    level: int,
    rng: np.random.Generator,
    *,
    start=(0.5, 0.0),
    z: float = 0.0,
    c: float = 0.1,
    duration: float = 30.0,
) -> Trajectory:
    """A DOMINO-style target trajectory.

    Level 1: constant velocity in a random direction. Level 2: a polynomial through 3-5 jittered
    control points. Level 3: two or three segments with a Dirichlet time split, each level 1
    (20 %) or level 2 (80 %), joined continuously in position.
    """
    if level not in (1, 2, 3):
        raise ValueError(f"DOMINO level must be 1, 2 or 3, got {level!r}")
    if level == 1:
        return _domino_level1(rng, start, z, c, duration)
    if level == 2:
        return _domino_level2(rng, start, z, c, duration)
    k = int(rng.integers(2, 4))
    durations = rng.dirichlet(np.ones(k)) * duration
    segments, p = [], np.asarray(start[:2], float)
    for dur in durations:
        make = _domino_level1 if rng.random() < 0.2 else _domino_level2
        seg = make(rng, (p[0], p[1]), z, c, float(dur))
        segments.append(seg)
        p = seg.state(float(dur)).pos[:2]
    durs = tuple(float(x) for x in durations[:-1]) + (math.inf,)
    return Piecewise(tuple(segments), durs)
