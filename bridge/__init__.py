"""MAVLink / Zenoh bridge of thex-sitl: the wire contract (``thex.xml``), the codec, the
PX4-like plant process, the controller process, the demo and the hardware-in-the-loop checks.

``MAVLINK20=1`` is set here, before anything imports pymavlink, so every frame is MAVLink 2.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"
