"""The MAVLink wire: dialect, codec (the only NED/FRD code), hot-path framing, signing, the link,
and the flight record of every frame (bridge/mavlink/README.md)."""
