"""Simulated quadrotors that speak MAVLink like ArduPilot or PX4.

Layers, bottom up: ``physics`` (the paper's model, batched over N vehicles),
``control`` (the inner double-loop PID), ``autopilot`` (modes and setpoint
handling per flavour), ``endpoint`` (MAVLink on a socket), ``simulator``
(ties them together on one clock).
"""
