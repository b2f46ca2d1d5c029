# Five PX4 SITL vehicles (Gazebo multi-vehicle) in the Table 3 formation, with
# the leader flown by someone else (external); the GCS flies the four
# followers in OFFBOARD.
#
# Start them from the PX4-Autopilot tree after `make px4_sitl`, one terminal
# each. Instance i gets MAV_SYS_ID i + 1 and sends its offboard-API MAVLink
# stream to UDP port 14540 + i; PX4_GZ_MODEL_POSE spawns it at its Table 3
# start, given as "x,y" in Gazebo's world frame (ENU: x = east, y = north).
# The first instance starts Gazebo, the others join it (PX4_GZ_STANDALONE=1):
#
#   PX4_SYS_AUTOSTART=4001 PX4_SIM_MODEL=gz_x500 PX4_GZ_MODEL_POSE="0,0" ./build/px4_sitl_default/bin/px4 -i 0
#   PX4_GZ_STANDALONE=1 PX4_SYS_AUTOSTART=4001 PX4_SIM_MODEL=gz_x500 PX4_GZ_MODEL_POSE="-2,3"  ./build/px4_sitl_default/bin/px4 -i 1
#   PX4_GZ_STANDALONE=1 PX4_SYS_AUTOSTART=4001 PX4_SIM_MODEL=gz_x500 PX4_GZ_MODEL_POSE="-1,-2" ./build/px4_sitl_default/bin/px4 -i 2
#   PX4_GZ_STANDALONE=1 PX4_SYS_AUTOSTART=4001 PX4_SIM_MODEL=gz_x500 PX4_GZ_MODEL_POSE="-2,-1" ./build/px4_sitl_default/bin/px4 -i 3
#   PX4_GZ_STANDALONE=1 PX4_SYS_AUTOSTART=4001 PX4_SIM_MODEL=gz_x500 PX4_GZ_MODEL_POSE="-1,-4" ./build/px4_sitl_default/bin/px4 -i 4
#
# (north, east = leader 0,0; follower1 3,-2; follower2 -2,-1; follower3 -1,-2;
# follower4 -4,-1 m. With Gazebo Classic, Tools/simulation/gazebo-classic/
# sitl_multiple_run.sh -n 5 starts them; then set the starts below to where it
# spawns the vehicles.) Then the GCS needs only:
#
#   python -m gcs mission/px4_sitl_external.yaml
#
# It listens on 14540..14544 (one port per vehicle), streams setpoints for a
# second before switching each follower to OFFBOARD (PX4 refuses otherwise),
# holds the formation for 120 s, then leaves every vehicle holding.
name: px4_sitl_external
description: Table 3 formation on five PX4 SITL vehicles; the leader is flown externally.
duration: 120
end_action: hold

vehicles:
  - {name: leader,    sysid: 1, role: leader,                      start: [0, 0, -3],   flavour: px4, connection: "udpin:127.0.0.1:14540"}
  - {name: follower1, sysid: 2, role: follower, slot: [-1, -1, 0], start: [3, -2, -3],  flavour: px4, connection: "udpin:127.0.0.1:14541"}
  - {name: follower2, sysid: 3, role: follower, slot: [-2, -2, 0], start: [-2, -1, -3], flavour: px4, connection: "udpin:127.0.0.1:14542"}
  - {name: follower3, sysid: 4, role: follower, slot: [-1, 1, 0],  start: [-1, -2, -3], flavour: px4, connection: "udpin:127.0.0.1:14543"}
  - {name: follower4, sysid: 5, role: follower, slot: [-2, 2, 0],  start: [-4, -1, -3], flavour: px4, connection: "udpin:127.0.0.1:14544"}

leader:
  mode: external
