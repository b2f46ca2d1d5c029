# The paper's V (Table 3 slots) with every follower started on the far side of
# the leader from its slot, and its slot kept (formation.reassign: false): the
# two inner followers fly at each other head on along the line 1 m behind the
# leader, and so do the two outer ones 2.25 m behind it. The safety filter
# (formation.min_separation) keeps every two of the five 0.7 m apart: each
# sidesteps to its right and they pass. Then the leader flies north at 1.5 m/s.
name: paper_crossing
description: The paper's V formed by followers that must cross each other to reach their slots.
end_action: hold

vehicles:
  - {name: leader,    sysid: 1, role: leader,                   start: [0, 0, -3]}
  - {name: follower1, sysid: 2, role: follower, slot: [-1, -1, 0], start: [-1, 2, -3]}
  - {name: follower2, sysid: 3, role: follower, slot: [-2, -2, 0], start: [-2.5, 3.5, -3]}
  - {name: follower3, sysid: 4, role: follower, slot: [-1, 1, 0],  start: [-1, -2, -3]}
  - {name: follower4, sysid: 5, role: follower, slot: [-2, 2, 0],  start: [-2.5, -3.5, -3]}

formation:
  min_spacing: 1.0
  reassign: false

leader:
  heading: 0     # deg, north
  segments:      # 26 s
    - {type: hold,     duration: 16}                       # the followers cross and form
    - {type: constant, duration: 10, velocity: [1.5, 0]}
