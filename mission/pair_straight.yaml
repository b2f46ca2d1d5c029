# Two vehicles flying north at 2 m/s for a minute: the smallest flight the real-stack
# tests use to kill the GCS mid-formation and watch what the vehicles do by themselves.
name: pair_straight
description: A leader and one follower flying north at 2 m/s.
end_action: hold
vehicles:
  - {name: leader,   sysid: 1, role: leader,                      start: [0, 0, -3]}
  - {name: follower, sysid: 2, role: follower, slot: [-2, -1, 0], start: [-2, -1, -3]}
leader:
  segments:
    - {type: constant, duration: 60, velocity: [2.0, 0], label: uniform}
