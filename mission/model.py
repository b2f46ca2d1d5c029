"""The mission: one file that describes one flight, for the simulator and the GCS.

These frozen dataclasses are what ``mission.loader.load_mission`` returns
after validating a YAML file (the schema, key by key, is in
``mission/README.md``). Units are SI; positions are NED metres; angles are
radians here (the YAML gives degrees where it says so).

Frames:

* the **common frame** is NED with its origin at ``Mission.reference`` (the
  geodetic point), or, when the mission gives no reference, at the leader's
  own origin; ``Vehicle.start`` and ``Vehicle.origin`` are in it;
* a **slot** is (forward, right, down) metres in the leader's velocity frame:
  forward along the leader's ground course.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

from mission.geo import Geodetic

Vec3 = tuple[float, float, float]

ROLES = ("leader", "follower")
FLAVOURS = ("ardupilot", "px4")
FRAMES = ("x", "+")
SEGMENT_KINDS = ("hold", "constant", "accelerate", "turn")
END_ACTIONS = ("hold", "land")
LOSS_ACTIONS = ("hold", "land")
YAW_MODES = ("hold", "course")
GUST_FIELDS = ("frozen", "per_vehicle")

#: Default geodetic reference when a mission gives none: ArduPilot SITL's
#: default home (CMAC, Canberra), so simulated vehicles sit where SITL's do.
DEFAULT_REFERENCE = Geodetic(-35.363262, 149.165237, 584.09)


@dataclass(frozen=True)
class Vehicle:
    """One vehicle of the mission, known by its MAVLink system id."""

    name: str
    sysid: int
    role: str
    #: Slot (forward, right, down) in m in the leader's velocity frame; followers only.
    slot: Vec3 | None = None
    #: Hover point after takeoff in the common frame, NED m (the simulator
    #: places the vehicle on the ground below it, with its own local origin
    #: there, as SITL does). None: the simulator spreads vehicles on a line.
    start: Vec3 | None = None
    #: The vehicle's local origin in the common frame, NED m. When set, the
    #: GCS uses it instead of the vehicle's GPS_GLOBAL_ORIGIN/HOME_POSITION
    #: (for vehicles without GPS, or with unreliable origins).
    origin: Vec3 | None = None
    #: Autopilot flavour the simulator gives this vehicle (the GCS detects the
    #: flavour of whatever answers from HEARTBEAT).
    flavour: str = "ardupilot"
    #: Airframe the simulator gives it: "x" (paper eq. 3) or "+" (eq. 2).
    frame: str = "x"
    #: How the GCS reaches this vehicle, if not over the mission's shared
    #: links: a connection string from the GCS's side (``udpin:``,
    #: ``udpout:``, ``tcp:``, ``DEVICE:BAUD``).
    connection: str | None = None

    @property
    def is_leader(self) -> bool:
        return self.role == "leader"

    @property
    def takeoff_altitude(self) -> float:
        """Altitude above its start point it takes off to, m (positive up)."""
        return -self.start[2] if self.start is not None else 3.0


@dataclass(frozen=True)
class Gains:
    """PI gains of one horizontal channel: kp in 1/s, ki in 1/s²."""

    kp: float
    ki: float


@dataclass(frozen=True)
class Formation:
    """Parameters of the formation law (gcs/formation.py)."""

    forward: Gains = Gains(2.0, 0.1)
    lateral: Gains = Gains(2.0, 0.1)
    #: Altitude channel proportional gain, 1/s.
    vertical_kp: float = 1.0
    #: Horizontal speed command limit, m/s.
    max_speed: float = 5.0
    #: Horizontal command acceleration limit, m/s².
    max_accel: float = 3.0
    #: A follower far from its slot closes in no faster than a vehicle that reacts after
    #: ``response_time`` s and then brakes at ``approach_accel`` m/s² can stop from (the
    #: law's error already looks ``lead_time`` ahead, so its cap reacts after the rest).
    approach_accel: float = 2.0
    response_time: float = 0.7
    #: Vertical speed command limit, m/s.
    max_climb: float = 1.5
    #: Anti-windup: limit on each integrated error, m·s.
    integrator_limit: float = 2.0
    #: The error is integrated only while the follower is this close to its slot, m
    #: (forming from far away winds nothing up).
    integrator_zone: float = 0.5
    #: For vehicles without a velocity integrator of their own: the GCS integrates the
    #: velocity each follower falls short of (what its last command, less this part,
    #: should have brought by now through ``velocity_lag``, against its reported
    #: velocity) at this rate, 1/s, and adds it to the command (0: off; real ArduCopter
    #: and PX4 integrate velocity themselves) ...
    velocity_integrator: float = 0.0
    #: ... up to this much, m/s (the wind the vehicles are to hold off) ...
    velocity_integrator_limit: float = 3.5
    #: ... against what a vehicle whose velocity lags its command by this time constant
    #: would fly, s (a step's lag is not a shortfall).
    velocity_lag: float = 0.5
    #: Leader course is trusted above this ground speed, m/s ...
    course_trust_speed: float = 1.0
    #: ... and frozen below this one (hysteresis), m/s.
    course_freeze_speed: float = 0.5
    #: The formation's frame turns with the leader's course at most this fast, rad/s
    #: (a hand-flown leader can reverse at once; slots s m out then jump 2 s).
    course_max_rate: float = math.radians(45.0)
    #: Time constant of the course-rate and acceleration estimates, s.
    estimate_tau: float = 0.15
    #: The course follows the leader's velocity direction with this time constant,
    #: turning at the known course rate in between (a complementary filter), s.
    course_tau: float = 0.3
    #: Send the slot's acceleration as SET_POSITION_TARGET acceleration
    #: feedforward (DESIGN law item 7).
    accel_feedforward: bool = True
    #: Predict every state (leader and followers) this far ahead, s (0: no prediction):
    #: the follower's velocity relative to its slot damps its approach.
    lead_time: float = 0.15
    #: A scripted leader's course rate is fed forward averaged over a window this many
    #: seconds either side (a turn entered at once becomes a ramp across the entry), s.
    course_rate_window: float = 0.3
    #: "hold": followers keep their yaw; "course": they face the leader's course.
    yaw: str = "hold"
    #: Minimum allowed distance between two slots (and the leader), m.
    min_spacing: float = 1.0
    #: Smooth each vehicle's reported position with its reported velocity over this
    #: time constant before the law uses it (gcs/position_filter.py), s; 0: off (a real
    #: autopilot's EKF output is smooth; for white telemetry noise).
    position_filter: float = 0.0
    #: The safety filter (gcs/safety.py) keeps every two vehicles at least this far apart
    #: horizontally, m, less than ``min_spacing`` (in their slots it is idle) ...
    min_separation: float = 0.7
    #: ... aiming this much wider for the vehicles' velocity lag, m ...
    separation_margin: float = 0.2
    #: ... judging each pair's way this far ahead, s ...
    avoid_horizon: float = 1.5
    #: ... with every vehicle nearer than this horizontally, m.
    avoid_range: float = 4.0
    #: Slots handed to the nearest followers (optimal assignment, gcs/safety.py): when the
    #: formation starts, and again once its frame has turned ``reassign_turn`` rad since
    #: the last assignment. False: each follower flies the slot the mission gives it.
    reassign: bool = True
    reassign_turn: float = math.radians(90.0)


@dataclass(frozen=True)
class Segment:
    """One piece of a scripted leader profile.

    ``hold``: stop and hover. ``constant``: keep the current velocity, or set
    ``velocity`` (forward, right) m/s in the course frame at the segment
    start. ``accelerate``: constant acceleration (forward, right) m/s² in the
    course frame at the segment start. ``turn``: rotate the velocity at
    ``rate`` rad/s (positive = right, clockwise seen from above); given by
    radius the rate is speed/radius; with ``ramp`` the rate rises and falls
    linearly over that many seconds at its ends (see mission/profile.py).
    """

    kind: str
    duration: float
    velocity: tuple[float, float] | None = None
    accel: tuple[float, float] = (0.0, 0.0)
    rate: float | None = None
    radius: float | None = None
    #: "right" or "left" for a turn given by radius.
    direction: str = "right"
    #: Turns: seconds over which the turn rate rises from 0 at the start and
    #: falls back to 0 at the end (0: the rate steps, as in the paper).
    ramp: float = 0.0
    #: Label used in metrics and plots ("uniform", "accelerate forward", ...).
    label: str = ""


@dataclass(frozen=True)
class Leader:
    """How the leader flies: ``scripted`` (the GCS drives it) or ``external`` (only watched)."""

    mode: str = "scripted"
    #: Initial course of a scripted profile, rad from north (clockwise).
    heading: float = 0.0
    segments: tuple[Segment, ...] = ()

    @property
    def profile_duration(self) -> float:
        return sum(s.duration for s in self.segments)


@dataclass(frozen=True)
class Gcs:
    """Ground-station settings."""

    #: Connection strings from the GCS's side, shared by all vehicles.
    links: tuple[str, ...] = ("udpin:127.0.0.1:14550",)
    #: The GCS's own MAVLink system id.
    sysid: int = 255
    #: Setpoint rate to every vehicle, Hz.
    rate: float = 20.0
    #: Telemetry rate asked of every vehicle (LOCAL_POSITION_NED), Hz.
    telemetry_rate: float = 20.0
    #: A vehicle whose position has not updated for this long is stale, s.
    stale_timeout: float = 0.5
    #: A scripted leader gone stale (its telemetry lost; the GCS still flies it along its
    #: script): the followers fly on its scripted motion for up to this long after its
    #: last sample, then hold, s (0: hold as soon as it is stale).
    leader_coast: float = 3.0
    #: A follower gone unseen (its telemetry lost, or found late: ``max_round_trip``)
    #: flies on with its slot's motion (the leader's velocity and turn, no correction)
    #: for up to this long from then, then holds, s (0: hold at once): one stopping in a
    #: moving formation is in the way of those behind it. The default holds it as it is named lost
    #: (``LOST_AFTER`` out of hand, gcs/manager.py).
    follower_coast: float = 3.0
    #: A vehicle whose answer to the GCS's TIMESYNC (asked every second) comes back later
    #: than this is late, and with it its telemetry: until an answer is on time again a
    #: late follower is flown as a stale one (its slot's motion for ``follower_coast``,
    #: then held) and a late leader holds every follower, s. The default is a way back
    #: of about ``stale_timeout``.
    max_round_trip: float = 1.0
    #: Give up waiting for mission vehicles after this long, s (0: wait forever).
    connect_timeout: float = 120.0
    #: Give up bringing the vehicles up (streams, arm, climb) after this long, s (0: never):
    #: those in the air hold, and the flight ends as failed.
    prepare_timeout: float = 180.0
    #: What a vehicle does by itself when its setpoints stop ("hold" or "land"): set at
    #: bring-up where the autopilot makes it a parameter (PX4's offboard-loss action,
    #: which is Return otherwise); ArduCopter always brakes and holds in GUIDED.
    setpoint_loss: str = "hold"


@dataclass(frozen=True)
class Wind:
    """The air's motion the simulator flies its vehicles in (vehicle_sim/environment.py)."""

    #: Steady wind speed, m/s (horizontal).
    speed: float = 0.0
    #: Where it blows from, rad clockwise from north (0: a north wind, blowing south).
    direction: float = 0.0
    #: Turbulence: standard deviation of the horizontal gust velocity, m/s (Dryden; the
    #: vertical one is half of it).
    gusts: float = 0.0
    #: Turbulence length scale, m: horizontal gusts change over this many metres of air
    #: carried past (MIL-F-8785C low altitude at 3 m: 23 m).
    gust_length: float = 23.0
    #: "frozen": one gust field carried downwind (vehicles side by side meet the same
    #: gusts); "per_vehicle": independent gusts at every vehicle.
    gust_field: str = "frozen"

    @property
    def still(self) -> bool:
        """No wind and no gusts."""
        return self.speed == 0.0 and self.gusts == 0.0

    def replaced(self, speed: float | None, from_deg: float | None, gusts: float | None) -> Wind:
        """This wind with each part given (not None) instead: a command line's override
        (``from_deg``: degrees it blows from)."""
        return replace(
            self,
            speed=self.speed if speed is None else speed,
            direction=self.direction if from_deg is None else math.radians(from_deg % 360.0),
            gusts=self.gusts if gusts is None else gusts,
        )


@dataclass(frozen=True)
class Noise:
    """Errors the simulated vehicles' telemetry reports with (not what they fly on)."""

    #: Position error, standard deviation per axis, m.
    position: float = 0.0
    #: Velocity error, standard deviation per axis, m/s.
    velocity: float = 0.0
    #: Correlation time of the errors, s (first-order Gauss-Markov); 0: white.
    correlation: float = 0.0


@dataclass(frozen=True)
class Environment:
    """Disturbances the simulator applies: wind, telemetry noise, latency and loss.

    Deterministic per ``seed``: the same mission flies the same gusts, noise and losses.
    The GCS never reads this; real stacks have their own (SIM_WIND_*, SIH).
    """

    wind: Wind = field(default_factory=Wind)
    noise: Noise = field(default_factory=Noise)
    #: Telemetry latency: a vehicle's datagrams reach the link this late, s.
    latency: float = 0.0
    #: Fraction of datagrams lost, each way (0..1).
    loss: float = 0.0
    seed: int = 0

    @property
    def calm(self) -> bool:
        """Whether nothing is disturbed (the simulator then skips it all)."""
        return (
            self.wind.still
            and self.noise.position == 0.0
            and self.noise.velocity == 0.0
            and self.latency == 0.0
            and self.loss == 0.0
        )


@dataclass(frozen=True)
class Mission:
    """A validated mission file."""

    name: str
    path: Path | None
    vehicles: tuple[Vehicle, ...]
    formation: Formation = field(default_factory=Formation)
    leader: Leader = field(default_factory=Leader)
    gcs: Gcs = field(default_factory=Gcs)
    #: Geodetic point of the common frame's origin; None: the leader's origin.
    reference: Geodetic | None = None
    #: Formation phase length, s; None: the scripted profile's length.
    duration: float | None = None
    #: What the vehicles do when the formation phase ends.
    end_action: str = "hold"
    #: Wind, noise, latency and loss in the simulator.
    environment: Environment = field(default_factory=Environment)
    description: str = ""

    @property
    def leader_vehicle(self) -> Vehicle:
        return next(v for v in self.vehicles if v.is_leader)

    @property
    def followers(self) -> tuple[Vehicle, ...]:
        return tuple(v for v in self.vehicles if not v.is_leader)

    @property
    def flight_duration(self) -> float:
        """Length of the formation phase, s."""
        if self.duration is not None:
            return self.duration
        return self.leader.profile_duration

    def by_sysid(self, sysid: int) -> Vehicle | None:
        return next((v for v in self.vehicles if v.sysid == sysid), None)
