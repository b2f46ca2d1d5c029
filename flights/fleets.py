"""The vehicles of a live flight: our simulator, or one real SITL instance per mission vehicle.

A ``Fleet`` starts the vehicles a mission names and tells the GCS where to
listen (``start`` returns the links); ``stop`` ends them, by pid, and waits. Three kinds:

* ``sim``: ``python -m vehicle_sim --mission M`` (all vehicles in one process);
* ``arducopter-sitl``: ArduPilot's own SITL copter (``arducopter``), one
  instance per vehicle, each with its own working directory, ``-I`` instance,
  ``--sysid``, and ``--home`` on the ground below its mission ``start``, all
  sending MAVLink to one GCS UDP port from their own sockets;
* ``px4-sih``: PX4 SITL with its SIH quadrotor (``px4``), one instance per
  vehicle, ``MAV_SYS_ID`` from the mission, home at its start, each sending
  on its offboard/API link (UDP 14540 + instance) to the GCS.

The real stacks are found from ``$ARDUCOPTER_SITL`` / ``$PX4_SITL``, else in
``../shared/sitl`` / ``../shared/px4`` beside this checkout (or the
workplace's ``/work/shared``); they are never copied into the project.
``StackNotFound`` says where it looked.

Instance numbers fix the ports a stack binds. Inside a private network
namespace (flights/netns.py) nothing else is there; outside one, instance
numbers are chosen whose ports (and PX4 lock files, which live in ``/tmp``
whatever the namespace) are free. The wind is the mission's
``environment.wind`` unless the command line overrides it: our simulator flies
it (with the rest of the environment block), ArduCopter SITL gets it as
SIM_WIND_* (``arducopter_wind``), PX4 SIH has no wind model (a warning says so).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from mission import geo
from mission.model import DEFAULT_REFERENCE, Mission, Vehicle, Wind

ROOT = Path(__file__).resolve().parent.parent
KINDS = ("sim", "arducopter-sitl", "px4-sih")
#: Seconds a stopped instance gets to exit after SIGTERM before it is killed.
STOP_GRACE = 5.0
#: PX4's offboard/API link sends to UDP 14540 + instance (14549 from instance 10 on).
PX4_API_PORT = 14540


def px4_api_port(instance: int) -> int:
    """The UDP port PX4 SITL instance ``instance``'s offboard/API link sends to."""
    return PX4_API_PORT + min(instance, 9)


class StackNotFound(FileNotFoundError):
    """A real flight stack's binary is not on this machine."""


def arducopter_wind(wind: Wind) -> dict[str, float]:
    """ArduCopter SITL's parameters for ``wind`` (none in still air): its speed, where it
    blows from (degrees), its gusts as SIM_WIND_TURB (ArduPilot scales that to the
    turbulence's standard deviation; it is filtered noise, not Dryden's slow gusts), and
    the same wind at every height (SIM_WIND_T 1: the default profile gives almost none
    near the ground)."""
    if wind.still:
        return {}
    return {
        "SIM_WIND_SPD": wind.speed,
        "SIM_WIND_DIR": float(np.degrees(wind.direction)),
        "SIM_WIND_TURB": wind.gusts,
        "SIM_WIND_T": 1,
    }


def _shared_candidates(env: str, *rel: str) -> list[Path]:
    out = [Path(os.environ[env])] if os.environ.get(env) else []
    out += [ROOT.parent.joinpath("shared", *rel), Path("/work/shared").joinpath(*rel)]
    return out


def find_arducopter() -> Path:
    """ArduCopter SITL: ``$ARDUCOPTER_SITL``, else ``../shared/sitl/arducopter``."""
    return _find("ArduCopter SITL", "ARDUCOPTER_SITL", ("sitl", "arducopter"))


def find_px4() -> Path:
    """PX4 SITL (SIH build): ``$PX4_SITL``, else ``../shared/px4/bin/px4``."""
    return _find("PX4 SITL", "PX4_SITL", ("px4", "bin", "px4"))


def _find(what: str, env: str, rel: tuple[str, ...]) -> Path:
    tried = _shared_candidates(env, *rel)
    for path in tried:
        if path.is_file() and os.access(path, os.X_OK):
            return path.resolve()
    raise StackNotFound(
        f"{what} not found: set ${env}, or put it at ../shared/{'/'.join(rel)} "
        f"(looked at {', '.join(str(p) for p in tried)})"
    )


def home_of(mission: Mission, vehicle: Vehicle) -> tuple[float, float, float]:
    """Where a real instance boots: lat, lon (deg), alt (m AMSL) on the ground below its start."""
    reference = mission.reference or DEFAULT_REFERENCE
    north, east = (vehicle.start[0], vehicle.start[1]) if vehicle.start else (0.0, 0.0)
    lat, lon, alt = geo.geodetic_of(reference, np.array([north, east, 0.0]))
    return float(lat), float(lon), float(alt)


def udp_port_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port on ``host`` that is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _px4_lock_free(instance: int) -> bool:
    """Whether PX4's ``/tmp/px4_lock-N`` (an fcntl lock held by a running instance) is free."""
    path = f"/tmp/px4_lock-{instance}"
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError:
        return False
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    else:
        fcntl.lockf(fd, fcntl.LOCK_UN)
        return True
    finally:
        os.close(fd)


def die_with_parent() -> None:
    """In a child: get SIGTERM when the launcher dies (Linux), and lead a new session."""
    os.setsid()
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


class Fleet:
    """The vehicles of a mission, started as processes; see the module docstring."""

    def __init__(
        self,
        mission: Mission,
        mission_path: str | Path,
        *,
        speedup: float = 1.0,
        workdir: str | Path,
        wind: Wind | None = None,
        private_network: bool = False,
        signing_key: Path | None = None,
    ) -> None:
        self.mission = mission
        #: our simulator's key file (real stacks get theirs over SETUP_SIGNING)
        self.signing_key = signing_key
        self.mission_path = str(mission_path)
        self.speedup = speedup
        self.workdir = Path(workdir)
        #: the command line's wind (None: the mission's), and the wind to fly
        self.wind_override = wind
        self.wind = wind if wind is not None else mission.environment.wind
        self.private_network = private_network
        self.procs: list[subprocess.Popen] = []
        self._launches: list[tuple[list[str], Path, Path, dict | None]] = []

    def start(self) -> list[str]:
        """Start every vehicle; returns the GCS links to listen on."""
        raise NotImplementedError

    def _spawn(
        self, args: list[str], cwd: Path, log: Path, env: dict | None = None, mode: str = "w"
    ):
        cwd.mkdir(parents=True, exist_ok=True)
        log.parent.mkdir(parents=True, exist_ok=True)
        out = open(log, mode)  # noqa: SIM115 (the child owns it)
        try:
            proc = subprocess.Popen(
                args, cwd=cwd, stdout=out, stderr=subprocess.STDOUT, env=env,
                preexec_fn=die_with_parent,
            )  # fmt: skip
        finally:
            out.close()
        self.procs.append(proc)
        self._launches.append((args, cwd, log, env))
        return proc

    def power_cycle(self, index: int) -> None:
        """Kill real instance ``index`` (the mission's vehicle order) and start it again
        as it was started: a power cycle of that vehicle's flight controller (SITL starts
        again on the ground at its home; its log goes on in the same file)."""
        if len(self._launches) != len(self.mission.vehicles):
            raise NotImplementedError("a power cycle needs one process per vehicle")
        proc = self.procs[index]
        _signal_group(proc, signal.SIGKILL)
        proc.wait()
        args, cwd, log, env = self._launches[index]
        self._spawn(args, cwd, log, env, mode="a")
        self.procs[index] = self.procs.pop()
        self._launches[index] = self._launches.pop()

    def exited(self) -> list[tuple[int, int]]:
        """(pid, status) of vehicle processes that have exited."""
        return [(p.pid, p.returncode) for p in self.procs if p.poll() is not None]

    def stop(self) -> None:
        """SIGTERM every process (its whole session), then SIGKILL what is left; waits."""
        for p in self.procs:
            if p.poll() is None:
                _signal_group(p, signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE
        for p in self.procs:
            try:
                p.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                _signal_group(p, signal.SIGKILL)
                p.wait()
            _signal_group(p, signal.SIGKILL)  # anything it left in its session


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)


class SimFleet(Fleet):
    """All of the mission's vehicles in one ``python -m vehicle_sim`` process."""

    def __init__(self, *args, flavour: str | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.flavour = flavour

    def start(self) -> list[str]:
        port = free_udp_port()
        args = [sys.executable, "-m", "vehicle_sim", "--mission", self.mission_path,
                "--speedup", f"{self.speedup:g}",
                "--connect", f"udpout:127.0.0.1:{port}"]  # fmt: skip
        if self.flavour:
            args += ["--flavour", self.flavour]
        if self.signing_key is not None:
            args += ["--signing-key", str(self.signing_key)]
        if self.wind_override is not None:
            w = self.wind_override
            args += ["--wind", f"{w.speed:g}", "--wind-dir", f"{np.degrees(w.direction):g}",
                     "--gusts", f"{w.gusts:g}"]  # fmt: skip
        path = os.pathsep.join(filter(None, (str(ROOT), os.environ.get("PYTHONPATH"))))
        env = dict(os.environ, PYTHONPATH=path)
        self._spawn(args, ROOT, self.workdir / "vehicles.log", env)
        return [f"udpin:127.0.0.1:{port}"]


class ArduCopterFleet(Fleet):
    """One ArduCopter SITL per mission vehicle, all sending to one GCS UDP port."""

    def start(self) -> list[str]:
        binary = find_arducopter()
        defaults = binary.parent / "copter.parm"
        port = 14550 if self.private_network else free_udp_port()
        instances = self._instances(len(self.mission.vehicles))
        extra = arducopter_wind(self.wind)
        for v, instance in zip(self.mission.vehicles, instances, strict=True):
            cwd = self.workdir / v.name
            cwd.mkdir(parents=True, exist_ok=True)
            parms = [str(defaults)] if defaults.is_file() else []
            if extra:
                (cwd / "environment.parm").write_text(
                    "".join(f"{k} {val:g}\n" for k, val in extra.items())
                )
                parms.append(str(cwd / "environment.parm"))
            lat, lon, alt = home_of(self.mission, v)
            args = [str(binary), "--model", "quad", "--speedup", f"{self.speedup:g}",
                    f"-I{instance}", "--sysid", str(v.sysid), "-w",
                    "--home", f"{lat:.8f},{lon:.8f},{alt:.3f},0",
                    "--serial0", f"udpclient:127.0.0.1:{port}"]  # fmt: skip
            args += ["--serial1", "none:1", "--serial2", "none:1"]  # serial3 is its GPS
            if parms:
                args += ["--defaults", ",".join(parms)]
            self._spawn(args, cwd, cwd / "arducopter.log")
        return [f"udpin:127.0.0.1:{port}"]

    def _instances(self, n: int) -> list[int]:
        """Instance numbers whose RC-input port (UDP 5501 + 10 N) is free."""
        if self.private_network:
            return list(range(n))
        out, k = [], 0
        while len(out) < n:
            if udp_port_free(5501 + 10 * k, "0.0.0.0"):
                out.append(k)
            k += 1
        return out


class Px4Fleet(Fleet):
    """One PX4 SIH instance per mission vehicle, each on its offboard/API link."""

    def start(self) -> list[str]:
        binary = find_px4()
        if not self.wind.still:
            print("fly: PX4 SIH has no wind model: the wind is not flown", file=sys.stderr)
        etc = binary.parent.parent / "etc"
        bindir = self._module_links(binary)
        instances = self._instances(len(self.mission.vehicles))
        ports = []
        for v, instance in zip(self.mission.vehicles, instances, strict=True):
            cwd = self.workdir / v.name
            if cwd.exists():
                shutil.rmtree(cwd)  # parameters start from the defaults every flight
            cwd.mkdir(parents=True)
            lat, lon, alt = home_of(self.mission, v)
            env = dict(os.environ)
            env.update(
                PATH=f"{bindir}{os.pathsep}{env.get('PATH', '')}",
                PX4_SYS_AUTOSTART="10040",
                PX4_SIM_MODEL="sihsim_quadx",
                PX4_HOME_LAT=f"{lat:.8f}",
                PX4_HOME_LON=f"{lon:.8f}",
                PX4_HOME_ALT=f"{alt:.3f}",
                PX4_SIM_SPEED_FACTOR=f"{self.speedup:g}",
                PX4_PARAM_MAV_SYS_ID=str(v.sysid),
                PX4_PARAM_SDLOG_BACKEND="0",  # no ulog: disk and CPU
            )
            self._spawn([str(binary), "-d", "-i", str(instance), str(etc)], cwd,
                        cwd / "px4.log", env)  # fmt: skip
            ports.append(px4_api_port(instance))
        return [f"udpin:127.0.0.1:{p}" for p in dict.fromkeys(ports)]

    def _module_links(self, binary: Path) -> Path:
        """A bin folder of ``px4-<module>`` links to the binary, which its start-up scripts call
        (a copy of the shared bin/ may hold them as plain files, not links)."""
        bindir = self.workdir / "px4-bin"
        bindir.mkdir(parents=True, exist_ok=True)
        for entry in binary.parent.iterdir():
            if not entry.name.startswith("px4-"):
                continue
            target = binary if entry.stat().st_size < 64 and not entry.suffix else entry
            link = bindir / entry.name
            if link.is_symlink() or link.exists():
                link.unlink()
            link.symlink_to(target)
        return bindir

    def _instances(self, n: int) -> list[int]:
        """Instance numbers with a free lock file and, outside a private network, free ports."""
        out, k = [], 0
        while len(out) < n:
            ok = _px4_lock_free(k)
            if ok and not self.private_network:
                ports = (14580 + k, 18570 + k, 14280 + k, 13030 + k, 19450 + k,
                         px4_api_port(k))  # fmt: skip
                ok = all(udp_port_free(p) for p in ports)
            if ok:
                out.append(k)
            k += 1
        return out


def make_fleet(kind: str, *args, flavour: str | None = None, **kwargs) -> Fleet:
    """A fleet of ``kind`` (one of KINDS)."""
    if kind == "sim":
        return SimFleet(*args, flavour=flavour, **kwargs)
    if kind == "arducopter-sitl":
        return ArduCopterFleet(*args, **kwargs)
    if kind == "px4-sih":
        return Px4Fleet(*args, **kwargs)
    raise ValueError(f"unknown vehicles {kind!r}: expected one of {', '.join(KINDS)}")
