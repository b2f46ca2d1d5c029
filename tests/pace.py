"""How fast this machine lets live flights run: their speedups and wall-clock guards.

A live test flies real processes against the wall clock at a speedup K. Every
process then needs K times the CPU it needs at 1x: five ArduCopter SITL instances
take about 0.6 of a core at 1x on a slow day, so at 4x they need more than the two
cores a CI machine has. Once the stack cannot keep up, the vehicles' time falls
behind the ground station's (wall x K), every timeout in flight seconds shrinks to
1/K wall seconds, and a flight that is right fails as stale.

The speedups in the tests were chosen on the reference machine: a two-core CI VM
on which a million steps of a Python loop take ``REFERENCE_S`` s. On a machine S
times slower (a slower CPU, or a VM whose host steals its time), ``live(K)`` is
K / S, so each flight takes the same share of the machine as it did there, and
``stretch(t)`` is t x S for wall-clock guards (imports and start-ups slow down
too). The flights, their assertions and their figures are unchanged: a slow
machine flies them more slowly, never more leniently.

``FORMATION_GCS_SLOWNESS`` overrides the measurement (e.g. ``1`` to fly at the
written speedups anyway, ``4`` to try a slow machine's speeds on a fast one).
"""

from __future__ import annotations

import math
import os
import statistics
import time

#: Wall seconds for a million steps of ``_loop`` on the reference machine (the speedups
#: in the tests were chosen there; on that machine ten million take about 0.6 s).
REFERENCE_S = 0.060
#: Environment variable that sets the slowness instead of measuring it.
SLOWNESS_ENV = "FORMATION_GCS_SLOWNESS"


def _loop(steps: int) -> float:
    """Wall seconds for ``steps`` steps of a plain Python loop at module level (CPU and
    steal time alike): ``python3 -c`` of the same two lines is how the reference was
    taken (global names: about three times as slow as the same loop in a function)."""
    code = compile(f"s = 0\nfor i in range({steps}):\n    s += i\n", "<pace>", "exec")
    t = time.perf_counter()
    exec(code, {})
    return time.perf_counter() - t


def measure_slowness(samples: int = 7, steps: int = 200_000) -> float:
    """How many times slower than the reference machine this one runs Python now
    (the median of ``samples`` short runs, so one preempted run moves nothing); >= 1."""
    per_million = statistics.median(_loop(steps) for _ in range(samples)) * 1e6 / steps
    return max(1.0, per_million / REFERENCE_S)


def _slowness() -> float:
    given = os.environ.get(SLOWNESS_ENV)
    if given is None:
        return measure_slowness()
    try:
        value = float(given)
    except ValueError:
        raise ValueError(f"{SLOWNESS_ENV}={given!r} is not a number") from None
    if not 1.0 <= value < math.inf:
        raise ValueError(f"{SLOWNESS_ENV}={given!r} must be a finite number, at least 1")
    return value


#: This machine against the reference one (>= 1), measured once per test session; the
#: test helpers' own subprocesses (tests/stacks.py) inherit it rather than measure again.
SLOWNESS = _slowness()
os.environ[SLOWNESS_ENV] = repr(SLOWNESS)


def live(nominal: float, floor: float = 1.0) -> float:
    """The speedup to fly a test written for ``nominal`` x at here: nominal / SLOWNESS,
    two significant figures, never below ``floor`` (nor above ``nominal``)."""
    k = nominal / SLOWNESS
    k = float(f"{k:.2g}")
    return min(nominal, max(floor, k))


def stretch(seconds: float) -> float:
    """A wall-clock guard of ``seconds`` on the reference machine, for this one."""
    return seconds * SLOWNESS
