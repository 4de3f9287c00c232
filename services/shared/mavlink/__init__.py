"""MAVLink pieces the gateway and the sim's autopilot endpoint both speak: the UDP link and
parser helpers, the message conversions to the bus frame convention, PX4's modes and parameters."""
