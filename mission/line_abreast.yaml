# Five quadrotors side by side (line abreast): slots [0, +-2, 0] and
# [0, +-4, 0] (forward, right, down in the leader's velocity frame), so in a
# turn the outer wingmen fly much faster than the inner ones (paper Fig. 11).
# About 40 s.
name: line_abreast
description: Leader with two wingmen on each side, 2 m apart; straight, right turn, straight.
end_action: land

vehicles:
  - {name: leader, sysid: 1, role: leader,                  start: [0, 0, -3]}
  - {name: left1,  sysid: 2, role: follower, slot: [0, -2, 0], start: [-2, -2, -3]}
  - {name: right1, sysid: 3, role: follower, slot: [0, 2, 0],  start: [-2, 2, -3]}
  - {name: left2,  sysid: 4, role: follower, slot: [0, -4, 0], start: [-2, -4, -3]}
  - {name: right2, sysid: 5, role: follower, slot: [0, 4, 0],  start: [-2, 4, -3]}

leader:
  heading: 0
  segments:      # 40 s
    - {type: hold,     duration: 6}
    - {type: constant, duration: 10, velocity: [1.5, 0]}
    - {type: turn,     duration: 12, radius: 12, direction: right}  # 1.5 m/s on a 12 m circle: ~86 deg
    - {type: constant, duration: 8}
    - {type: accelerate, duration: 4, forward: -0.375}              # -> 0
