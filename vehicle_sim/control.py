"""The inner "double loop PID" of the paper's §4, batched over N vehicles.

One control step per physics step, per vehicle::

    setpoint ─► reference shaping ─► position loop ─► velocity PID ─► thrust vector
      (pos/vel/acc, yaw)  (jerk/accel   (P on the          (+ accel      │  tilt and
                           limited)      reference)         feedforward)  ▼  thrust limits
    throttle ◄─ mixer (inverse allocation, ◄─ rate P loop ◄─ attitude P loop (quaternion)
                saturation priority)

* **Reference shaping** turns a velocity setpoint into a jerk- and
  acceleration-limited reference (v_ref, a_ref) and integrates it into a
  position reference p_ref, the way ArduCopter's position controller does in
  GUIDED; the position loop then tracks p_ref, so a velocity-only vehicle
  does not drift. With jerk limit 0 shaping is off and the setpoint goes
  straight in (PX4 offboard velocity control).
* **Position setpoints** use a square-root controller (linear near the
  target, constant deceleration far away) limited to the flavour's speeds.
* **Velocity PID** in the world frame produces an acceleration command:
  P and I on the velocity error (the integrator only runs on errors smaller
  than ``vel_i_zone``, so a step does not wind it up), D on the measured
  acceleration (PX4's MPC_XY_VEL_D_ACC), plus the feedforward; the horizontal
  command then passes a first-order lag of ``accel_tc`` (the attitude input
  shaping that ArduCopter's ATC_INPUT_TC adds, and the slower attitude
  response of PX4's SIH airframe) and is limited by the tilt limit.
* **Attitude**: the desired body z axis is along the thrust vector, the
  heading from the yaw reference; the error quaternion gives body-rate
  commands; a P rate loop with ω × Jω compensation gives torques.
* **Mixer**: inverse of eq. (2)/(3); when rotors saturate, roll/pitch keep
  priority over yaw, and attitude over collective thrust.

Everything works on (N, …) arrays; the per-vehicle arithmetic is compiled
with numba (see physics.py for why).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from numba import njit

# --- setpoint array columns, (N, SETPOINT_SIZE), world NED -------------------
SP_POS = slice(0, 3)  # position target, m
SP_VEL = slice(3, 6)  # velocity target or feedforward, m/s
SP_ACC = slice(6, 9)  # acceleration feedforward, m/s²
SP_YAW = 9  # yaw target, rad
SP_YAW_RATE = 10  # yaw rate target, rad/s
SETPOINT_SIZE = 11

# --- mode bits, (N,) int64 -----------------------------------------------------
ARMED = 1  # motors live; else stopped and integrators cleared
FLY = 2  # full control; else idle spin (armed on the ground)
POS_XY = 4  # horizontal position setpoint; else velocity
POS_Z = 8  # vertical position setpoint; else velocity
YAW_RATE = 16  # integrate the yaw-rate setpoint; else hold the yaw setpoint
RESET_REF = 32  # re-seed the references from the current state (cleared after use)

# --- controller memory, (N, MEMORY_SIZE) ----------------------------------------
M_VREF = slice(0, 3)
M_AREF = slice(3, 6)
M_PREF = slice(6, 9)
M_VINT = slice(9, 12)
M_YAW = 12
M_AFILT = slice(13, 15)  # horizontal acceleration command after the accel_tc lag
M_VPREV = slice(15, 17)  # horizontal velocity at the previous step (for D)
M_VDOT = slice(17, 19)  # filtered horizontal acceleration (for D)
MEMORY_SIZE = 19
#: Time constant of the measured-acceleration filter of the D term (PX4: MPC_VELD_LP 5 Hz), s.
VDOT_TC = 1.0 / (2.0 * math.pi * 5.0)


@dataclass(frozen=True)
class ControlParams:
    """Gains and limits of the inner loops (SI units; horizontal = xy, vertical = z)."""

    pos_kp_xy: float = 1.0  # 1/s, position loop
    pos_kp_z: float = 1.0  # 1/s
    vel_kp_xy: float = 3.0  # 1/s, velocity PID
    vel_ki_xy: float = 0.4  # 1/s²
    vel_kp_z: float = 3.5  # 1/s
    vel_ki_z: float = 2.0  # 1/s²
    vel_i_max: float = 2.0  # m/s², integrator limit per axis
    vel_i_zone: float = 0.3  # m/s, integrate only errors smaller than this (anti-windup)
    vel_kd_xy: float = 0.0  # s, D on the measured horizontal acceleration
    accel_tc: float = 0.0  # s, lag of the horizontal acceleration command (0: none)
    att_kp_rp: float = 8.0  # 1/s, roll/pitch attitude
    att_kp_yaw: float = 3.0  # 1/s
    rate_kp_rp: float = 24.0  # 1/s, roll/pitch rate
    rate_kp_yaw: float = 8.0  # 1/s
    rate_max_rp: float = 3.5  # rad/s
    rate_max_yaw: float = 1.5  # rad/s
    tilt_max: float = math.radians(35.0)  # rad
    speed_max_xy: float = 10.0  # m/s, position-setpoint approach speed
    speed_max_up: float = 2.5  # m/s
    speed_max_down: float = 1.5  # m/s
    accel_max_xy: float = 2.5  # m/s², shaping and square-root controller
    accel_max_z: float = 1.5  # m/s²
    jerk_max_xy: float = 5.0  # m/s³, 0 disables horizontal shaping
    jerk_max_z: float = 5.0  # m/s³, 0 disables vertical shaping
    leash_xy: float = 2.0  # m, largest position-reference lead
    leash_z: float = 1.0  # m
    idle_throttle: float = 0.15  # armed on the ground
    thrust_min_ratio: float = 0.1  # of weight, in flight

    def as_array(self) -> np.ndarray:
        return np.array([getattr(self, f.name) for f in fields(self)])


_NAMES = [f.name for f in fields(ControlParams)]
_I = {name: i for i, name in enumerate(_NAMES)}
C_POS_KP_XY, C_POS_KP_Z = _I["pos_kp_xy"], _I["pos_kp_z"]
C_VEL_KP_XY, C_VEL_KI_XY = _I["vel_kp_xy"], _I["vel_ki_xy"]
C_VEL_KP_Z, C_VEL_KI_Z, C_VEL_I_MAX = _I["vel_kp_z"], _I["vel_ki_z"], _I["vel_i_max"]
C_VEL_I_ZONE = _I["vel_i_zone"]
C_VEL_KD_XY, C_ACCEL_TC = _I["vel_kd_xy"], _I["accel_tc"]
C_ATT_KP_RP, C_ATT_KP_YAW = _I["att_kp_rp"], _I["att_kp_yaw"]
C_RATE_KP_RP, C_RATE_KP_YAW = _I["rate_kp_rp"], _I["rate_kp_yaw"]
C_RATE_MAX_RP, C_RATE_MAX_YAW = _I["rate_max_rp"], _I["rate_max_yaw"]
C_TILT_MAX = _I["tilt_max"]
C_SPEED_XY, C_SPEED_UP, C_SPEED_DOWN = _I["speed_max_xy"], _I["speed_max_up"], _I["speed_max_down"]
C_ACC_XY, C_ACC_Z = _I["accel_max_xy"], _I["accel_max_z"]
C_JERK_XY, C_JERK_Z = _I["jerk_max_xy"], _I["jerk_max_z"]
C_LEASH_XY, C_LEASH_Z = _I["leash_xy"], _I["leash_z"]
C_IDLE, C_THRUST_MIN = _I["idle_throttle"], _I["thrust_min_ratio"]


def mixer_matrices(alloc: np.ndarray) -> np.ndarray:
    """Inverse allocation matrices ω² = M [f, τx, τy, τz], shape (N, 4, 4)."""
    return np.linalg.inv(alloc)


@njit(cache=True)
def sqrt_controller(error, p, accel, dt):
    """Velocity that closes ``error`` (m) and can still stop at ``accel`` (m/s²).

    Linear (gain p, 1/s) near zero, ``sqrt(2 a |e|)`` far away, and never more
    than the error divided by dt (no overshoot within a step).
    """
    if accel <= 0.0 or p <= 0.0:
        out = p * error
    else:
        linear = accel / (p * p)
        if error > linear:
            out = math.sqrt(2.0 * accel * (error - 0.5 * linear))
        elif error < -linear:
            out = -math.sqrt(2.0 * accel * (-error - 0.5 * linear))
        else:
            out = p * error
    lim = abs(error) / dt
    return min(max(out, -lim), lim)


@njit(cache=True)
def _shape_axis(v_ref, a_ref, v_target, a_target, a_max, j_max, dt):
    """One jerk- and acceleration-limited step of a velocity reference (one axis).

    Returns the new (v_ref, a_ref).
    """
    if j_max <= 0.0:
        return v_target, a_target
    # accel that brings v_ref to the target and can still unwind at j_max
    a_des = a_target + sqrt_controller(v_target - v_ref, j_max / a_max, j_max, dt)
    a_des = min(max(a_des, -a_max), a_max)
    da = min(max(a_des - a_ref, -j_max * dt), j_max * dt)
    a_ref += da
    v_ref += a_ref * dt
    return v_ref, a_ref


@njit(cache=True)
def _clamp_norm2(x, y, limit):
    n = math.sqrt(x * x + y * y)
    if n > limit and n > 0.0:
        s = limit / n
        return x * s, y * s
    return x, y


@njit(cache=True)
def _wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def control_step(state, sp, mode, memory, c, qp, mixer, dt, throttle):
    """Compute every vehicle's throttle (N, 4) for one step; updates ``memory`` in place.

    state (N, 17) as in physics.py; sp (N, SETPOINT_SIZE) world NED; mode (N,)
    bits; memory (N, MEMORY_SIZE); c (N, n_params) from ControlParams; qp
    from QuadParams.as_array(); mixer (N, 4, 4).
    """
    m, g = qp[0], qp[1]
    jx, jy, jz = qp[3], qp[4], qp[5]
    c_r, omega_b = qp[6], qp[7]
    omega_max = c_r + omega_b
    n = state.shape[0]
    # scratch rows, reused by every vehicle (an allocation per vehicle per step costs
    # about as much as its physics at 250 vehicles)
    vdes = np.empty(3)
    aff = np.empty(3)
    acmd = np.empty(3)
    urp = np.empty(4)
    uy = np.empty(4)
    u = np.empty(4)
    for i in range(n):
        s = state[i]
        ci = c[i]
        mem = memory[i]
        md = mode[i]
        if md & ARMED == 0 or md & FLY == 0 or md & RESET_REF != 0:
            for k in range(3):
                mem[0 + k] = s[3 + k]
                mem[3 + k] = 0.0
                mem[6 + k] = s[0 + k]
            yaw_now = math.atan2(
                2.0 * (s[6] * s[9] + s[7] * s[8]), 1.0 - 2.0 * (s[8] * s[8] + s[9] * s[9])
            )
            mem[M_YAW] = yaw_now if md & YAW_RATE != 0 else sp[i, SP_YAW]
            for k in range(2):
                mem[13 + k] = 0.0
                mem[15 + k] = s[3 + k]
                mem[17 + k] = 0.0
            mode[i] = md & ~RESET_REF
        if md & ARMED == 0:
            for k in range(4):
                throttle[i, k] = 0.0
            for k in range(9, 12):
                mem[k] = 0.0
            continue
        if md & FLY == 0:
            for k in range(4):
                throttle[i, k] = ci[C_IDLE]
            for k in range(9, 12):
                mem[k] = 0.0
            continue

        # ---- reference and position loops -> desired velocity, accel feedforward
        if md & POS_XY != 0:
            ex = sp[i, 0] - s[0]
            ey = sp[i, 1] - s[1]
            d = math.sqrt(ex * ex + ey * ey)
            vmag = sqrt_controller(d, ci[C_POS_KP_XY], ci[C_ACC_XY], dt) if d > 0 else 0.0
            vx = sp[i, 3] + (vmag * ex / d if d > 0 else 0.0)
            vy = sp[i, 4] + (vmag * ey / d if d > 0 else 0.0)
            vx, vy = _clamp_norm2(vx, vy, ci[C_SPEED_XY])
            vdes[0], vdes[1] = vx, vy
            aff[0], aff[1] = sp[i, 6], sp[i, 7]
            mem[0], mem[1] = s[3], s[4]
            mem[3], mem[4] = 0.0, 0.0
            mem[6], mem[7] = s[0], s[1]
        else:
            for k in range(2):
                mem[k], mem[3 + k] = _shape_axis(
                    mem[k], mem[3 + k], sp[i, 3 + k], sp[i, 6 + k], ci[C_ACC_XY], ci[C_JERK_XY], dt
                )
                mem[6 + k] += mem[k] * dt
            # leash: the position reference never leads the vehicle by more
            # than leash_xy; unshaped (PX4-style) control has no position term
            lx = mem[6] - s[0]
            ly = mem[7] - s[1]
            lim = ci[C_LEASH_XY] if ci[C_JERK_XY] > 0.0 else 0.0
            lx, ly = _clamp_norm2(lx, ly, lim)
            mem[6], mem[7] = s[0] + lx, s[1] + ly
            vdes[0] = mem[0] + ci[C_POS_KP_XY] * lx
            vdes[1] = mem[1] + ci[C_POS_KP_XY] * ly
            aff[0], aff[1] = mem[3], mem[4]
        if md & POS_Z != 0:
            ez = sp[i, 2] - s[2]
            vz = sp[i, 5] + sqrt_controller(ez, ci[C_POS_KP_Z], ci[C_ACC_Z], dt)
            vdes[2] = min(max(vz, -ci[C_SPEED_UP]), ci[C_SPEED_DOWN])
            aff[2] = sp[i, 8]
            mem[2], mem[5], mem[8] = s[5], 0.0, s[2]
        else:
            vz_t = min(max(sp[i, 5], -ci[C_SPEED_UP]), ci[C_SPEED_DOWN])
            mem[2], mem[5] = _shape_axis(
                mem[2], mem[5], vz_t, sp[i, 8], ci[C_ACC_Z], ci[C_JERK_Z], dt
            )
            mem[8] += mem[2] * dt
            lim = ci[C_LEASH_Z] if ci[C_JERK_Z] > 0.0 else 0.0
            lz = min(max(mem[8] - s[2], -lim), lim)
            mem[8] = s[2] + lz
            vdes[2] = mem[2] + ci[C_POS_KP_Z] * lz
            aff[2] = mem[5]

        # ---- velocity PID -> acceleration command (world NED)
        imax = ci[C_VEL_I_MAX]
        for k in range(3):
            e = vdes[k] - s[3 + k]
            kp = ci[C_VEL_KP_Z] if k == 2 else ci[C_VEL_KP_XY]
            ki = ci[C_VEL_KI_Z] if k == 2 else ci[C_VEL_KI_XY]
            if abs(e) < ci[C_VEL_I_ZONE]:
                mem[9 + k] = min(max(mem[9 + k] + ki * e * dt, -imax), imax)
            acmd[k] = aff[k] + kp * e + mem[9 + k]
        tc = ci[C_ACCEL_TC]
        for k in range(2):
            raw = (s[3 + k] - mem[15 + k]) / dt
            mem[15 + k] = s[3 + k]
            mem[17 + k] += (raw - mem[17 + k]) * dt / (VDOT_TC + dt)
            acmd[k] -= ci[C_VEL_KD_XY] * mem[17 + k]
            if tc > 0.0:
                mem[13 + k] += (acmd[k] - mem[13 + k]) * dt / (tc + dt)
                acmd[k] = mem[13 + k]
        a_lim = g * math.tan(ci[C_TILT_MAX])
        acmd[0], acmd[1] = _clamp_norm2(acmd[0], acmd[1], a_lim)

        # ---- thrust vector: F = m (a - g e3); body z axis opposite to it
        fx = m * acmd[0]
        fy = m * acmd[1]
        fz = m * (acmd[2] - g)
        fz = min(fz, -ci[C_THRUST_MIN] * m * g)  # always some upward thrust
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        zx, zy, zz = -fx / fn, -fy / fn, -fz / fn
        # tilt limit: angle between body z and world down (cos = zz)
        if zz < math.cos(ci[C_TILT_MAX]):
            h = math.sqrt(zx * zx + zy * zy)
            st, ct = math.sin(ci[C_TILT_MAX]), math.cos(ci[C_TILT_MAX])
            zx, zy, zz = zx / h * st, zy / h * st, ct
        # current body z in world and collective thrust along it
        qw, qx, qy, qz = s[6], s[7], s[8], s[9]
        bzx = 2.0 * (qx * qz + qw * qy)
        bzy = 2.0 * (qy * qz - qw * qx)
        bzz = 1.0 - 2.0 * (qx * qx + qy * qy)
        f_coll = -(fx * bzx + fy * bzy + fz * bzz)
        f_coll = max(f_coll, ci[C_THRUST_MIN] * m * g)

        # ---- yaw reference
        if md & YAW_RATE != 0:
            mem[M_YAW] = _wrap(mem[M_YAW] + sp[i, SP_YAW_RATE] * dt)
        else:
            mem[M_YAW] = sp[i, SP_YAW]
        yaw = mem[M_YAW]

        # ---- desired rotation R_d = [x_b y_b z_b] (body FRD axes in world NED),
        # so R_d[r][c] is component r of axis c: R_d[2][1] - R_d[1][2] = yz - zy
        cx, cy = math.cos(yaw), math.sin(yaw)
        # y_b = z_b × x_c, normalised
        yx = zy * 0.0 - zz * cy
        yy = zz * cx - zx * 0.0
        yz = zx * cy - zy * cx
        yn = math.sqrt(yx * yx + yy * yy + yz * yz)
        yx, yy, yz = yx / yn, yy / yn, yz / yn
        # x_b = y_b × z_b
        xx = yy * zz - yz * zy
        xy = yz * zx - yx * zz
        xz = yx * zy - yy * zx
        # rotation matrix -> quaternion (w, x, y, z)
        tr = xx + yy + zz
        if tr > 0.0:
            sq = math.sqrt(tr + 1.0) * 2.0
            dw = 0.25 * sq
            dx = (yz - zy) / sq
            dy = (zx - xz) / sq
            dz = (xy - yx) / sq
        elif xx > yy and xx > zz:
            sq = math.sqrt(1.0 + xx - yy - zz) * 2.0
            dw = (yz - zy) / sq
            dx = 0.25 * sq
            dy = (yx + xy) / sq
            dz = (zx + xz) / sq
        elif yy > zz:
            sq = math.sqrt(1.0 + yy - xx - zz) * 2.0
            dw = (zx - xz) / sq
            dx = (yx + xy) / sq
            dy = 0.25 * sq
            dz = (zy + yz) / sq
        else:
            sq = math.sqrt(1.0 + zz - xx - yy) * 2.0
            dw = (xy - yx) / sq
            dx = (zx + xz) / sq
            dy = (zy + yz) / sq
            dz = 0.25 * sq

        # ---- attitude error q_e = q⁻¹ ⊗ q_d (body frame) -> rate command
        ew = qw * dw + qx * dx + qy * dy + qz * dz
        ex = qw * dx - qx * dw - qy * dz + qz * dy
        ey = qw * dy + qx * dz - qy * dw - qz * dx
        ez = qw * dz - qx * dy + qy * dx - qz * dw
        if ew < 0.0:
            ex, ey, ez = -ex, -ey, -ez
        rmax = ci[C_RATE_MAX_RP]
        p_cmd = min(max(2.0 * ci[C_ATT_KP_RP] * ex, -rmax), rmax)
        q_cmd = min(max(2.0 * ci[C_ATT_KP_RP] * ey, -rmax), rmax)
        ymax = ci[C_RATE_MAX_YAW]
        r_ff = sp[i, SP_YAW_RATE] if md & YAW_RATE != 0 else 0.0
        r_cmd = min(max(2.0 * ci[C_ATT_KP_YAW] * ez + r_ff, -ymax), ymax)

        # ---- rate loop -> torques (with ω × Jω compensation)
        wx, wy, wz = s[10], s[11], s[12]
        tx = jx * ci[C_RATE_KP_RP] * (p_cmd - wx) + (wy * jz * wz - wz * jy * wy)
        ty = jy * ci[C_RATE_KP_RP] * (q_cmd - wy) + (wz * jx * wx - wx * jz * wz)
        tz = jz * ci[C_RATE_KP_YAW] * (r_cmd - wz) + (wx * jy * wy - wy * jx * wx)

        # ---- mixer with saturation priority
        mx = mixer[i]
        u_min = (max(c_r * ci[C_IDLE] + omega_b, 0.0)) ** 2
        u_max = omega_max * omega_max
        span = u_max - u_min
        for k in range(4):
            urp[k] = mx[k, 1] * tx + mx[k, 2] * ty
            uy[k] = mx[k, 3] * tz
        spread = urp.max() - urp.min()
        if spread > span:
            for k in range(4):
                urp[k] *= span / spread
        # yaw torque is given up first: halve it until roll/pitch fit
        scale_y = 1.0
        while scale_y > 0.0:
            lo = 1e30
            hi = -1e30
            for k in range(4):
                v = urp[k] + scale_y * uy[k]
                lo = min(lo, v)
                hi = max(hi, v)
            if hi - lo <= span:
                break
            scale_y = scale_y * 0.5 if scale_y > 0.1 else 0.0
        lo = 1e30
        hi = -1e30
        for k in range(4):
            u[k] = urp[k] + scale_y * uy[k] + mx[k, 0] * f_coll
            lo = min(lo, u[k])
            hi = max(hi, u[k])
        shift = 0.0
        if hi > u_max:
            shift = u_max - hi
        if lo + shift < u_min:
            shift = u_min - lo
        for k in range(4):
            w = math.sqrt(min(max(u[k] + shift, u_min), u_max))
            throttle[i, k] = min(max((w - omega_b) / c_r, 0.0), 1.0)
