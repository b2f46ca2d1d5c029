# A small flight for the replay regression tests (tests/test_replay.py): a
# leader and two followers, 6 s straight then 6 s turning. Recorded by our own
# simulator with tests/data/make_short_flight.py.
name: short_flight
description: Leader and two followers, a straight leg and a turn.
end_action: hold

vehicles:
  - {name: leader,    sysid: 1, role: leader,                    start: [0, 0, -3]}
  - {name: follower1, sysid: 2, role: follower, slot: [-1, -1, 0], start: [-1, -2, -3]}
  - {name: follower2, sysid: 3, role: follower, slot: [-1, 1, 0],  start: [-2, 1, -3]}

leader:
  heading: 0
  segments:
    - {type: constant, duration: 6, velocity: [1.5, 0], label: uniform}
    - {type: turn,     duration: 6, rate: 15, ramp: 1, label: turn}
