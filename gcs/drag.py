"""A vehicle's linear drag, estimated from how far it leans to fly at a speed.

A multicopter holds a velocity against its drag by tilting: the horizontal
part of its thrust, per unit mass, is g tan(tilt) in the direction of the
tilt. With the measured acceleration taken out, what is left is drag::

    f_h − dv_h/dt = k (v_h − w) = k v_h + b

f_h is the horizontal specific force from the attitude (body z axis, thrust
balancing gravity), v_h the horizontal velocity (NED), k the linear drag
coefficient (1/s) and b = −k w absorbs a steady wind. Each sample averages
f_h and v_h over a short window and takes dv_h/dt as the velocity's change
across it (EKF velocities and attitudes are noisy sample by sample).
``DragEstimate`` fits (k, b_north, b_east) by least squares over the samples
with exponential forgetting, regularised by a prior (k near K_PRIOR, b near
0): flying one way only, it cannot tell drag from wind, and the prior keeps
the wind small until the course changes.

PX4 takes a setpoint's acceleration as pure feedforward to its velocity
controller, whose slow integrator is otherwise left to find the drag (on the
SIH airframe, 1 m/s² per m/s, a velocity step creeps for seconds); the GCS
adds k × commanded velocity to the acceleration it sends such a vehicle
(``feedforward``, applied by gcs/manager.py). Pure: numbers in, numbers out.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

G = 9.80665
#: Estimates are kept within [0, K_MAX], 1/s.
K_MAX = 2.0
#: The prior: k (1/s) and its standard deviation, the wind term's (m/s²).
K_PRIOR, K_SIGMA, B_SIGMA = 0.0, 1.0, 0.3
#: Forgetting time constant, s.
FORGET = 20.0
#: Standard deviation of one sample's residual, m/s².
NOISE = 0.3
#: Length of the window a sample averages over, s.
WINDOW = 0.5
#: Windows with a larger tilt are skipped (not the regime of the model), rad.
MAX_TILT = math.radians(35.0)


def feedforward(acc: np.ndarray, vel: np.ndarray, k: np.ndarray | float) -> np.ndarray:
    """The acceleration setpoint (..., 3), NED m/s², for an autopilot that takes it as
    pure feedforward: ``acc`` plus what holds the horizontal velocity ``vel`` (..., 3)
    against the linear drag ``k`` (1/s, per row) of the airframe."""
    out = np.array(acc, dtype=float)
    out[..., :2] += np.asarray(k, dtype=float)[..., None] * vel[..., :2]
    return out


def specific_force(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Horizontal thrust acceleration (north, east), m/s², of a vehicle whose thrust carries
    its weight, from its attitude (ZYX Euler angles, rad)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    zx = cr * sp * cy + sr * sy  # body z axis (down through the rotors) in NED
    zy = cr * sp * sy - sr * cy
    zz = cr * cp
    return np.array([-G * zx / zz, -G * zy / zz])


class DragEstimate:
    """Drag from attitude and velocity samples, on the vehicle's own clock (module docstring)."""

    def __init__(self) -> None:
        self._att: deque[tuple[float, np.ndarray]] = deque()
        self._vel: deque[tuple[float, np.ndarray]] = deque()
        self._prior_info = np.diag([1 / K_SIGMA**2, 1 / B_SIGMA**2, 1 / B_SIGMA**2])
        self._prior_mean = np.array([K_PRIOR, 0.0, 0.0])
        self._info = np.zeros((3, 3))  # Σ hᵀh / σ², forgotten exponentially
        self._moment = np.zeros(3)  # Σ hᵀy / σ²
        self._t: float | None = None
        self.samples = 0
        self.k = K_PRIOR

    def attitude(self, t: float, roll: float, pitch: float, yaw: float) -> None:
        """An ATTITUDE at vehicle time ``t`` s (angles in rad)."""
        if math.acos(min(1.0, abs(math.cos(roll) * math.cos(pitch)))) > MAX_TILT:
            self._att.clear()
            return
        self._att.append((t, specific_force(roll, pitch, yaw)))
        while self._att and self._att[0][0] < t - 2.0 * WINDOW:
            self._att.popleft()

    def velocity(self, t: float, vel: np.ndarray, flying: bool = True) -> None:
        """A horizontal velocity (m/s, NED) at vehicle time ``t`` s; ``flying`` False (on the
        ground, landing) breaks the windows."""
        if not flying:
            self._vel.clear()
            return
        self._vel.append((t, np.asarray(vel[:2], dtype=float)))
        while self._vel and self._vel[0][0] < t - WINDOW:
            self._vel.popleft()
        t0, v0 = self._vel[0]
        span = t - t0
        if span < 0.8 * WINDOW:
            return
        forces = [f for ta, f in self._att if t0 <= ta <= t]
        if len(forces) < 2:
            return
        v_mean = np.mean([v for _, v in self._vel], axis=0)
        y = np.mean(forces, axis=0) - (self._vel[-1][1] - v0) / span
        self._learn(t, v_mean, y)
        self._vel.clear()  # windows do not overlap: samples stay independent
        self._vel.append((t, np.asarray(vel[:2], dtype=float)))

    def _learn(self, t: float, v: np.ndarray, y: np.ndarray) -> None:
        if self._t is not None:
            lam = math.exp(-max(t - self._t, 0.0) / FORGET)
            self._info *= lam
            self._moment *= lam
        self._t = t
        for axis in (0, 1):
            h = np.array([v[axis], float(axis == 0), float(axis == 1)])
            self._info += np.outer(h, h) / NOISE**2
            self._moment += h * y[axis] / NOISE**2
        info = self._info + self._prior_info
        theta = np.linalg.solve(info, self._moment + self._prior_info @ self._prior_mean)
        self.k = min(max(float(theta[0]), 0.0), K_MAX)
        self.samples += 1
