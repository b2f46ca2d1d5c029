"""The simulated world's disturbances: wind and gusts, telemetry noise, latency and loss.

A mission's ``environment:`` block (mission.model.Environment) is turned into
three parts the simulator drives, each from its own random stream of the
mission's ``seed`` (so adding noise does not change the gusts, and the same
mission flies the same way every time):

* ``Air``: the wind at every vehicle, world NED m/s, (N, 3), once per 10 ms
  frame: the steady wind plus Dryden turbulence (MIL-F-8785C form filters). By
  default one field, frozen and carried downwind (Taylor's hypothesis): vehicles
  side by side across the wind meet the same gust, one downwind of another meets
  it later (a formation a few metres across sits well inside the 23 m length
  scale). ``gust_field: per_vehicle`` gives every vehicle its own independent
  gusts instead, as five SITL instances with SIM_WIND_TURB each have their own:
  a harsher test of a formation than the air would set. Horizontal gusts have
  standard deviation ``gusts`` and length scale ``gust_length``, along and
  across the mean wind; vertical ones half that
  deviation on a 3 m scale (the specification's low-altitude values at 3 m).
  The turbulence is carried past at the mean wind speed (1 m/s at least),
  so its time constants are length / speed. The physics applies the drag on the
  velocity through this air (vehicle_sim/physics.py).
* ``TelemetryNoise``: errors on the position and velocity a vehicle reports
  (LOCAL_POSITION_NED, GLOBAL_POSITION_INT, VFR_HUD); it still flies on the
  truth. White, or first-order Gauss-Markov with ``correlation`` s.
* ``LinkImpairment``: every datagram a vehicle sends reaches the link
  ``latency`` s late; each way, a fraction ``loss`` of datagrams is lost.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from mission.model import Environment, Noise, Wind

#: Vertical gust deviation over the horizontal one, and the vertical length scale (m):
#: MIL-F-8785C's low-altitude model at 3 m (sigma_w / sigma_u = (0.177 + 0.000823 h)^0.4,
#: L_w = h, h in feet).
VERTICAL_INTENSITY = 0.5
VERTICAL_LENGTH = 3.0
#: Slowest speed the turbulence is carried past at, m/s (no wind: gusts still change).
MIN_CARRY_SPEED = 1.0

_SQRT3 = math.sqrt(3.0)


def _stationary_covariance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """P with P = A P Aᵀ + b bᵀ (the state covariance of x' = A x + b n, n ~ N(0, 1))."""
    k = a.shape[0]
    lhs = np.eye(k * k) - np.kron(a, a)
    return np.linalg.solve(lhs, np.outer(b, b).reshape(-1)).reshape(k, k)


class _FormFilter:
    """One Dryden channel for N vehicles, discretised at ``dt``: output standard deviation
    ``sigma`` exactly (scaled on the discrete filter's own stationary variance), started
    in its stationary state (gusts blow from the first frame)."""

    def __init__(
        self, n: int, sigma: float, tau: float, order: int, dt: float, rng: np.random.Generator
    ) -> None:
        a = math.exp(-dt / tau)
        if order == 1:  # longitudinal: sigma sqrt(2L/piV) / (1 + tau s)
            self.a = np.array([[a]])
            self.b = np.array([1.0 - a])
            c = np.array([1.0])
        else:  # lateral, vertical: (1 + sqrt(3) tau s) / (1 + tau s)^2 = sqrt(3)/(1 + tau s)
            # + (1 - sqrt(3))/(1 + tau s)^2, two first-order lags in cascade
            self.a = np.array([[a, 0.0], [1.0 - a, a]])
            self.b = np.array([1.0 - a, 0.0])
            c = np.array([_SQRT3, 1.0 - _SQRT3])
        cov = _stationary_covariance(self.a, self.b)
        self.c = c * (sigma / math.sqrt(float(c @ cov @ c))) if sigma > 0 else c * 0.0
        self.rng = rng
        self.x = rng.standard_normal((n, order)) @ np.linalg.cholesky(cov).T

    def step(self) -> np.ndarray:
        """The next sample of every vehicle's gust on this channel, m/s, (N,)."""
        self.x = self.x @ self.a.T + np.outer(self.rng.standard_normal(len(self.x)), self.b)
        return self.x @ self.c


class _GustSeries:
    """The gusts that pass the world origin, one sample per frame (Taylor's frozen
    turbulence: the field is carried downwind at the carry speed V unchanged, so a
    vehicle ``a`` m downwind of the origin meets at time t what passed it at t − a/V).
    Generated ahead as far as the most upwind vehicle needs; kept back to HISTORY s
    before the most downwind one (older than that, the oldest sample is held)."""

    HISTORY = 60.0  # s
    CHUNK = 256  # samples generated at a time

    def __init__(self, filters: tuple[_FormFilter, ...], dt: float) -> None:
        self.filters = filters
        self.dt = dt
        self.t0: float | None = None  # time of samples[0]
        self.samples = np.zeros((0, len(filters)))

    def at(self, times: np.ndarray) -> np.ndarray:
        """The gust (one column per filter) that passed the origin at each of ``times``."""
        if self.t0 is None:
            self.t0 = float(times.min()) - self.HISTORY
        while self.t0 + (len(self.samples) - 1) * self.dt < times.max():
            chunk = np.array(
                [[float(f.step()[0]) for f in self.filters] for _ in range(self.CHUNK)]
            )
            self.samples = np.concatenate([self.samples, chunk])
        drop = int((times.min() - self.HISTORY - self.t0) / self.dt)
        if drop > self.CHUNK:
            self.samples = self.samples[drop:]
            self.t0 += drop * self.dt
        k = np.clip((times - self.t0) / self.dt, 0.0, len(self.samples) - 1.0)
        lo = np.minimum(k.astype(int), len(self.samples) - 2)
        w = (k - lo)[:, None]
        return self.samples[lo] * (1.0 - w) + self.samples[lo + 1] * w


class Air:
    """Steady wind plus Dryden gusts at N vehicles, sampled every ``dt`` s.

    ``wind.gust_field`` "frozen": one field carried downwind (vehicles side by side
    across the wind meet the same gusts, one behind the other meets them later);
    "per_vehicle": every vehicle its own independent gusts (like SITL instances).
    """

    def __init__(self, n: int, wind: Wind, dt: float, seed: int) -> None:
        self.steady = -wind.speed * np.array(
            [math.cos(wind.direction), math.sin(wind.direction), 0.0]
        )  # blowing from ``direction``: towards the opposite one
        self.along = -np.array([math.cos(wind.direction), math.sin(wind.direction), 0.0])
        a = self.along
        #: columns: the unit vectors of the gust axes (along, across the wind, down), NED
        self.axes = np.array([[a[0], -a[1], 0.0], [a[1], a[0], 0.0], [0, 0, 1.0]])
        self.carry = max(wind.speed, MIN_CARRY_SPEED)
        self.turbulent = wind.gusts > 0.0
        rng = np.random.default_rng([seed, 1])
        tau_h = wind.gust_length / self.carry
        tau_v = VERTICAL_LENGTH / self.carry
        rows = n if wind.gust_field == "per_vehicle" else 1
        self.channels = (
            _FormFilter(rows, wind.gusts, tau_h, 1, dt, rng),
            _FormFilter(rows, wind.gusts, tau_h, 2, dt, rng),
            _FormFilter(rows, VERTICAL_INTENSITY * wind.gusts, tau_v, 2, dt, rng),
        )
        self.series = _GustSeries(self.channels, dt) if rows == 1 else None
        self.n = n
        self.dt = dt
        self.t = 0.0

    def prepare(self, pos: np.ndarray | None = None) -> None:
        """Generate now what the next frame's ``sample(pos)`` needs of the frozen field (its
        first call makes HISTORY s of it: half a second of work on a slow machine), with
        the same draws, so a live run's clock can start after it."""
        if self.turbulent and self.series is not None:
            downwind = np.zeros(self.n) if pos is None else np.asarray(pos) @ self.along
            self.series.at(self.t + self.dt - downwind / self.carry)

    def sample(self, pos: np.ndarray | None = None) -> np.ndarray:
        """The wind at every vehicle for the next frame, world NED m/s, (N, 3); ``pos``
        (N, 3) world NED m, where they are (the frozen field needs it; default: the
        origin)."""
        self.t += self.dt
        if not self.turbulent:
            return np.broadcast_to(self.steady, (self.n, 3)).copy()
        if self.series is None:
            gusts = np.stack([ch.step() for ch in self.channels], axis=1)
        else:
            downwind = np.zeros(self.n) if pos is None else np.asarray(pos) @ self.along
            gusts = self.series.at(self.t - downwind / self.carry)
        return self.steady + gusts @ self.axes.T  # (N, 3): along, across, down -> NED


class TelemetryNoise:
    """The errors one vehicle's reported position (m) and velocity (m/s) carry."""

    def __init__(self, noise: Noise, seed: int, sysid: int) -> None:
        self.sigma = np.array([noise.position] * 3 + [noise.velocity] * 3)
        self.correlation = noise.correlation
        self.rng = np.random.default_rng([seed, 2, sysid])
        self.error = self.sigma * self.rng.standard_normal(6)
        self.t: float | None = None

    def perturb(self, state: list[float], t: float) -> list[float]:
        """``state`` (physics.py's row, as floats) with the errors at ``t`` (s) added to
        its position and velocity; a new draw per call (white) or the Gauss-Markov
        process advanced to ``t``."""
        if self.correlation == 0.0:
            self.error = self.sigma * self.rng.standard_normal(6)
        elif self.t is not None and t > self.t:
            phi = math.exp(-(t - self.t) / self.correlation)
            kick = math.sqrt(1.0 - phi * phi)
            self.error = phi * self.error + kick * self.sigma * self.rng.standard_normal(6)
        self.t = t
        out = list(state)
        for k in range(6):
            out[k] += float(self.error[k])
        return out


class LinkImpairment:
    """Latency on what the vehicles send; loss each way (one datagram per frame)."""

    def __init__(self, latency: float, loss: float, seed: int) -> None:
        self.latency = latency
        self.loss = loss
        self.rng = np.random.default_rng([seed, 3])
        self._queue: deque[tuple[float, int, bytes]] = deque()
        self.lost_up = 0  # vehicle -> GCS
        self.lost_down = 0  # GCS -> vehicle

    def lost(self) -> bool:
        return self.loss > 0.0 and self.rng.random() < self.loss

    def send(self, t: float, frames: list[tuple[int, bytes]]) -> None:
        """Vehicles' datagrams sent at ``t`` (vehicle index, bytes): delayed, or lost."""
        for i, frame in frames:
            if self.lost():
                self.lost_up += 1
            else:
                self._queue.append((t + self.latency, i, frame))

    def arrived(self, t: float) -> list[tuple[int, bytes]]:
        """The datagrams that reach the link by ``t``, in the order they were sent."""
        out = []
        while self._queue and self._queue[0][0] <= t + 1e-9:
            _, i, frame = self._queue.popleft()
            out.append((i, frame))
        return out

    def delivered(self) -> bool:
        """Whether a datagram to a vehicle gets there (False: lost, counted)."""
        if self.lost():
            self.lost_down += 1
            return False
        return True


def atmosphere(env: Environment, n: int, dt: float) -> Air | None:
    """The ``Air`` of ``env`` for ``n`` vehicles, None in still air."""
    if env.wind.still:
        return None
    return Air(n, env.wind, dt, env.seed)


def describe(env: Environment) -> str:
    """One line saying what ``env`` disturbs (for the simulator's start-up line)."""
    w, n = env.wind, env.noise
    parts = []
    if w.speed > 0.0:
        parts.append(f"wind {w.speed:g} m/s from {math.degrees(w.direction):g} deg")
    if w.gusts > 0.0:
        parts.append(f"gusts {w.gusts:g} m/s over {w.gust_length:g} m")
    if n.position > 0.0 or n.velocity > 0.0:
        kind = "white" if n.correlation == 0.0 else f"correlated {n.correlation:g} s"
        parts.append(f"noise {n.position:g} m, {n.velocity:g} m/s ({kind})")
    if env.latency > 0.0:
        parts.append(f"latency {env.latency * 1000:g} ms")
    if env.loss > 0.0:
        parts.append(f"loss {env.loss * 100:g} %")
    return ", ".join(parts or ["calm"]) + f"; seed {env.seed}"
