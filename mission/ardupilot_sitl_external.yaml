# Five real ArduCopter SITL instances in the Table 3 formation, with the
# leader flown by someone else (external: a pilot, a MAVProxy/QGC mission, a
# script). The GCS only watches the leader and flies the four followers.
#
# Start the instances from the ArduPilot source tree, one terminal each (or
# in the background). -I N puts instance N's MAVLink TCP port at
# 5760 + 10 N; --sysid gives each its own system id; --custom-location
# (lat,lon,alt AMSL,heading) puts each home at its Table 3 start around the
# reference below (ArduPilot's default CMAC location):
#
#   sim_vehicle.py -v ArduCopter -I0 --sysid 1 --no-mavproxy --custom-location=-35.36326200,149.16523700,584.09,0
#   sim_vehicle.py -v ArduCopter -I1 --sysid 2 --no-mavproxy --custom-location=-35.36323496,149.16521500,584.09,0
#   sim_vehicle.py -v ArduCopter -I2 --sysid 3 --no-mavproxy --custom-location=-35.36328002,149.16522600,584.09,0
#   sim_vehicle.py -v ArduCopter -I3 --sysid 4 --no-mavproxy --custom-location=-35.36327101,149.16521500,584.09,0
#   sim_vehicle.py -v ArduCopter -I4 --sysid 5 --no-mavproxy --custom-location=-35.36329805,149.16522600,584.09,0
#
# (homes at north, east = leader 0,0; follower1 3,-2; follower2 -2,-1;
# follower3 -1,-2; follower4 -4,-1 m.) Then the GCS needs only:
#
#   python -m gcs mission/ardupilot_sitl_external.yaml
#
# It connects out to each instance (tcp:), waits for the position estimates
# (about 40 s after boot), arms and takes the followers off to 3 m, holds the
# formation for 120 s, then leaves every vehicle holding. Every instance's
# LOCAL_POSITION_NED is relative to its own home; the GCS puts them in one
# frame from their GPS_GLOBAL_ORIGIN / HOME_POSITION.
name: ardupilot_sitl_external
description: Table 3 formation on five ArduCopter SITL instances; the leader is flown externally.
duration: 120
end_action: hold
reference: {lat: -35.363262, lon: 149.165237, alt: 584.09}

vehicles:
  - {name: leader,    sysid: 1, role: leader,                      start: [0, 0, -3],   connection: "tcp:127.0.0.1:5760"}
  - {name: follower1, sysid: 2, role: follower, slot: [-1, -1, 0], start: [3, -2, -3],  connection: "tcp:127.0.0.1:5770"}
  - {name: follower2, sysid: 3, role: follower, slot: [-2, -2, 0], start: [-2, -1, -3], connection: "tcp:127.0.0.1:5780"}
  - {name: follower3, sysid: 4, role: follower, slot: [-1, 1, 0],  start: [-1, -2, -3], connection: "tcp:127.0.0.1:5790"}
  - {name: follower4, sysid: 5, role: follower, slot: [-2, 2, 0],  start: [-4, -1, -3], connection: "tcp:127.0.0.1:5800"}

leader:
  mode: external
