"""A vehicle's reported position smoothed with its reported velocity (optional).

Telemetry whose position is noisy sample to sample (white: a simulated GPS
relayed raw, ``environment.noise`` in a mission) reaches the law's
proportional term as setpoint noise, K_p times the error. With
``formation.position_filter`` = τ > 0 the ground station keeps, per vehicle,
a complementary filter in that vehicle's own local frame and time:

    predicted  p⁻ = p̂ + (v̄ + b̂) Δt          (v̄ the mean of the last two reported
    residual   r  = p − p⁻                    velocities, Δt between their samples)
    estimate   p̂  = p⁻ + Δt/(τ + Δt) · r
    bias       b̂ += Δt/(τ τ_b) · r            (τ_b = BIAS_TIMES · τ)

The velocity carries the motion without lag; the position only corrects it,
with time constant τ, so its white noise is averaged over about τ. ``b̂`` is
the rate at which the reported position moves faster than the reported
velocity says (PX4 SIH's estimator: tenths of a m/s): without it a filter
would lag by b τ; it converges in about τ_b. The filter restarts on a gap in
the samples (or a reboot): the first sample after it is taken as it is.
Default off (τ = 0): a real autopilot's EKF output is smooth already.
"""

from __future__ import annotations

import numpy as np

#: The bias converges this many times slower than the position, s / s.
BIAS_TIMES = 10.0
#: Samples further apart than this restart the filter, s.
MAX_GAP = 1.0


class PositionFilter:
    """The complementary filter of one vehicle (see module doc); ``tau`` s, 0: off."""

    def __init__(self, tau: float = 0.0) -> None:
        self.tau = tau
        self.t: float | None = None
        self.estimate = np.zeros(3)
        self.bias = np.zeros(3)
        self._vel = np.zeros(3)

    def reset(self) -> None:
        """Forget the past (the vehicle rebooted): the next sample is taken as it is."""
        self.t = None

    def update(self, t: float, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """The position estimate at vehicle time ``t`` (s) from the sample ``pos`` (m) and
        ``vel`` (m/s) in the vehicle's local NED frame."""
        if self.tau <= 0.0:
            return pos
        dt = None if self.t is None else t - self.t
        if dt is None or not 0.0 < dt <= MAX_GAP:
            self.estimate, self.bias = pos.copy(), np.zeros(3)
        else:
            predicted = self.estimate + (0.5 * (self._vel + vel) + self.bias) * dt
            residual = pos - predicted
            self.estimate = predicted + dt / (self.tau + dt) * residual
            self.bias = self.bias + dt / (self.tau * BIAS_TIMES * self.tau) * residual
        self.t = t
        self._vel = vel.copy()
        return self.estimate.copy()
