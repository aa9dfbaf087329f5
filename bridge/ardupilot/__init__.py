"""ArduPilot as a flight stack: its JSON physics (``ardupilot-sim``), parameters and frame,
Lua command path."""
