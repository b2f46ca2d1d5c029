# One quadrotor, no followers: the paper's sec. 4.1 single-vehicle tracking
# test. It starts hovering at 3 m (down = -3, NED) and tracks a horizontal
# path of straight legs joined by 90 deg turns flown at a few deg/s (about 40 s);
# the paper notes the height barely changes in the turns.
name: single_vehicle
description: Single quadrotor trajectory tracking (paper sec. 4.1, Fig. 7).
end_action: hold

vehicles:
  - {name: leader, sysid: 1, role: leader, start: [0, 0, -3]}

leader:
  heading: 0
  segments:      # 42 s; starts from hover, so it accelerates into the path
    - {type: accelerate, duration: 2, forward: 0.5, label: straight}   # 0 -> 1 m/s
    - {type: constant,   duration: 7, label: straight}
    - {type: turn,       duration: 11, rate: 9, ramp: 1}               # 90 deg right: now east
    - {type: constant,   duration: 6, label: straight}
    - {type: turn,       duration: 11, rate: -9, ramp: 1}              # 90 deg left: north again
    - {type: constant,   duration: 3, label: straight}
    - {type: accelerate, duration: 2, forward: -0.5, label: straight}  # -> 0
