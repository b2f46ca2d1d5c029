# The seven-vehicle V of seven_vee.yaml flying a figure-eight at 2 m/s: a full
# loop to the right (20 deg/s, radius 5.7 m), then one to the left. The inner
# slots pass within 1.2 m of the loop's centre, the outer ones fly at 3.6 m/s,
# and where the loops meet every slot's velocity swings across at once.
name: seven_vee_figure_eight
description: Leader and six followers in a V; a figure-eight at 2 m/s.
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
  segments:      # 54 s
    - {type: hold,       duration: 6}                                    # followers form up
    - {type: accelerate, duration: 4, forward: 0.5}                      # -> 2 m/s
    - {type: turn,       duration: 18, rate: 20, ramp: 1, label: right loop}
    - {type: turn,       duration: 18, rate: -20, ramp: 1, label: left loop}
    - {type: accelerate, duration: 4, forward: -0.5}                     # -> 0
    - {type: hold,       duration: 4}
