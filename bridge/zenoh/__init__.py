"""The Zenoh wire: the receivers' payload gate, the FT topic, ROS 2 (rmw_zenoh) naming and the
session configurations (bridge/zenoh/README.md)."""
