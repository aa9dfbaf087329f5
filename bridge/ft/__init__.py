"""A real force/torque sensor on the FT topic.

- :mod:`bridge.ft.rdt`: the ATI Net F/T / Axia UDP RDT protocol (requests, 36-byte records) and
  the sensor's calibration (``netftapi2.xml``: counts per force / torque, units);
- :mod:`bridge.ft.driver`: the driver interface (:class:`~bridge.ft.driver.FtDriver`: open,
  read → :class:`~bridge.ft.driver.FtSample` with health, close) and the Net F/T driver;
- :mod:`bridge.ft.node`: ``thex-sitl ft-node``, driver → ``geometry_msgs/WrenchStamped`` on
  ``rt/thex/ft/wrench`` (the encoding :mod:`bridge.zenoh.ft` decodes), health and timing stats;
- :mod:`bridge.ft.rdt_emulator`: an RDT server on loopback (CSV, simulated wrench, or fed by the
  plant each period) with stalls, sequence gaps, saturation and status errors on demand, and a
  minimal ``netftapi2.xml`` over HTTP.
"""
