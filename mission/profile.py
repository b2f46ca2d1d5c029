"""A scripted leader profile: the mission's segment list as velocity and acceleration over time.

Pure and closed-form: ``LeaderProfile.at(t)`` gives the commanded horizontal
velocity (north, east) m/s and acceleration m/s² at ``t`` seconds into the
formation phase, and the label of the segment flying then. The GCS drives a
scripted leader with it; the loader uses it to check a profile.

Each segment's (forward, right) components are in the course frame at the
segment's start (the direction of travel; when stopped, the last course,
initially the mission's heading). A turn rotates the velocity at a rate
positive to the right (clockwise seen from above); a turn given by radius
has the rate speed / radius. With ``ramp`` the turn rate rises linearly from
zero over ``ramp`` seconds at the start and falls back to zero over the last
``ramp`` seconds, so the turn angle is rate x (duration - ramp).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mission.model import Leader, Segment

_MOVING = 0.1  # m/s: below this the course is not taken from the velocity
_PATH_STEP = 0.005  # s, resolution of the integrated path


class ProfileError(ValueError):
    """A profile that cannot be flown; ``segment`` is the index of the segment at fault."""

    def __init__(self, segment: int, problem: str) -> None:
        super().__init__(f"segment {segment}: {problem}")
        self.segment = segment
        self.problem = problem


def _rot(psi: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class _Piece:
    segment: Segment
    start: float  # s
    v0: np.ndarray  # (2,) north, east at the start
    course: float  # rad, course frame of the segment
    rate: float  # rad/s (turns)


@dataclass(frozen=True)
class LeaderCommand:
    """What the profile asks of the leader at one instant (NED horizontal, SI)."""

    vel: np.ndarray  # (2,)
    acc: np.ndarray  # (2,)
    label: str
    index: int  # segment index; len(segments) once the profile is over


class LeaderProfile:
    """A scripted leader profile (mission.model.Leader), evaluated in closed form."""

    def __init__(self, leader: Leader) -> None:
        """Raises ProfileError for a radius turn of a stopped leader."""
        self.pieces: list[_Piece] = []
        t = 0.0
        v = np.zeros(2)
        course = leader.heading
        for seg in leader.segments:
            speed = float(np.linalg.norm(v))
            if speed > _MOVING:
                course = math.atan2(v[1], v[0])
            if seg.kind == "constant" and seg.velocity is not None:
                v = _rot(course) @ np.array(seg.velocity, dtype=float)
            elif seg.kind == "hold":
                v = np.zeros(2)
            rate = 0.0
            if seg.kind == "turn":
                if seg.rate is not None:
                    rate = seg.rate
                else:
                    if float(np.linalg.norm(v)) < _MOVING:
                        raise ProfileError(len(self.pieces), "a radius turn needs a moving leader")
                    sign = 1.0 if seg.direction == "right" else -1.0
                    rate = sign * float(np.linalg.norm(v)) / seg.radius
            piece = _Piece(seg, t, v.copy(), course, rate)
            self.pieces.append(piece)
            v = self._velocity(piece, seg.duration)
            if seg.kind == "turn":
                course += self._angle(piece, seg.duration)
            t += seg.duration
        self.duration = t
        self.final_velocity = v
        # the path: velocity integrated (trapezoid) on a fine grid, interpolated in path()
        self._grid = np.arange(0.0, t + _PATH_STEP, _PATH_STEP)
        vel = np.array([self.at(x).vel for x in self._grid])
        self._path = np.zeros((len(self._grid), 2))
        self._path[1:] = np.cumsum(0.5 * (vel[1:] + vel[:-1]) * _PATH_STEP, axis=0)

    @staticmethod
    def _rate(piece: _Piece, tau: float) -> float:
        """Turn rate ``tau`` s into a turn, rad/s (ramped at both ends)."""
        ramp, end = piece.segment.ramp, piece.segment.duration
        if ramp <= 0.0:
            return piece.rate
        return piece.rate * min(1.0, tau / ramp, (end - tau) / ramp)

    @staticmethod
    def _angle(piece: _Piece, tau: float) -> float:
        """Angle turned ``tau`` s into a turn, rad: the integral of ``_rate``."""
        w, ramp, end = piece.rate, piece.segment.ramp, piece.segment.duration
        if ramp <= 0.0:
            return w * tau
        if tau <= ramp:
            return w * tau * tau / (2.0 * ramp)
        if tau <= end - ramp:
            return w * (tau - 0.5 * ramp)
        left = end - tau
        return w * (end - ramp) - w * left * left / (2.0 * ramp)

    @classmethod
    def _velocity(cls, piece: _Piece, tau: float) -> np.ndarray:
        seg = piece.segment
        if seg.kind == "accelerate":
            return piece.v0 + _rot(piece.course) @ np.array(seg.accel, dtype=float) * tau
        if seg.kind == "turn":
            return _rot(cls._angle(piece, tau)) @ piece.v0
        return piece.v0.copy()

    @classmethod
    def _acceleration(cls, piece: _Piece, tau: float, v: np.ndarray) -> np.ndarray:
        seg = piece.segment
        if seg.kind == "accelerate":
            return _rot(piece.course) @ np.array(seg.accel, dtype=float)
        if seg.kind == "turn":
            return cls._rate(piece, tau) * np.array([-v[1], v[0]])
        return np.zeros(2)

    def at(self, t: float) -> LeaderCommand:
        """The command ``t`` s into the profile (before 0: its start; after its end: stop)."""
        if t >= self.duration or not self.pieces:
            return LeaderCommand(np.zeros(2), np.zeros(2), "end", len(self.pieces))
        t = max(t, 0.0)
        index = len(self.pieces) - 1
        for i, piece in enumerate(self.pieces):
            if t < piece.start + piece.segment.duration:
                index = i
                break
        piece = self.pieces[index]
        tau = t - piece.start
        v = self._velocity(piece, tau)
        label = piece.segment.label or piece.segment.kind
        return LeaderCommand(v, self._acceleration(piece, tau, v), label, index)

    def course_rate(self, t: float) -> float:
        """The commanded course rate at ``t``, rad/s, positive right (0 below 0.1 m/s)."""
        return _course_rate(self.at(t))

    def smoothed_course_rate(self, t: float, half: float) -> tuple[float, float]:
        """The course rate averaged over [t - half, t + half] (rad/s) and the derivative of
        that average (rad/s²). The centred average leaves a rate that changes linearly (a
        ramped turn) as it is, and spreads a step (a turn entered at once) into a ramp
        across it."""
        if half <= 0.0:
            return self.course_rate(t), 0.0
        first, last = self.at(t - half), self.at(t + half)
        accel = (_course_rate(last) - _course_rate(first)) / (2.0 * half)
        before, after = first.vel, last.vel
        if min(np.hypot(*before), np.hypot(*after)) > _MOVING:
            # moving at both ends: the average rate is the course change over the window
            turned = math.atan2(before[0] * after[1] - before[1] * after[0], before @ after)
            return turned / (2.0 * half), accel
        xs = np.linspace(t - half, t + half, 41)
        rates = np.array([self.course_rate(x) for x in xs])
        return float(np.sum(0.5 * (rates[1:] + rates[:-1])) / (len(xs) - 1)), accel

    def path(self, t: float) -> np.ndarray:
        """Displacement (north, east) m from the start of the profile at ``t`` s."""
        t = min(max(t, 0.0), float(self._grid[-1]))
        return np.array([np.interp(t, self._grid, self._path[:, k]) for k in (0, 1)])

    def max_speed(self) -> tuple[float, int]:
        """Highest commanded speed, m/s, and the segment reaching it (peaks are at segment ends)."""
        best, where = 0.0, 0
        for i, piece in enumerate(self.pieces):
            for v in (piece.v0, self._velocity(piece, piece.segment.duration)):
                speed = float(np.linalg.norm(v))
                if speed > best + 1e-12:
                    best, where = speed, i
        return best, where

    def labels(self) -> list[tuple[float, float, str]]:
        """(start, end, label) of every segment, s."""
        return [
            (p.start, p.start + p.segment.duration, p.segment.label or p.segment.kind)
            for p in self.pieces
        ]


def _course_rate(c: LeaderCommand) -> float:
    """The course rate of a commanded motion, rad/s, positive right (0 below 0.1 m/s)."""
    v2 = float(c.vel @ c.vel)
    return float(c.vel[0] * c.acc[1] - c.vel[1] * c.acc[0]) / v2 if v2 > 0.01 else 0.0


#: Time step of the feasibility walk (slot_demands), s.
DEMAND_STEP = 0.05
#: A course rate changing faster than this between two instants of the walk is a step
#: (a turn entered at once), rad/s²: the law ramps a step at its max_accel.
_RATE_STEP = 1.5


def slot_demands(
    profile: LeaderProfile, slots: np.ndarray, step: float = DEMAND_STEP
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What flying each slot of the formation on this profile asks of its follower.

    ``slots`` (M, 2+) are (forward, right) m in the leader's course frame. The slot
    moves at v_L + ψ̇ R J s and accelerates at a_L + ψ̈ R J s − ψ̇² R s (the law's
    feedforward, gcs/formation.py). Returns the times (T,) s, on a ``step`` grid plus
    every segment's last instant, and the horizontal speed (T, M) m/s and
    acceleration (T, M) m/s² each slot needs then. A course rate stepped at once (a
    turn with ramp 0) steps the slot's velocity: that step is not counted as
    acceleration.
    """
    ends = [p.start + p.segment.duration - 1e-6 for p in profile.pieces]
    t = np.unique(np.concatenate([np.arange(0.0, profile.duration, step), ends]))
    cmds = [profile.at(x) for x in t]
    vel = np.array([c.vel for c in cmds]).reshape(-1, 2)
    acc = np.array([c.acc for c in cmds]).reshape(-1, 2)
    rate = np.array([_course_rate(c) for c in cmds])
    moving = np.hypot(vel[:, 0], vel[:, 1]) > _MOVING
    heading = profile.pieces[0].course if profile.pieces else 0.0
    course = np.where(moving, np.arctan2(vel[:, 1], vel[:, 0]), np.nan)
    # stopped: the course of the last instant it moved (at first, the heading)
    last = np.maximum.accumulate(np.where(moving, np.arange(len(t)), -1))
    course = np.where(last >= 0, course[np.maximum(last, 0)], heading)
    rate_acc = np.gradient(rate, t) if len(t) > 1 else np.zeros(len(t))
    jumps = np.abs(np.diff(rate)) > _RATE_STEP * np.diff(t)
    rate_acc[np.concatenate([jumps, [False]]) | np.concatenate([[False], jumps])] = 0.0
    s = np.asarray(slots, dtype=float)[:, :2]
    c, si = np.cos(course)[:, None], np.sin(course)[:, None]
    # R s and R J s (J s = (-right, forward)), (T, M) per component
    rs_n, rs_e = c * s[:, 0] - si * s[:, 1], si * s[:, 0] + c * s[:, 1]
    rjs_n, rjs_e = -c * s[:, 1] - si * s[:, 0], -si * s[:, 1] + c * s[:, 0]
    w, dw = rate[:, None], rate_acc[:, None]
    speed = np.hypot(vel[:, :1] + w * rjs_n, vel[:, 1:] + w * rjs_e)
    accel = np.hypot(acc[:, :1] + dw * rjs_n - w * w * rs_n, acc[:, 1:] + dw * rjs_e - w * w * rs_e)
    return t, speed, accel
