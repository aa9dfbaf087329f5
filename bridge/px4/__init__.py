"""PX4 in the loop: the plant as PX4's simulator (``simulator``), the tilted-hexarotor airframe
(``airframe``), uORB CDR encodings (``cdr``) and the controller's path into a real PX4 over PX4's
Zenoh bridge (``zenoh_px4``). See ``sitl_models/px4/README.md``."""
