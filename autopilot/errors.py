"""The package's exceptions: one root, each also a builtin so callers can catch either."""

__all__ = [
    "AutopilotError",
    "ConfigError",
    "TrimError",
    "EstimatorError",
    "LogError",
    "CampaignError",
    "Terminated",
    "interruption",
]


class AutopilotError(Exception):
    """Root of every error this package raises on purpose."""


class ConfigError(AutopilotError, ValueError):
    """A profile, scenario, campaign file or command-line value is wrong.

    The message names the file, the key, the value and what was expected.
    """


class TrimError(AutopilotError, RuntimeError):
    """JSBSim could not trim at the requested operating point."""


class EstimatorError(AutopilotError, ValueError):
    """An estimator was given inputs it cannot use (non-PD covariance, NaN, shapes)."""


class LogError(AutopilotError, ValueError):
    """An MCAP log is missing, unreadable, truncated beyond use or from another tool."""


class CampaignError(AutopilotError, RuntimeError):
    """A campaign cannot run (bad directory, cluster unreachable)."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised by the command line's handler so that a run stops like a Ctrl-C:
    the frame loop logs how it ended and the writer finishes the log."""

    signal_name = "SIGTERM"


def interruption(exc: BaseException) -> str:
    """The signal behind a KeyboardInterrupt: ``"SIGTERM"`` for `Terminated`, else ``"SIGINT"``."""
    return getattr(exc, "signal_name", "SIGINT")
