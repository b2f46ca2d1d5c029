# Seven quadrotors in a V: the leader at the point, three followers on each
# arm, 1.5 m apart along each axis (slot k = [-1.5 k, +-1.5 k, 0], forward/right
# in the leader's velocity frame). They start from a loose 2 m grid, all
# hovering at 3 m (down = -3, NED), and form up while the leader flies a short
# profile with one turn (about 40 s).
name: seven_vee
description: Leader and six followers in a V; straight, accelerate, 90 deg left turn, stop.
end_action: hold

vehicles:
  - {name: leader, sysid: 1, role: leader,                     start: [0, 0, -3]}
  - {name: left1,  sysid: 2, role: follower, slot: [-1.5, -1.5, 0], start: [-2, -2, -3]}
  - {name: right1, sysid: 3, role: follower, slot: [-1.5, 1.5, 0],  start: [-2, 2, -3]}
  - {name: left2,  sysid: 4, role: follower, slot: [-3.0, -3.0, 0], start: [-4, -4, -3]}
  - {name: right2, sysid: 5, role: follower, slot: [-3.0, 3.0, 0],  start: [-4, 0, -3]}
  - {name: left3,  sysid: 6, role: follower, slot: [-4.5, -4.5, 0], start: [-4, -2, -3]}
  - {name: right3, sysid: 7, role: follower, slot: [-4.5, 4.5, 0],  start: [-4, 2, -3]}

formation:
  min_spacing: 1.5

leader:
  heading: 0     # deg, north
  segments:      # 40 s
    - {type: hold,       duration: 5}                          # followers form up
    - {type: constant,   duration: 8, velocity: [1.5, 0]}
    - {type: accelerate, duration: 4, forward: 0.125}          # -> 2.0 m/s
    - {type: turn,       duration: 15, rate: -6}               # 90 deg left
    - {type: constant,   duration: 4}
    - {type: accelerate, duration: 4, forward: -0.5}           # -> 0
