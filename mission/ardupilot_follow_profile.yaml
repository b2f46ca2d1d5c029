# ArduCopter's Follow mode, flown by its own test profile, against this GCS's law: the
# same five vehicles, starts and slots as the paper's Table 3 (paper_table3.yaml), the
# leader flying
#
#   hover 5 s; 0.5 m/s² to 2 m/s north; an east component to 1 m/s (0.5 m/s²);
#   a right turn at 0.2 rad/s for 30 s; a stop at 0.5 m/s²; hover.
#
# The README compares the figures with ArduPilot Follow's on the same vehicles
# (tests/test_real_stacks.py flies it on real ArduCopter SITL).
name: ardupilot_follow_profile
description: >-
  The paper's five quadrotors and slots on ArduCopter Follow mode's test profile: hover,
  accelerate north, add an east component, a 0.2 rad/s right turn for 30 s, stop.
end_action: hold

vehicles:
  - {name: leader,    sysid: 1, role: leader,                   start: [0, 0, -3]}
  - {name: follower1, sysid: 2, role: follower, slot: [-1, -1, 0], start: [3, -2, -3]}
  - {name: follower2, sysid: 3, role: follower, slot: [-2, -2, 0], start: [-2, -1, -3]}
  - {name: follower3, sysid: 4, role: follower, slot: [-1, 1, 0],  start: [-1, -2, -3]}
  - {name: follower4, sysid: 5, role: follower, slot: [-2, 2, 0],  start: [-4, -1, -3]}

formation:
  min_spacing: 1.0
  reassign: false  # the paper's vehicles in their Table 3 slots

leader:
  mode: scripted
  heading: 0
  segments:                                                     # 55 s in all
    - {type: hold,       duration: 5,                   label: hover}
    - {type: accelerate, duration: 4,  forward: 0.5,    label: straight}   # -> 2 m/s north
    - {type: accelerate, duration: 2,  right: 0.5,      label: straight}   # east -> 1 m/s
    - {type: turn,       duration: 30, rate: 11.459156, label: turn}       # 0.2 rad/s right
    - {type: accelerate, duration: 4.472136, forward: -0.5, label: stop}   # 2.24 m/s -> 0
    - {type: hold,       duration: 5,                   label: stop}
