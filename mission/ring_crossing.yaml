# Six followers on a 2.5 m ring 5 m behind a hovering leader, each with its slot at the
# opposite point of the ring (formation.reassign: false): all six fly at the ring's
# centre at once. The safety filter (formation.min_separation) keeps every two 0.7 m
# apart; followers stuck against each other back off from those numbered before them,
# so the ring opens one by one instead of closing in and stopping nose to nose. Then
# the leader flies north at 1.5 m/s.
name: ring_crossing
description: Six followers crossing through the centre of their ring to its opposite points.
end_action: hold

vehicles:
  - {name: leader,    sysid: 1, role: leader,                            start: [0, 0, -3]}
  - {name: follower1, sysid: 2, role: follower, slot: [-7.165, -1.25, 0], start: [-2.835, 1.25, -3]}
  - {name: follower2, sysid: 3, role: follower, slot: [-5.0, -2.5, 0],    start: [-5.0, 2.5, -3]}
  - {name: follower3, sysid: 4, role: follower, slot: [-2.835, -1.25, 0], start: [-7.165, 1.25, -3]}
  - {name: follower4, sysid: 5, role: follower, slot: [-2.835, 1.25, 0],  start: [-7.165, -1.25, -3]}
  - {name: follower5, sysid: 6, role: follower, slot: [-5.0, 2.5, 0],     start: [-5.0, -2.5, -3]}
  - {name: follower6, sysid: 7, role: follower, slot: [-7.165, 1.25, 0],  start: [-2.835, -1.25, -3]}

formation:
  min_spacing: 1.0
  reassign: false

leader:
  heading: 0     # deg, north
  segments:      # 36 s
    - {type: hold,     duration: 26}                       # the ring crosses and forms
    - {type: constant, duration: 10, velocity: [1.5, 0]}
