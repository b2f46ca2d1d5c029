"""N quadrotors in closed loop: physics.py's plant under control.py's inner loops.

``Vehicles`` owns the batched arrays (state, setpoints, mode bits, controller
memory, parameters) and advances them together in one compiled loop, so a
caller (the autopilot layer) sets setpoints at its own rate and steps the
physics at its much higher rate in one call.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit

from vehicle_sim import control, physics
from vehicle_sim.control import ControlParams
from vehicle_sim.physics import QuadParams


@njit(cache=False)
def _advance(
    state, sp, mode, memory, c, qp, mixer, alloc, drag, wind, dt, n_steps, throttle, landed
):
    for _ in range(n_steps):
        control.control_step(state, sp, mode, memory, c, qp, mixer, dt, throttle)
        physics.rk4_step(state, throttle, alloc, qp, drag, wind, dt, landed)


class Vehicles:
    """N simulated quadrotors (world NED, SI units), stepped at a fixed physics rate.

    ``state`` (N, 17) is physics.py's layout; ``setpoint`` (N, 11) and
    ``mode`` (N,) are control.py's; ``drag`` (N,) each vehicle's linear drag
    (1/s); ``wind`` (N, 3) the air's velocity at each (world NED m/s, still air by
    default; the simulator's environment sets it every frame). Row i is vehicle i in
    every array.
    """

    def __init__(
        self,
        positions: np.ndarray,
        yaws: np.ndarray | None = None,
        *,
        frames: Sequence[str] | None = None,
        params: QuadParams | None = None,
        control_params: Sequence[ControlParams] | ControlParams | None = None,
        dt: float = 0.001,
    ) -> None:
        positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        n = positions.shape[0]
        if not dt > 0.0 or dt > 0.002:
            raise ValueError(f"physics step {dt} s is not in (0, 0.002] (>= 500 Hz)")
        self.n = n
        self.dt = dt
        self.params = params or QuadParams()
        yaws = np.zeros(n) if yaws is None else np.asarray(yaws, dtype=float).reshape(n)
        self.frames = tuple(frames) if frames is not None else ("x",) * n
        if len(self.frames) != n:
            raise ValueError(f"{len(self.frames)} frames given for {n} vehicles")
        if control_params is None or isinstance(control_params, ControlParams):
            control_params = [control_params or ControlParams()] * n
        if len(control_params) != n:
            raise ValueError(f"{len(control_params)} control parameter sets for {n} vehicles")
        self.state = physics.initial_state(positions, yaws)
        self.alloc = np.stack([physics.allocation_matrix(self.params, f) for f in self.frames])
        self.mixer = control.mixer_matrices(self.alloc)
        self.qp = self.params.as_array()
        self.control = np.stack([cp.as_array() for cp in control_params])
        self.setpoint = np.zeros((n, control.SETPOINT_SIZE))
        self.setpoint[:, control.SP_POS] = positions
        self.setpoint[:, control.SP_YAW] = yaws
        self.mode = np.zeros(n, dtype=np.int64)
        self.memory = np.zeros((n, control.MEMORY_SIZE))
        self.drag = physics.airframe_drag(n, self.params)
        self.wind = np.zeros((n, 3))
        self.throttle = np.zeros((n, 4))
        self.landed = positions[:, 2] >= 0.0
        self.time = 0.0
        self._steps = 0

    def set_control_params(self, i: int, cp: ControlParams) -> None:
        """Replace vehicle i's inner-loop gains and limits."""
        self.control[i] = cp.as_array()

    def set_drag(self, i: int, drag: float) -> None:
        """Vehicle i's linear drag, 1/s (its airframe)."""
        self.drag[i] = drag

    def step(self, n_steps: int = 1) -> None:
        """Advance all vehicles by n_steps physics steps."""
        _advance(
            self.state,
            self.setpoint,
            self.mode,
            self.memory,
            self.control,
            self.qp,
            self.mixer,
            self.alloc,
            self.drag,
            self.wind,
            self.dt,
            n_steps,
            self.throttle,
            self.landed,
        )
        self._steps += n_steps
        self.time = self._steps * self.dt

    @property
    def pos(self) -> np.ndarray:
        """Positions, world NED, m, (N, 3) (a view)."""
        return self.state[:, physics.POS]

    @property
    def vel(self) -> np.ndarray:
        """Velocities, world NED, m/s, (N, 3) (a view)."""
        return self.state[:, physics.VEL]

    @property
    def rates(self) -> np.ndarray:
        """Body rates, FRD, rad/s, (N, 3) (a view)."""
        return self.state[:, physics.RATES]

    def euler(self) -> np.ndarray:
        """Roll, pitch, yaw, rad, (N, 3)."""
        return physics.euler_angles(self.state)

    def acceleration_reference(self) -> np.ndarray:
        """The shaped acceleration reference of the inner loop, world NED, m/s², (N, 3)."""
        return self.memory[:, control.M_AREF].copy()
