"""The paper's quadrotor model (§2), integrated for N vehicles at once.

World frame NED (x north, y east, z down; the ground plane is z = 0), body
frame FRD. State per vehicle, a row of the (N, 17) array ``state``:

=========  ======  ==========================================================
columns    name    meaning
=========  ======  ==========================================================
0:3        pos     position, world NED, m
3:6        vel     velocity, world NED, m/s
6:10       quat    attitude quaternion (w, x, y, z), body FRD -> world NED
10:13      rates   body angular rates (p, q, r), rad/s, FRD
13:17      omega   rotor speeds, rad/s
=========  ======  ==========================================================

Equations:

* power system, eq. (1): ``T_m dω/dt = C_R σ + ω_b − ω`` with the steady
  speed ``C_R σ + ω_b`` saturated to [0, C_R + ω_b] (a rotor neither reverses
  nor over-speeds); throttle σ in [0, 1];
* control allocation, eqs. (2) '+' and (3) 'x': ``[f, τx, τy, τz] = A ω²``;
* rigid body, eq. (4), written in the world frame (the drag term is isotropic,
  so ``R (K_drag ᵇv) = K_drag ᵉv``): ``dv/dt = g e3 − (f/m) R e3 − K_drag (v − w)``,
  the drag on the velocity through the air (``w`` the wind at the vehicle, world NED
  m/s; vehicle_sim/environment.py), with ``K_drag`` per vehicle (the paper's
  0.0013 /s by default; an airframe of a real stack's simulator can be draggier, see
  autopilot.py),
  ``dq/dt = ½ q ⊗ (0, ω)``, ``J dω/dt = −ω × Jω + τ``; the gyroscopic moment
  G_a is neglected, as in the paper;
* ground contact: a vehicle on the ground (z >= 0) with thrust below its
  weight rests level on it (no sinking, no sliding, no tipping).

Integration is classical RK4 at a fixed step (1 ms by default), throttle held
over the step. The kernels loop over vehicles inside numba-compiled code:
five vehicles at 1 kHz cost a few microseconds per step, where per-step numpy
calls would cost a hundred.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

STATE_SIZE = 17
POS = slice(0, 3)
VEL = slice(3, 6)
QUAT = slice(6, 10)
RATES = slice(10, 13)
OMEGA = slice(13, 17)


@dataclass(frozen=True)
class QuadParams:
    """Airframe and power-system parameters (paper Table 2, SI units).

    The paper gives no motor constants; C_R = 1148 rad/s, ω_b = −141.4 rad/s
    and T_m = 0.02 s are a common small-quadrotor set, with which Table 2's
    vehicle hovers at throttle 0.49 (ω = 424 rad/s) and has a thrust-to-weight
    ratio of 5.6.
    """

    mass: float = 1.15  # kg
    arm: float = 0.177  # m, rotor distance from the centre (d in eqs. 2-3)
    inertia: tuple[float, float, float] = (0.0109, 0.0109, 0.021)  # kg·m²
    c_t: float = 1.57e-5  # N/(rad/s)²
    c_m: float = 7.5e-7  # N·m/(rad/s)²
    k_drag: float = 0.0013  # 1/s
    c_r: float = 1148.0  # rad/s per unit throttle
    omega_b: float = -141.4  # rad/s
    t_m: float = 0.02  # s, motor time constant
    g: float = 9.80665  # m/s²

    @property
    def omega_max(self) -> float:
        """Rotor speed at full throttle, rad/s."""
        return self.c_r + self.omega_b

    @property
    def hover_omega(self) -> float:
        """Rotor speed at which four rotors carry the weight: 4 c_T ω² = m g, rad/s."""
        return math.sqrt(self.mass * self.g / (4.0 * self.c_t))

    @property
    def hover_throttle(self) -> float:
        """Throttle that holds the hover rotor speed in steady state."""
        return (self.hover_omega - self.omega_b) / self.c_r

    def as_array(self) -> np.ndarray:
        """Packed for the kernels: m, g, k_drag, Jx, Jy, Jz, C_R, ω_b, T_m."""
        jx, jy, jz = self.inertia
        return np.array(
            [self.mass, self.g, self.k_drag, jx, jy, jz, self.c_r, self.omega_b, self.t_m]
        )


def allocation_matrix(params: QuadParams, frame: str) -> np.ndarray:
    """A with [f, τx, τy, τz] = A ω², paper eq. (2) for '+' and eq. (3) for 'x', shape (4, 4).

    Rotor order '+': 1 front, 2 right, 3 back, 4 left. 'x': 1 front-left,
    2 front-right, 3 back-right, 4 back-left. Rotors 1 and 3 give +τz.
    """
    ct, cm, d = params.c_t, params.c_m, params.arm
    if frame == "+":
        return np.array(
            [
                [ct, ct, ct, ct],
                [0.0, -d * ct, 0.0, d * ct],
                [d * ct, 0.0, -d * ct, 0.0],
                [cm, -cm, cm, -cm],
            ]
        )
    if frame == "x":
        k = math.sqrt(2.0) / 2.0 * d * ct
        return np.array(
            [
                [ct, ct, ct, ct],
                [k, -k, -k, k],
                [k, k, -k, -k],
                [cm, -cm, cm, -cm],
            ]
        )
    raise ValueError(f"unknown frame {frame!r}: expected 'x' or '+'")


def airframe_drag(n: int, params: QuadParams) -> np.ndarray:
    """Linear drag K_drag (1/s) of ``n`` vehicles of the ``params`` airframe, (N,)."""
    return np.full(n, params.k_drag)


def initial_state(positions: np.ndarray, yaws: np.ndarray) -> np.ndarray:
    """State (N, 17) at rest at ``positions`` (world NED, m) with ``yaws`` (rad), rotors stopped."""
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    n = positions.shape[0]
    state = np.zeros((n, STATE_SIZE))
    state[:, POS] = positions
    half = 0.5 * np.asarray(yaws, dtype=float).reshape(n)
    state[:, 6] = np.cos(half)
    state[:, 9] = np.sin(half)
    return state


@njit(cache=True, fastmath=False)
def quat_to_dcm(q: np.ndarray, r: np.ndarray) -> None:
    """Rotation matrix body -> world of a unit quaternion (w, x, y, z), written into r (3, 3)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    r[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    r[0, 1] = 2.0 * (x * y - w * z)
    r[0, 2] = 2.0 * (x * z + w * y)
    r[1, 0] = 2.0 * (x * y + w * z)
    r[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    r[1, 2] = 2.0 * (y * z - w * x)
    r[2, 0] = 2.0 * (x * z - w * y)
    r[2, 1] = 2.0 * (y * z + w * x)
    r[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@njit(cache=True)
def _derivative(s, throttle, alloc, p, kdrag, wind, ds):
    """ds = d(state)/dt of one vehicle (17,), throttle (4,) held constant, ``kdrag`` its
    linear drag, 1/s, ``wind`` (3,) the air's velocity at it, world NED m/s."""
    m, g = p[0], p[1]
    jx, jy, jz = p[3], p[4], p[5]
    c_r, omega_b, t_m = p[6], p[7], p[8]
    omega_max = c_r + omega_b
    # power system, eq. (1)
    f = 0.0
    tx = 0.0
    ty = 0.0
    tz = 0.0
    for k in range(4):
        target = c_r * throttle[k] + omega_b
        target = min(max(target, 0.0), omega_max)
        wk = s[13 + k]
        ds[13 + k] = (target - wk) / t_m
        w2 = wk * wk
        # allocation, eqs. (2)/(3)
        f += alloc[0, k] * w2
        tx += alloc[1, k] * w2
        ty += alloc[2, k] * w2
        tz += alloc[3, k] * w2
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    # body z axis in the world frame: R e3
    bzx = 2.0 * (qx * qz + qw * qy)
    bzy = 2.0 * (qy * qz - qw * qx)
    bzz = 1.0 - 2.0 * (qx * qx + qy * qy)
    ds[0] = s[3]
    ds[1] = s[4]
    ds[2] = s[5]
    a = f / m
    ds[3] = -a * bzx - kdrag * (s[3] - wind[0])
    ds[4] = -a * bzy - kdrag * (s[4] - wind[1])
    ds[5] = g - a * bzz - kdrag * (s[5] - wind[2])
    wx, wy, wz = s[10], s[11], s[12]
    ds[6] = 0.5 * (-qx * wx - qy * wy - qz * wz)
    ds[7] = 0.5 * (qw * wx + qy * wz - qz * wy)
    ds[8] = 0.5 * (qw * wy - qx * wz + qz * wx)
    ds[9] = 0.5 * (qw * wz + qx * wy - qy * wx)
    # Euler's equations, J dω/dt = -ω × Jω + τ (gyroscopic moment neglected)
    ds[10] = (tx - (wy * jz * wz - wz * jy * wy)) / jx
    ds[11] = (ty - (wz * jx * wx - wx * jz * wz)) / jy
    ds[12] = (tz - (wx * jy * wy - wy * jx * wx)) / jz


@njit(cache=True)
def _ground_contact(s, alloc, p):
    """Keep a vehicle on or above the ground plane; returns True if it rests on it."""
    if s[2] < 0.0:
        return False
    m, g = p[0], p[1]
    f = 0.0
    for k in range(4):
        f += alloc[0, k] * s[13 + k] * s[13 + k]
    s[2] = 0.0
    if s[5] > 0.0:
        s[5] = 0.0
    if f >= m * g:
        return False
    # resting: level (keep yaw), no motion
    yaw = math.atan2(2.0 * (s[6] * s[9] + s[7] * s[8]), 1.0 - 2.0 * (s[8] * s[8] + s[9] * s[9]))
    s[6] = math.cos(0.5 * yaw)
    s[7] = 0.0
    s[8] = 0.0
    s[9] = math.sin(0.5 * yaw)
    for k in range(3, 6):
        s[k] = 0.0
    for k in range(10, 13):
        s[k] = 0.0
    return True


@njit(cache=True)
def rk4_step(state, throttle, alloc, p, drag, wind, dt, landed):
    """Advance every vehicle by dt seconds (classical RK4), in place.

    state (N, 17), throttle (N, 4) in [0, 1], alloc (N, 4, 4), p from
    ``QuadParams.as_array``, drag (N,) each vehicle's linear drag, 1/s, wind (N, 3)
    the air's velocity at each, world NED m/s (held over the step);
    ``landed`` (N,) is set True where a vehicle rests on the ground after the step.
    """
    n = state.shape[0]
    k1 = np.empty(STATE_SIZE)
    k2 = np.empty(STATE_SIZE)
    k3 = np.empty(STATE_SIZE)
    k4 = np.empty(STATE_SIZE)
    tmp = np.empty(STATE_SIZE)
    for i in range(n):
        s = state[i]
        u = throttle[i]
        a = alloc[i]
        kdrag = drag[i]
        w = wind[i]
        _derivative(s, u, a, p, kdrag, w, k1)
        for j in range(STATE_SIZE):
            tmp[j] = s[j] + 0.5 * dt * k1[j]
        _derivative(tmp, u, a, p, kdrag, w, k2)
        for j in range(STATE_SIZE):
            tmp[j] = s[j] + 0.5 * dt * k2[j]
        _derivative(tmp, u, a, p, kdrag, w, k3)
        for j in range(STATE_SIZE):
            tmp[j] = s[j] + dt * k3[j]
        _derivative(tmp, u, a, p, kdrag, w, k4)
        for j in range(STATE_SIZE):
            s[j] += dt / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
        qn = math.sqrt(s[6] * s[6] + s[7] * s[7] + s[8] * s[8] + s[9] * s[9])
        for j in range(6, 10):
            s[j] /= qn
        landed[i] = _ground_contact(s, a, p)


def euler_angles(state: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad, ZYX convention) of every vehicle, shape (N, 3)."""
    q = np.asarray(state)[:, QUAT]
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=1)
