"""``thex-sitl zenoh-router``: a Zenoh router on the companion computer, for PX4's documented
topology (PX4 and the controller both clients of one router, as ROS 2's rmw_zenoh does).

The router outlives both sides: PX4's zenoh-pico does not reconnect after its peer left, so
with the controller as that peer a controller restart needs a PX4 restart; with a router in
between, the controller restarts against the same PX4 (its subscriptions stay declared at the
router). zenohd does the same; this is eclipse-zenoh's router in the package we already need.
"""

from __future__ import annotations

import signal
import threading
from typing import Any

DEFAULT_LISTEN = "udp/127.0.0.1:7447"


def router_config(listen: list[str]) -> Any:
    import json

    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"router"')
    cfg.insert_json5("listen/endpoints", json.dumps(listen))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    # PX4's lockstep clock can run slower than the wall clock: a generous lease (zenoh_px4)
    cfg.insert_json5("transport/link/tx/lease", "60000")
    return cfg


def main(listen: list[str], quiet: bool = False) -> int:
    import zenoh

    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    try:
        session = zenoh.open(router_config(listen))
    except zenoh.ZError as exc:
        print(f"thex-sitl zenoh-router: error: cannot listen on {', '.join(listen)}: {exc}", flush=True)
        return 2
    if not quiet:
        print(f"[zenoh-router] {session.zid()} listening on {', '.join(listen)}", flush=True)
    done.wait()
    session.close()
    return 0
