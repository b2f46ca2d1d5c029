# The seven-vehicle V of seven_vee.yaml whose leader reverses its course at 3 m/s:
# it brakes at 1 m/s² through a stop and flies back the way it came. Swinging the
# formation round the leader would drag every slot through the others; instead the
# frame flips at once when the leader is seen going the other way, the slots are
# handed to the nearest followers (formation.reassign, on by default), and each
# follower passes the leader on its own side. The safety filter stands by
# (formation.min_separation).
name: seven_vee_reversal
description: Leader and six followers in a V; 3 m/s north, a reversal, 3 m/s south, stop.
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
  segments:      # 46 s
    - {type: hold,       duration: 6}                                   # followers form up
    - {type: accelerate, duration: 6, forward: 0.5}                     # -> 3 m/s north
    - {type: constant,   duration: 6}
    - {type: accelerate, duration: 6, forward: -1.0, label: reversing}  # -> 3 m/s south
    - {type: constant,   duration: 8, label: reversed}
    - {type: accelerate, duration: 6, forward: -0.5}                    # -> 0
    - {type: hold,       duration: 8}
