"""thex-sitl: acceleration- and jerk-level QP controllers for tilted hexarotors in contact."""

__version__ = "0.1.0"
