"""Trapezoidal motion profiles for the simulated motion controllers (gantry PLC, SCARA).

A :class:`MotionPlan` moves ``n`` axes with piecewise-constant acceleration: accelerate at
``a_max``, cruise at most at ``v_max``, decelerate at ``a_max`` and stand still at the end.
:func:`plan_move` synchronizes the axes so that they all start and arrive together (the slowest
axis sets the duration, the others run slower trapezoids of the same length), as a gantry or
SCARA controller does for a point-to-point move. :func:`plan_stop` brakes every axis from its
current velocity at its own ``a_max``.

Units: positions in the axis unit (mm or degrees), velocities in unit/s, accelerations in
unit/s^2, times in *simulated* seconds. :class:`SimClock` maps wall time to simulated time with
a time-scale factor ``F``: motion runs ``F`` times faster than real time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class AxisLimits:
    """Speed and acceleration limits of one axis (unit/s, unit/s^2; unit = mm or degrees)."""

    v_max: float
    a_max: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.v_max) and self.v_max > 0):
            raise ValueError(f"v_max must be a positive finite number, got {self.v_max!r}")
        if not (math.isfinite(self.a_max) and self.a_max > 0):
            raise ValueError(f"a_max must be a positive finite number, got {self.a_max!r}")


def _checked_scale(time_scale: float) -> float:
    if not (math.isfinite(time_scale) and time_scale > 0):
        raise ValueError(f"time_scale must be a positive finite number, got {time_scale!r}")
    return float(time_scale)


class SimClock:
    """Simulated time: ``time_scale`` simulated seconds pass per wall-clock second.

    ``now()`` starts at 0 when the clock is created. ``wall`` is the wall clock (seconds,
    monotonic); tests may pass their own.
    """

    def __init__(
        self, time_scale: float = 1.0, *, wall: Callable[[], float] = time.monotonic
    ) -> None:
        self.time_scale = _checked_scale(time_scale)
        self._wall = wall
        self._origin = wall()

    def now(self) -> float:
        """Simulated seconds since the clock was created."""
        return self.sim_from_wall(self._wall())

    def set_time_scale(self, time_scale: float, wall_s: float | None = None) -> None:
        """Run ``time_scale`` simulated seconds per wall second from wall instant ``wall_s``
        (None: now) on. Simulated time is continuous there (only its rate changes), so motion
        planned in simulated time continues without a jump."""
        scale = _checked_scale(time_scale)
        at = self._wall() if wall_s is None else wall_s
        # (w - origin) * scale must still show the simulated time of instant ``at``.
        self._origin = at - self.sim_from_wall(at) / scale
        self.time_scale = scale

    def sim_from_wall(self, wall_s: float) -> float:
        """The simulated time at wall-clock instant ``wall_s``."""
        return (wall_s - self._origin) * self.time_scale


@dataclass(frozen=True)
class MotionPlan:
    """Motion of ``n`` axes from simulated time ``t0``: ``k`` segments of constant acceleration.

    ``starts[i, j]`` is the start of segment ``j`` of axis ``i`` (seconds after ``t0``, non
    decreasing); ``pos``, ``vel`` and ``acc`` hold position, velocity and acceleration at the
    start of each segment. After ``ends[i]`` axis ``i`` stands still at ``final[i]``.
    """

    t0: float
    starts: FloatArray
    pos: FloatArray
    vel: FloatArray
    acc: FloatArray
    ends: FloatArray
    final: FloatArray

    @property
    def duration(self) -> float:
        """Seconds (simulated) from ``t0`` until every axis stands still."""
        return float(self.ends.max(initial=0.0))

    @property
    def t_end(self) -> float:
        return float((self.t0 + self.ends).max(initial=self.t0))

    def done(self, t: float) -> bool:
        return t >= self.t_end

    def state(self, t: float | ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Positions and velocities at simulated time(s) ``t``.

        A scalar ``t`` gives two arrays of shape ``(n,)``; an array of ``m`` times gives
        ``(n, m)``.
        """
        tt = np.asarray(t, dtype=float)
        rel = np.clip(np.atleast_1d(tt) - self.t0, 0.0, None)  # (m,)
        # Last segment started at each time, per axis: (n, m).
        seg = (self.starts[:, None, :] <= rel[None, :, None]).sum(axis=-1) - 1
        seg = np.clip(seg, 0, self.starts.shape[1] - 1)
        axis = np.arange(self.starts.shape[0])[:, None]
        dt = rel[None, :] - self.starts[axis, seg]
        a0 = self.acc[axis, seg]
        v = self.vel[axis, seg] + a0 * dt
        p = self.pos[axis, seg] + self.vel[axis, seg] * dt + 0.5 * a0 * dt * dt
        # Compared in absolute time so that state() agrees with done() to the last bit.
        finished = np.atleast_1d(tt)[None, :] >= (self.t0 + self.ends)[:, None]
        p = np.where(finished, self.final[:, None], p)
        v = np.where(finished, 0.0, v)
        if tt.ndim == 0:
            return p[:, 0], v[:, 0]
        return p, v

    @staticmethod
    def hold(position: ArrayLike, t0: float = 0.0) -> MotionPlan:
        """All axes standing still at ``position``."""
        p = np.asarray(position, dtype=float).copy()
        n = p.shape[0]
        zeros = np.zeros((n, 1))
        return MotionPlan(
            t0=t0,
            starts=zeros,
            pos=p[:, None].copy(),
            vel=zeros,
            acc=zeros,
            ends=np.zeros(n),
            final=p,
        )


def _limits_arrays(limits: Sequence[AxisLimits]) -> tuple[FloatArray, FloatArray]:
    v = np.array([lim.v_max for lim in limits], dtype=float)
    a = np.array([lim.a_max for lim in limits], dtype=float)
    return v, a


def min_move_time(distance: ArrayLike, v_max: ArrayLike, a_max: ArrayLike) -> FloatArray:
    """Shortest rest-to-rest time for each distance (triangular or trapezoidal profile)."""
    d = np.abs(np.asarray(distance, dtype=float))
    v = np.asarray(v_max, dtype=float)
    a = np.asarray(a_max, dtype=float)
    triangular = d <= v * v / a
    return np.where(triangular, 2.0 * np.sqrt(d / a), d / v + v / a)


def plan_move(
    start: ArrayLike,
    target: ArrayLike,
    limits: Sequence[AxisLimits],
    t0: float,
    *,
    speed_scale: float = 1.0,
) -> MotionPlan:
    """A synchronized rest-to-rest move of every axis from ``start`` to ``target``.

    Each axis uses its own acceleration limit and a cruise speed at most ``speed_scale *
    v_max``; the slowest axis sets the common duration ``T`` and every other axis runs the
    trapezoid of duration ``T`` with the same acceleration: its cruise speed ``v`` solves
    ``T = d/v + v/a``, i.e. ``v = (a T - sqrt(a^2 T^2 - 4 a d)) / 2``.
    """
    p0 = np.asarray(start, dtype=float)
    p1 = np.asarray(target, dtype=float)
    if p0.shape != p1.shape or p0.shape != (len(limits),):
        raise ValueError(
            f"start {p0.shape}, target {p1.shape} and limits ({len(limits)}) disagree in size"
        )
    if not (0.0 < speed_scale <= 1.0):
        raise ValueError(f"speed_scale must be in (0, 1], got {speed_scale!r}")
    v_lim, a = _limits_arrays(limits)
    v_lim = v_lim * speed_scale
    delta = p1 - p0
    d = np.abs(delta)
    sign = np.sign(delta)
    T = float(min_move_time(d, v_lim, a).max(initial=0.0))
    disc = np.clip(a * a * T * T - 4.0 * a * d, 0.0, None)
    v = np.where(d > 0, 0.5 * (a * T - np.sqrt(disc)), 0.0)
    v = np.minimum(v, v_lim)
    t_acc = np.where(d > 0, v / a, 0.0)
    t_end = np.where(d > 0, T, 0.0)
    t_cruise_end = t_end - t_acc
    starts = np.stack([np.zeros_like(d), t_acc, t_cruise_end], axis=1)
    acc = np.stack([sign * a, np.zeros_like(d), -sign * a], axis=1)
    acc = np.where(d[:, None] > 0, acc, 0.0)
    vel = np.stack([np.zeros_like(d), sign * v, sign * v], axis=1)
    pos_acc_end = p0 + sign * 0.5 * a * t_acc * t_acc
    pos = np.stack([p0, pos_acc_end, pos_acc_end + sign * v * (t_cruise_end - t_acc)], axis=1)
    return MotionPlan(t0=t0, starts=starts, pos=pos, vel=vel, acc=acc, ends=t_end, final=p1.copy())


def plan_stop(
    position: ArrayLike, velocity: ArrayLike, limits: Sequence[AxisLimits], t0: float
) -> MotionPlan:
    """Brake every axis from ``velocity`` to standstill at its own ``a_max`` (from ``t0``)."""
    p = np.asarray(position, dtype=float)
    v = np.asarray(velocity, dtype=float)
    _, a = _limits_arrays(limits)
    t_stop = np.abs(v) / a
    final = p + 0.5 * v * t_stop
    n = p.shape[0]
    return MotionPlan(
        t0=t0,
        starts=np.zeros((n, 1)),
        pos=p[:, None].copy(),
        vel=v[:, None].copy(),
        acc=(-np.sign(v) * a)[:, None],
        ends=t_stop,
        final=final,
    )
