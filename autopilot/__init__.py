"""JSBSim autopilot harness: the dual LQR + fuzzy-PID longitudinal autopilot of the paper."""

from autopilot.errors import AutopilotError

__version__ = "0.1.0"

__all__ = ["AutopilotError", "__version__"]
