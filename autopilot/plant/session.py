"""One JSBSim FGFDMExec in a temporary folder, its messages routed into Python logging."""

from __future__ import annotations

import logging
import os
import re
import shutil
import tempfile
import threading
import weakref
import ctypes
from contextlib import contextmanager
from typing import Iterable, Iterator

import jsbsim

from autopilot.errors import ConfigError

#: What JSBSim's property manager takes as a node path: segments of letters, digits and
#: ._- (each with an optional [index]) between slashes.
_PROPERTY_NAME = re.compile(r"/?[A-Za-z0-9._-]+(\[[0-9]+\])?(/[A-Za-z0-9._-]+(\[[0-9]+\])?)*")
from autopilot.profile import AircraftProfile
from autopilot.plant import properties as jp

__all__ = ["JSBSimSession", "route_jsbsim_logging", "native_stdout_to_log", "DEFAULT_RATE_HZ"]

DEFAULT_RATE_HZ = 120.0
log = logging.getLogger("autopilot.jsbsim")
_routed = threading.local()


class _LoggingBackend(jsbsim.FGLogger):
    """JSBSim's logger backend that sends each record to the `autopilot.jsbsim` logger."""

    _LEVELS = {"BULK": logging.DEBUG, "DEBUG": logging.DEBUG, "INFO": logging.INFO,
               "WARN": logging.WARNING, "ERROR": logging.ERROR, "FATAL": logging.CRITICAL}

    def __init__(self) -> None:
        super().__init__()
        self._parts: list[str] = []
        self._level = logging.INFO

    def set_level(self, level) -> None:  # noqa: D102 - JSBSim's interface
        self._parts = []
        self._level = self._LEVELS.get(getattr(level, "name", "INFO"), logging.INFO)

    def file_location(self, filename: str, line: int) -> None:  # noqa: D102
        self._parts.append(f"{filename}:{line}: ")

    def message(self, message: str) -> None:  # noqa: D102
        self._parts.append(message)

    def format(self, fmt) -> None:  # noqa: D102 - colours mean nothing in a log
        pass

    def flush(self) -> None:  # noqa: D102
        text = "".join(self._parts).strip()
        self._parts = []
        if text:
            level = self._level
            # The c172x's <output> file is reopened at every run_ic and refused: expected,
            # since the harness logs to MCAP, so it is not an error worth showing.
            if "Output to this file is disabled" in text:
                level = logging.DEBUG
            log.log(level, "%s", text)


def route_jsbsim_logging() -> None:
    """Send JSBSim's banner and messages to logging instead of stdout (per thread, once)."""
    if getattr(_routed, "backend", None) is None:
        _routed.backend = _LoggingBackend()
        jsbsim.set_logger(_routed.backend)


_libc = ctypes.CDLL(None)


@contextmanager
def native_stdout_to_log(sink: list[str] | None = None) -> Iterator[list[str]]:
    """Capture what JSBSim's C++ writes straight to stdout and stderr (the trim's messages
    bypass its logger) and send it to logging, so that `--json` output stays parseable.

    Yields a list that receives the captured lines.
    """
    lines: list[str] = [] if sink is None else sink
    _libc.fflush(None)
    saved = [os.dup(1), os.dup(2)]
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 1)
        os.dup2(tmp.fileno(), 2)
        try:
            yield lines
        finally:
            _libc.fflush(None)
            for fd, old in zip((1, 2), saved):
                os.dup2(old, fd)
                os.close(old)
            tmp.seek(0)
            for line in tmp.read().decode("utf-8", "replace").splitlines():
                if line.strip():
                    lines.append(line.strip())
                    log.info("%s", line.strip())


def _remove_folder(path: str, pid: int) -> None:
    """Remove a session's folder, in the process that made it only: a forked child (a fork
    pool's worker) holds a copy of any session its parent had open, whose folder stays the
    parent's."""
    if os.getpid() == pid:
        shutil.rmtree(path, ignore_errors=True)


class JSBSimSession:
    """A stock JSBSim aircraft loaded into a fresh FGFDMExec that lives in its own folder.

    JSBSim writes files into the working directory (the c172x writes JSBout172B.csv even with
    output disabled), so the session's output path is a temporary folder removed on close.
    Never call load_model twice on one FGFDMExec (the process segfaults at exit): a session
    loads exactly once; make a new session for a new run.

    Parameters
    ----------
    profile : AircraftProfile
        Names the JSBSim model and the command properties.
    rate_hz : float
        Frame rate; JSBSim's dt is 1 / rate_hz.
    seed : int, optional
        Written to ``simulation/randomseed`` right after the model loads (the same point
        every time: when the seed is set changes the stream).
    """

    def __init__(self, profile: AircraftProfile, *, rate_hz: float = DEFAULT_RATE_HZ,
                 seed: int | None = None) -> None:
        route_jsbsim_logging()
        self.profile = profile
        self.rate_hz = float(rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        self.workdir = tempfile.mkdtemp(prefix="autopilot-jsbsim-")
        # The folder goes with the session: at close(), or once the session is garbage, or
        # at the process's exit for one never closed (only a SIGKILL can leave it).
        self._remove_workdir = weakref.finalize(self, _remove_folder, self.workdir, os.getpid())
        try:
            self._load(profile, seed)
        except BaseException:   # a Ctrl-C or SIGTERM while JSBSim loads: no folder left behind
            self._remove_workdir()
            raise

    def _load(self, profile: AircraftProfile, seed: int | None) -> None:
        fdm = jsbsim.FGFDMExec(None)
        fdm.set_debug_level(0)
        fdm.set_output_path(self.workdir)
        fdm.disable_output()
        # The c172x's own <output> opens its file relative to the process working folder;
        # switch there only while the model loads, so the user's folder stays clean.
        cwd = os.getcwd()
        try:
            os.chdir(self.workdir)
            ok = fdm.load_model(profile.model)
        finally:
            os.chdir(cwd)
        if not ok:
            raise ConfigError(f"{profile.path}: aircraft.model = {profile.model!r}: "
                              f"JSBSim has no such aircraft in {jsbsim.get_default_root_dir()}")
        fdm.disable_output()
        fdm.set_dt(self.dt_s)
        if seed is not None:
            fdm[jp.SIMULATION_RANDOMSEED] = int(seed) & 0x7FFFFFFF
        self.fdm = fdm
        commands = {"commands.elevator": profile.elevator_cmd,
                    "commands.throttle": profile.throttle_cmd,
                    "commands.pitch_trim": profile.pitch_trim_cmd,
                    "commands.aileron": profile.aileron_cmd,
                    "commands.rudder": profile.rudder_cmd}
        self.check_commands(commands, source=str(profile.path))
        if profile.mixture is not None:
            named = {name: key for key, name in commands.items()}
            if profile.mixture.command in named:
                raise ConfigError(f"{profile.path}: mixture.command = {profile.mixture.command!r}: "
                                  f"is also {named[profile.mixture.command]}; expected a property "
                                  "of its own for each command")
            # That the model leaves the command alone (an input, not an FCS output) is
            # checked where it is written, in trim().
            self.check_properties([profile.mixture.command], source=f"{profile.path}: mixture.command")

    def check_commands(self, commands: dict[str, str], *, source: str) -> None:
        """Raise ConfigError for a command property that would take a write and go nowhere.

        A command must be a leaf of the property tree that JSBSim lets us write ("RW" in its
        property catalog: a state such as velocities/u-fps is read-only and ignores writes)
        and an input of the flight control system, named ``fcs/...-cmd-norm`` as JSBSim's
        FCS inputs are (the RW ``fcs/...-pos-norm`` outputs are overwritten by the FCS every
        step). The name is checked rather than the effect of a test write: a write and a
        step before the trim would move the actuators' lag and hysteresis states, and the
        run would no longer be the same bit for bit.
        """
        seen: dict[str, str] = {}
        for key, name in commands.items():
            where = f"{source}: {key} = {name!r}"
            if name in seen:
                # Two controls on one property: one of them would be overwritten every frame.
                raise ConfigError(f"{where}: is also {seen[name]}; expected a property of its "
                                  "own for each command")
            seen[name] = key
            if not name or name.endswith("/") or name.startswith("/"):
                raise ConfigError(f"{where}: expected a JSBSim property such as "
                                  "'fcs/elevator-cmd-norm'")
            self.check_properties([name], source=where)
            listed = name.replace("[0]", "")     # the catalog names index 0 without it
            lines = self.fdm.query_property_catalog(listed).splitlines()
            entry = next((ln for ln in lines if ln.rsplit(" (", 1)[0] == listed), None)
            if entry is None:
                raise ConfigError(f"{where}: is a folder of the property tree, not a property; "
                                  "expected a command such as 'fcs/elevator-cmd-norm'")
            if not entry.endswith("(RW)"):
                raise ConfigError(f"{where}: is read-only in JSBSim model {self.profile.model!r} "
                                  "(a state or an output, writes to it are ignored); expected a "
                                  "command input such as 'fcs/elevator-cmd-norm'")
            if not (listed.startswith("fcs/") and listed.endswith("-cmd-norm")):
                raise ConfigError(f"{where}: is not a flight-control command input; expected a "
                                  "property named fcs/...-cmd-norm, such as 'fcs/throttle-cmd-norm'")

    def check_properties(self, names: Iterable[str], *, source: str) -> None:
        """Raise ConfigError for the first property the loaded model does not have.

        Writing a missing property silently creates it, so every name is checked once here.
        """
        pm = self.fdm.get_property_manager()
        for name in names:
            if not _PROPERTY_NAME.fullmatch(name):
                # JSBSim raises a RuntimeError for these rather than answering.
                raise ConfigError(f"{source}: {name!r} is not a property name; expected "
                                  "letters, digits and ._- between slashes, such as "
                                  "'fcs/elevator-cmd-norm'")
            if not pm.hasNode(name):
                raise ConfigError(f"{source}: property {name!r} does not exist in JSBSim model "
                                  f"{self.profile.model!r}")

    def node(self, name: str):
        """The property node for fast per-frame reads and writes (get/set_double_value)."""
        self.check_properties([name], source="property")
        return self.fdm.get_property_manager().get_node(name)

    def close(self) -> None:
        self.fdm = None
        self._remove_workdir()

    def __enter__(self) -> "JSBSimSession":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
