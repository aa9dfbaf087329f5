"""``thex-sitl controller`` and ``hil-check``: the core's controller flying over an autopilot's
link (bridge/controller/README.md)."""
