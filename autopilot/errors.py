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
    "STOP_SIGNALS",
    "signals_interrupt",
]

import contextlib
import signal
import threading
from collections.abc import Iterator

#: The signals that stop a command as Ctrl-C does: SIGTERM (a batch system, `kill`) and
#: SIGHUP (the terminal or the ssh session closed). Each unwinds through the run, which logs
#: how it ended; the writer holds them, with SIGINT, across a chunk or the footer.
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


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
    """SIGTERM or SIGHUP, raised by the command line's handler so that a run stops like a
    Ctrl-C: the frame loop logs how it ended and the writer finishes the log."""

    def __init__(self, signal_name: str = "SIGTERM") -> None:
        super().__init__()
        self.signal_name = signal_name


@contextlib.contextmanager
def signals_interrupt() -> Iterator[None]:
    """Within the block, each of STOP_SIGNALS raises `Terminated` with its name (main thread
    only; elsewhere nothing changes). The handlers found are put back after it."""
    def _raise(signum, frame) -> None:
        raise Terminated(signal.Signals(signum).name)

    old = {}
    if threading.current_thread() is threading.main_thread():
        old = {sig: signal.signal(sig, _raise) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def interruption(exc: BaseException) -> str:
    """The signal behind a KeyboardInterrupt: its name for `Terminated`, else ``"SIGINT"``."""
    return getattr(exc, "signal_name", "SIGINT")
