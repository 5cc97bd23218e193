"""JSBSim autopilot harness: the dual LQR + fuzzy-PID longitudinal autopilot of the paper."""

from autopilot.errors import AutopilotError

__version__ = "0.1.0"

__all__ = ["AutopilotError", "__version__"]

import logging as _logging

# A library does not print: JSBSim's messages reach logging; the CLI decides what to show.
_logging.getLogger("autopilot").addHandler(_logging.NullHandler())
