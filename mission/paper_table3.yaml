# The paper's formation test (sec. 4.2): five quadrotors, Table 3, leader profile of Fig. 9.
#
# Table 3 reading (see /work/shared/DESIGN.md, "Table 3 reading"). The paper's
# (x0, y0) and (dx, dy) are in an east/north plot frame with the leader flying
# north, and the intended shape is a V behind the leader. Here they are written
# in this project's frames:
#
#   start: [north, east, down] m in the common NED frame: the hover point after
#          takeoff (3 m up is down = -3); each vehicle takes off from the ground
#          below it.
#   slot:  [forward, right, down] m in the leader's velocity frame: forward along
#          the leader's ground course. [-1, -1, 0] is 1 m behind and 1 m left.
#
#   vehicle      start N, E, D     slot fwd, right, down
#   leader        0,  0, -3         -
#   follower1     3, -2, -3        -1, -1, 0
#   follower2    -2, -1, -3        -2, -2, 0
#   follower3    -1, -2, -3        -1,  1, 0
#   follower4    -4, -1, -3        -2,  2, 0
#
# Followers start out of formation (follower1 even ahead of the leader); the
# paper reports the formation formed in about 7 s.
name: paper_table3
description: >-
  Five quadrotors in a V behind the leader (paper Table 3); the leader flies
  uniform, accelerated (forward and lateral) and turning motion (paper Fig. 9).
end_action: hold

vehicles:
  - {name: leader,    sysid: 1, role: leader,                   start: [0, 0, -3]}
  - {name: follower1, sysid: 2, role: follower, slot: [-1, -1, 0], start: [3, -2, -3]}
  - {name: follower2, sysid: 3, role: follower, slot: [-2, -2, 0], start: [-2, -1, -3]}
  - {name: follower3, sysid: 4, role: follower, slot: [-1, 1, 0],  start: [-1, -2, -3]}
  - {name: follower4, sysid: 5, role: follower, slot: [-2, 2, 0],  start: [-4, -1, -3]}

formation:
  # Gains, limits and course thresholds are model.py's defaults.
  min_spacing: 1.0
  # Table 3 gives each follower its slot, and the paper's forming is measured with it
  # (the nearest-follower assignment would swap follower2 and follower3).
  reassign: false

leader:
  mode: scripted
  heading: 0            # deg: the leader sets off north
  # Each segment's (forward, right) is in the course frame at the segment's start.
  # The turn's rate rises over its first 1.5 s and falls over its last 1.5 s
  # (a real leader cannot step its course rate): 12 deg/s x (16.5 - 1.5) s = 180 deg.
  # Total 63.5 s.
  segments:
    - {type: constant,   duration: 12, velocity: [1.5, 0], label: uniform}             # 1.5 m/s north
    - {type: accelerate, duration: 6,  forward: 0.15,      label: accelerate forward}  # -> 2.4 m/s
    - {type: constant,   duration: 6,                      label: uniform}
    - {type: accelerate, duration: 5,  right: 0.2,         label: accelerate lateral}  # -> (2.4, 1.0), 2.6 m/s
    - {type: constant,   duration: 5,                      label: uniform}
    - {type: turn,       duration: 16.5, rate: 12, ramp: 1.5, label: turn}            # 180 deg right
    - {type: constant,   duration: 4,                      label: uniform}
    - {type: accelerate, duration: 5,  forward: -0.52,     label: decelerate}          # -> 0
    - {type: hold,       duration: 4,                      label: hold}
