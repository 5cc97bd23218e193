"""Figures of a run and of a controller comparison, like the paper's Fig. 7-16, as PNG files.

The figures are drawn on ``matplotlib.figure.Figure`` with the Agg canvas and never through
``pyplot``: no screen is needed and no global figure registry grows (or leaks memory) over
a campaign of thousands of runs. The functions take arrays, not files, so both
``autopilot run`` and ``autopilot replay`` call them.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import ArrayLike, NDArray

from autopilot.errors import ConfigError, LogError
from autopilot.outputs import OutputFile

__all__ = [
    "REQUIRED_FIELDS",
    "run_figure",
    "compare_figure",
    "plot_run",
    "plot_compare",
]


@dataclass(frozen=True)
class _Line:
    """One line of a panel: a field (or other names it may go by), scale, label, style."""

    field: str
    label: str
    scale: float = 1.0
    style: str = "-"
    optional: bool = False
    aliases: tuple[str, ...] = ()


def _estimate(field: str, label: str, style: str, scale: float = 1.0) -> _Line:
    """An optional estimate line: ``theta_hat_rad``, or the field under an estimate topic."""
    stem, _, unit = field.partition("_")
    return _Line(
        f"{stem}_hat_{unit}", label, scale=scale, style=style, optional=True,
        aliases=(f"/estimate/{field}", f"estimate/{field}"),
    )


def _measured(field: str, label: str, style: str, scale: float = 1.0) -> _Line:
    """An optional measurement line: ``theta_meas_rad``, or under a measurement topic."""
    stem, _, unit = field.partition("_")
    return _Line(
        f"{stem}_meas_{unit}", label, scale=scale, style=style, optional=True,
        aliases=(f"/measurement/{field}", f"measurement/{field}"),
    )


@dataclass(frozen=True)
class _Panel:
    ylabel: str
    lines: tuple[_Line, ...]


_DEG = 180.0 / math.pi

# The panels of the paper's figures, top to bottom: airspeed (Fig. 7, 9, 11, 13, 14),
# altitude (Fig. 8, 10, 12, 15), pitch (Fig. 16-18; the paper's "roll" of section 5.5 is
# pitch), then the two commands. Optional lines (estimate, measurement) are drawn when the
# frames carry them, as ``theta_hat_rad`` / ``theta_meas_rad`` or under the log's topic
# names (``/estimate/theta_rad``, ``/measurement/theta_rad``).
_PANELS: tuple[_Panel, ...] = (
    _Panel(
        "airspeed [ft/s]",
        (
            _Line("vt_fps", "vt"),
            _Line("vt_ref_fps", "vt ref", style="--"),
            _Line("vt_shaped_fps", "vt shaped", style=":", optional=True),
            _estimate("vt_fps", "vt estimate", ":"),
        ),
    ),
    _Panel(
        "altitude [ft]",
        (
            _Line("h_ft", "h"),
            _Line("h_ref_ft", "h ref", style="--"),
            _Line("h_shaped_ft", "h shaped", style=":", optional=True),
            _estimate("h_ft", "h estimate", ":"),
        ),
    ),
    _Panel(
        "pitch angle [deg]",
        (
            _Line("theta_rad", "theta", scale=_DEG),
            _measured("theta_rad", "theta measured", "-", scale=_DEG),
            _estimate("theta_rad", "theta estimate", "--", scale=_DEG),
        ),
    ),
    _Panel("elevator [-]", (_Line("elevator", "elevator"),)),
    _Panel("throttle [-]", (_Line("throttle", "throttle"),)),
    # The whole aircraft (issue 9): optional, so that logs from before it still plot.
    _Panel(
        "bank angle [deg]",
        (
            _Line("phi_rad", "phi", scale=_DEG, optional=True),
            _Line("phi_ref_rad", "phi demand", scale=_DEG, style="--", optional=True),
        ),
    ),
    _Panel("load factor [g]", (_Line("nz_g", "nz", optional=True),)),
)

#: Fields a frame mapping must carry to be plotted.
REQUIRED_FIELDS: tuple[str, ...] = ("t_s",) + tuple(
    ln.field for p in _PANELS for ln in p.lines if not ln.optional
)


def _checked(frames: Mapping[str, ArrayLike], *, which: str) -> dict[str, NDArray]:
    """The plotted fields as 1-D float arrays of one length; LogError naming what is wrong."""
    missing = [f for f in REQUIRED_FIELDS if f not in frames]
    if missing:
        raise LogError(
            f"{which} is missing field(s) {missing}; expected {list(REQUIRED_FIELDS)} "
            f"(found {sorted(frames)})"
        )
    out: dict[str, NDArray] = {"t_s": np.asarray(frames["t_s"], dtype=float)}
    given = {"t_s": "t_s"}  # canonical name -> the name in frames, for messages
    for line in (ln for p in _PANELS for ln in p.lines):
        name = next((f for f in (line.field, *line.aliases) if f in frames), None)
        if name is None:
            continue
        a = np.asarray(frames[name], dtype=float)
        if a.ndim != 1:
            raise LogError(f"{which} field {name!r} must be 1-D; found shape {a.shape}")
        out[line.field] = a  # keyed by the canonical name whatever the frames call it
        given[line.field] = name
    if out["t_s"].ndim != 1:
        raise LogError(f"{which} field 't_s' must be 1-D; found shape {out['t_s'].shape}")
    n = out["t_s"].size
    if n < 2:
        raise LogError(f"{which} has {n} samples; expected at least 2 to plot")
    bad = {given[k]: a.size for k, a in out.items() if a.size != n}
    if bad:
        raise LogError(
            f"{which} fields must have {n} samples like t_s; found {bad}"
        )
    return out


def _new_figure(figsize_in: tuple[float, float], dpi: float) -> tuple[Figure, list]:
    fig = Figure(figsize=figsize_in, dpi=dpi)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(_PANELS), 1, sharex=True)
    # A fixed layout: constrained/tight layout costs more than drawing 7200-point lines.
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.06, top=0.94, hspace=0.12)
    for ax, panel in zip(axes, _PANELS):
        ax.set_ylabel(panel.ylabel)
        ax.grid(True, linewidth=0.4, alpha=0.6)
    axes[-1].set_xlabel("time [s]")
    return fig, list(axes)


def run_figure(
    frames: Mapping[str, ArrayLike],
    *,
    title: str,
    figsize_in: tuple[float, float] = (8.0, 13.0),
    dpi: float = 100.0,
) -> Figure:
    """Draw one run as stacked panels: airspeed, altitude, pitch, elevator, throttle.

    Parameters
    ----------
    frames : Mapping[str, (n,) array_like]
        Logged fields by name; ``REQUIRED_FIELDS`` must be present. Optional
        ``vt_hat_fps``, ``h_hat_ft``, ``theta_hat_rad`` (estimates) and ``theta_meas_rad``
        (the noisy measurement) add lines when present.
    title : str
        Figure title.
    figsize_in : (float, float)
        Width and height, inches.
    dpi : float
        Dots per inch; the PNG is ``figsize_in * dpi`` pixels.

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    LogError
        If a required field is missing or the fields differ in length.
    """
    data = _checked(frames, which="frames")
    fig, axes = _new_figure(figsize_in, dpi)
    t = data["t_s"]
    for ax, panel in zip(axes, _PANELS):
        for k, line in enumerate(panel.lines):
            if line.field not in data:
                continue
            # Truth on top: a noisy measurement or estimate must not hide it (Fig. 17).
            ax.plot(
                t,
                data[line.field] * line.scale,
                line.style,
                color=f"C{k}",
                linewidth=1.0,
                label=line.label,
                zorder=1.5 if line.optional else 2.0,
                alpha=0.8 if line.optional else 1.0,
            )
        if len(ax.lines) > 1:
            ax.legend(loc="best", fontsize="small")
    axes[-1].set_xlim(t[0], t[-1])
    fig.suptitle(title)
    return fig


def compare_figure(
    runs: Sequence[Mapping[str, ArrayLike]],
    *,
    labels: Sequence[str],
    title: str = "controller comparison",
    figsize_in: tuple[float, float] = (8.0, 13.0),
    dpi: float = 100.0,
) -> Figure:
    """Overlay several runs on the same panels, as the paper's Fig. 13-15 compare controllers.

    Each run's signals are drawn in one colour; references are drawn dashed in black, once
    for each distinct reference.

    Parameters
    ----------
    runs : Sequence[Mapping[str, (n_i,) array_like]]
        One frame mapping per run (lengths may differ between runs).
    labels : Sequence[str]
        One legend label per run.
    title : str
        Figure title.
    figsize_in, dpi
        As in ``run_figure``.

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    ConfigError
        If there are no runs or the labels do not match them one to one.
    LogError
        If a run lacks a required field or its fields differ in length.
    """
    labels = list(labels)
    if not runs:
        raise ConfigError("compare needs at least one run; found none")
    if len(labels) != len(runs):
        raise ConfigError(
            f"labels has {len(labels)} entries for {len(runs)} runs; expected one label per run"
        )
    data = [_checked(r, which=f"run {lbl!r}") for r, lbl in zip(runs, labels)]
    fig, axes = _new_figure(figsize_in, dpi)
    refs = {"vt_ref_fps", "h_ref_ft"}
    t_min = min(d["t_s"][0] for d in data)
    t_max = max(d["t_s"][-1] for d in data)
    for ax, panel in zip(axes, _PANELS):
        drawn_refs: list[tuple[NDArray, NDArray]] = []
        for i, (d, lbl) in enumerate(zip(data, labels)):
            t = d["t_s"]
            for line in panel.lines:
                if line.field not in d:
                    continue
                y = d[line.field] * line.scale
                if line.field in refs:
                    same = (np.array_equal(t, t0) and np.array_equal(y, y0) for t0, y0 in drawn_refs)
                    if any(same):
                        continue
                    drawn_refs.append((t, y))
                    ax.plot(
                        t, y, "--", color="k", linewidth=0.8,
                        label="reference" if len(drawn_refs) == 1 else None,
                    )
                    continue
                ax.plot(
                    t, y, line.style, color=f"C{i}", linewidth=1.0,
                    label=lbl if not line.optional else None,
                    alpha=0.8 if line.optional else 1.0,
                )
    # One legend: every run has a line in every panel, so the top panel names them all.
    axes[0].legend(loc="best", fontsize="small")
    axes[-1].set_xlim(t_min, t_max)
    fig.suptitle(title)
    return fig


def _save(fig: Figure, path: str | os.PathLike | OutputFile) -> Path:
    """The PNG written whole through `OutputFile` (reserved here unless the caller did)."""
    out = path if isinstance(path, OutputFile) else None
    p = out.path if out is not None else Path(path)
    if p.suffix.lower() != ".png":
        if out is not None:
            out.discard()
        raise ConfigError(f"plot path {str(p)!r} must end in .png")
    with (out or OutputFile("plot path", p)) as target:
        return target.commit(lambda f: fig.savefig(f, format="png"))


def plot_run(
    frames: Mapping[str, ArrayLike],
    *,
    title: str,
    path: str | os.PathLike,
    figsize_in: tuple[float, float] = (8.0, 13.0),
    dpi: float = 100.0,
) -> Path:
    """Draw one run (see ``run_figure``) and write it as a PNG.

    Parameters
    ----------
    frames : Mapping[str, (n,) array_like]
        Logged fields by name.
    title : str
        Figure title.
    path : str or os.PathLike
        The ``.png`` file to write; its folder must exist.
    figsize_in, dpi
        Figure size in inches and resolution; the PNG is ``figsize_in * dpi`` pixels.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    return _save(run_figure(frames, title=title, figsize_in=figsize_in, dpi=dpi), path)


def plot_compare(
    runs: Sequence[Mapping[str, ArrayLike]],
    *,
    labels: Sequence[str],
    path: str | os.PathLike,
    title: str = "controller comparison",
    figsize_in: tuple[float, float] = (8.0, 13.0),
    dpi: float = 100.0,
) -> Path:
    """Overlay several runs (see ``compare_figure``) and write the figure as a PNG.

    Parameters
    ----------
    runs : Sequence[Mapping[str, (n_i,) array_like]]
        One frame mapping per run.
    labels : Sequence[str]
        One legend label per run.
    path : str or os.PathLike
        The ``.png`` file to write; its folder must exist.
    title, figsize_in, dpi
        As in ``compare_figure``.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    fig = compare_figure(runs, labels=labels, title=title, figsize_in=figsize_in, dpi=dpi)
    return _save(fig, path)
