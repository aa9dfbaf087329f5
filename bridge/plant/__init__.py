"""``thex-sitl plant``: the PX4-like autopilot emulator flying the core's simulated vehicle, and
the truth log the stacks' simulators share (bridge/plant/README.md)."""
