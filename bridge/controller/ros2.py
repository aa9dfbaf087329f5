"""The controller's state as ROS 2 topics over rmw_zenoh (``controller --ros2-state NS``): the
ROS 2 naming of :mod:`bridge.zenoh.ros2` with the FT topic's ``WrenchStamped`` encoding
(:mod:`bridge.zenoh.ft`)."""

from __future__ import annotations

from typing import Any

from bridge.zenoh.ft import encode_wrench_stamped
from bridge.zenoh.ros2 import ROUTER_DEFAULT, WRENCH_STAMPED_HASH, liveliness_token, topic_key


class StatePublisher:
    """The controller's state as ROS 2 topics over rmw_zenoh, on a session of its own, a client
    of the Zenoh router the ROS 2 nodes use (rmw_zenoh's default: ``tcp/127.0.0.1:7447``; in a
    SITL the FT topic's listener takes that port, so give the router another, or move the FT
    topic with ``THEX_ZENOH_PORT``): ``<ns>/contact_wrench`` (the wrench the tip
    applies to the wall, measured, frame ``thex_contact`` = C) and ``<ns>/contact_wrench_ref``
    (its reference), both ``geometry_msgs/msg/WrenchStamped`` stamped on the autopilot's clock,
    each sample with rmw_zenoh's attachment; the ROS 2 graph sees them (liveliness tokens of
    node ``thex_controller``)."""

    TOPICS = ("contact_wrench", "contact_wrench_ref")
    FRAME = "thex_contact"

    def __init__(self, namespace: str, router: str = ROUTER_DEFAULT, domain: int = 0) -> None:
        import os

        import zenoh

        from bridge.px4.zenoh_px4 import session_config
        from bridge.zenoh.ros2 import RmwAttachment

        ns = "/" + namespace.strip("/")
        try:
            self.session = zenoh.open(session_config(router, "client"))
        except zenoh.ZError as exc:
            raise ValueError(
                f"--ros2-router {router}: no Zenoh router there (start zenohd, or "
                f"thex-sitl zenoh-router --listen {router}): {exc}"
            ) from None
        zid = str(self.session.zid())
        t = "geometry_msgs/msg/WrenchStamped"
        self.pubs: dict[str, tuple[Any, RmwAttachment]] = {}
        self.tokens = []
        for name in self.TOPICS:
            topic = f"{ns}/{name}".replace("//", "/")
            self.pubs[name] = (
                self.session.declare_publisher(topic_key(domain, topic, t, WRENCH_STAMPED_HASH)),
                RmwAttachment(os.urandom(16)),
            )
            self.tokens.append(
                self.session.liveliness().declare_token(
                    liveliness_token(domain, zid, "MP", "thex_controller", topic, t, WRENCH_STAMPED_HASH)
                )
            )

    def publish(self, name: str, t_s: float, wrench: Any) -> None:
        pub, att = self.pubs[name]
        pub.put(encode_wrench_stamped(t_s, wrench, self.FRAME), attachment=att.next())

    def close(self) -> None:
        self.session.close()  # undeclares the publishers and tokens
