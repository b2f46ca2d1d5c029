"""Mission files (YAML), their loader and validator, and what the simulator and GCS share.

``mission.loader.load_mission`` reads and validates a file; ``mission.model``
holds the validated types; ``mission.geo`` the frames; ``mission.wire`` the
MAVLink framing both sides use.
"""
