"""The fuzzy sets and rules as data (paper Fig. 4, 5, Table 3): partitions, rule tables, their
parsers and checks, and a profile's [fuzzy] configuration.

Pure data and validation, below the aircraft profile that reads them (no numba): the engine
that infers with them and its precomputed surface are `autopilot.controllers.fuzzy`, which
re-exports everything here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from autopilot.errors import ConfigError
from autopilot.files import read_file

__all__ = ["LABELS", "GAINS", "Partition", "DEFAULT_PARTITION", "RuleTable", "parse_rule_table",
           "load_rule_table", "DEFAULT_GRID_POINTS", "partition_from_corners", "FuzzyConfig"]

#: The seven fuzzy sets, negative big to positive big, in universe order (section 5).
LABELS: tuple[str, ...] = ("NB", "NM", "NS", "Z", "PS", "PM", "PB")
#: The three outputs of every rule, in the order of a Table 3 cell.
GAINS: tuple[str, ...] = ("Kp", "Ki", "Kd")

_CORNER = "e\\de"


@dataclass(frozen=True)
class Partition:
    """Trapezoid sets, by default the seven NB..PB, that tile the normalised universe [-1, 1]
    (Fig. 4, 5).

    Set k is 1 on its plateau ``[x[2k], x[2k+1]]`` and falls linearly to 0 across the ramps it
    shares with its neighbours, ``[x[2k-1], x[2k]]`` and ``[x[2k+1], x[2k+2]]``. Neighbouring
    sets cross at 0.5 and memberships sum to 1 everywhere. The first and the last set are open
    shoulders: 1 from their plateau to the edge of the universe (and beyond, since inputs are
    clipped).

    Parameters
    ----------
    knots : (2 m,) tuple of float
        ``x[0] = -1 < x[1] <= ... <= x[2m - 1] = 1``; plateaus may be empty (a triangle), ramps
        may not.
    labels : (m,) tuple of str
        The sets' names in universe order, m >= 2 (default `LABELS`, m = 7).
    """

    knots: tuple[float, ...]
    labels: tuple[str, ...] = LABELS

    def __post_init__(self) -> None:
        labels = tuple(self.labels)
        if len(labels) < 2 or not all(isinstance(v, str) and v for v in labels) \
                or len(set(labels)) != len(labels):
            raise ConfigError(f"Partition labels = {labels!r}: expected at least 2 distinct names")
        object.__setattr__(self, "labels", labels)
        x = tuple(float(v) for v in self.knots)
        n = 2 * len(labels)
        if len(x) != n:
            raise ConfigError(f"Partition knots: expected {n} values; found {len(x)}")
        if not all(math.isfinite(v) for v in x):
            raise ConfigError(f"Partition knots: expected finite values; found {x}")
        if x[0] != -1.0 or x[-1] != 1.0:
            raise ConfigError(
                f"Partition knots: expected the first -1 and the last 1; found {x[0]} and {x[-1]}"
            )
        for k in range(n - 1):
            # Even k: a plateau [x[k], x[k+1]] (may be empty); odd k: a ramp (must not be).
            if x[k + 1] < x[k] or (k % 2 == 1 and x[k + 1] == x[k]):
                kind = "ramp" if k % 2 else "plateau"
                raise ConfigError(
                    f"Partition knots: {kind} [{x[k]}, {x[k + 1]}] (knots {k}, {k + 1}) is "
                    "reversed or empty; expected increasing knots with non-empty ramps"
                )
        object.__setattr__(self, "knots", x)

    @property
    def size(self) -> int:
        """The number of sets, m."""
        return len(self.labels)

    @property
    def plateaus(self) -> NDArray[np.float64]:
        """(m, 2) array: ``[start, end]`` of each set's plateau."""
        return np.asarray(self.knots).reshape(self.size, 2)

    @property
    def ramps(self) -> NDArray[np.float64]:
        """(m - 1, 2) array: ``[p, q]`` of the ramp from set k (falling) to set k + 1 (rising)."""
        return np.asarray(self.knots[1:-1]).reshape(self.size - 1, 2)

    def trapezoid(self, k: int) -> tuple[float, float, float, float]:
        """Corners ``(a, b, c, d)`` of set k, as `skfuzzy.trapmf` takes them.

        The shoulders have ``a = b = -1`` (the first set) and ``c = d = 1`` (the last).
        """
        x = self.knots
        a = x[2 * k - 1] if k > 0 else -1.0
        d = x[2 * k + 2] if k < self.size - 1 else 1.0
        return (a, x[2 * k], x[2 * k + 1], d)

    def membership(self, x: ArrayLike) -> NDArray[np.float64]:
        """Membership of each set at x, clipped onto the universe.

        Parameters
        ----------
        x : (...) array_like
            Normalised values.

        Returns
        -------
        (..., m) ndarray
            ``mu[..., k]`` is the membership of ``labels[k]``.
        """
        x = np.clip(np.asarray(x, dtype=float), -1.0, 1.0)
        m = self.size
        mu = np.empty(x.shape + (m,))
        for k in range(m):
            a, b, c, d = self.trapezoid(k)
            xp, fp = [], []
            if k > 0:
                xp.append(a)
                fp.append(0.0)
            xp.append(b)
            fp.append(1.0)
            if c > b:
                xp.append(c)
                fp.append(1.0)
            if k < m - 1:
                xp.append(d)
                fp.append(0.0)
            # np.interp holds the end values outside xp: that is the open shoulder of NB / PB.
            mu[..., k] = np.interp(x, xp, fp)
        return mu


#: The sets of Fig. 4 and 5 as designed here (the figures are not in the paper text): narrow
#: near zero and wider outwards, "designed around the Zero value to guarantee the control
#: sensitivity at a small deviation" (section 5). Z is 1 on |x| <= 0.05; PS on [0.15, 0.25];
#: PM on [0.40, 0.55]; PB from 0.75; ramps 0.10, 0.15 and 0.20 wide; symmetric about 0.
DEFAULT_PARTITION = Partition(
    knots=(
        -1.0, -0.75, -0.55, -0.40, -0.25, -0.15, -0.05,
        0.05, 0.15, 0.25, 0.40, 0.55, 0.75, 1.0,
    )
)  # fmt: skip


@dataclass(frozen=True)
class RuleTable:
    """The rules of Table 3: one per (e set, de set), 7 x 7 = 49 in the paper.

    Parameters
    ----------
    cells : (m_e, m_de, 3) nested tuple of str
        ``cells[i][j] = (Kp, Ki, Kd)``: the sets concluded by the rule
        "IF e is e_labels[i] AND de is de_labels[j]" (rows e, columns de, as in the paper).
    source : str
        Where the table came from, for error messages; not compared.
    e_labels, de_labels, out_labels : tuple of str
        The set names of e (rows), de (columns) and the outputs (cells); `LABELS` by default.
    """

    cells: tuple[tuple[tuple[str, str, str], ...], ...]
    source: str = field(default="<RuleTable>", compare=False)
    e_labels: tuple[str, ...] = LABELS
    de_labels: tuple[str, ...] = LABELS
    out_labels: tuple[str, ...] = LABELS

    def __post_init__(self) -> None:
        for name in ("e_labels", "de_labels", "out_labels"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        rows_, cols_ = self.e_labels, self.de_labels
        cells = tuple(tuple(tuple(cell) for cell in row) for row in self.cells)
        if len(cells) != len(rows_):
            raise ConfigError(
                f"{self.source}: expected {len(rows_)} rows (e = {' '.join(rows_)}); "
                f"found {len(cells)}"
            )
        for i, row in enumerate(cells):
            if len(row) != len(cols_):
                raise ConfigError(
                    f"{self.source}: row e={rows_[i]}: expected {len(cols_)} cells "
                    f"(de = {' '.join(cols_)}); found {len(row)}"
                )
            for j, cell in enumerate(row):
                _check_cell(cell, f"{self.source}: row e={rows_[i]}, column de={cols_[j]}",
                            self.out_labels)
        object.__setattr__(self, "cells", cells)

    def consequents(self) -> NDArray[np.intp]:
        """(m_e, m_de, 3) int array: set index (into `out_labels`) of (dKp, dKi, dKd) per rule."""
        index = {label: k for k, label in enumerate(self.out_labels)}
        return np.array(
            [[[index[s] for s in cell] for cell in row] for row in self.cells],
            dtype=np.intp,
        )


def _check_cell(cell: tuple[str, ...], where: str, labels: tuple[str, ...] = LABELS) -> None:
    text = ",".join(cell)
    if len(cell) != len(GAINS):
        raise ConfigError(
            f"{where}: cell '{text}' must be 'Kp,Ki,Kd' (three labels separated by commas)"
        )
    for label in cell:
        if label not in labels:
            raise ConfigError(
                f"{where}: cell '{text}' has unknown label '{label}'; "
                f"expected one of {' '.join(labels)}"
            )


def parse_rule_table(
    text: str,
    *,
    source: str = "<string>",
    e_labels: tuple[str, ...] = LABELS,
    de_labels: tuple[str, ...] = LABELS,
    out_labels: tuple[str, ...] = LABELS,
) -> RuleTable:
    """Parse a rule table laid out like the paper's Table 3.

    The layout (see ``autopilot/data/table3.txt``): a header ``e\\de NB NM NS Z PS PM PB``
    (the de sets), then one row ``<e label> <cell> x m_de`` per e set, in order, each cell
    ``Kp,Ki,Kd`` (output sets) without spaces. ``#`` starts a comment; blank lines are ignored.

    Parameters
    ----------
    text : str
        The file's contents.
    source : str
        Name used in error messages (the file path).
    e_labels, de_labels, out_labels : tuple of str
        The set names the rows, the columns and the cells must use (default `LABELS`).

    Returns
    -------
    RuleTable

    Raises
    ------
    ConfigError
        The message names the source, the line and, for a cell, the row and column.
    """
    cols_text = " ".join(de_labels)
    lines = [
        (n, line.split("#", 1)[0].split()) for n, line in enumerate(text.splitlines(), start=1)
    ]
    lines = [(n, tokens) for n, tokens in lines if tokens]
    if not lines:
        raise ConfigError(f"{source}: no table found; expected a header '{_CORNER} {cols_text}'")
    n, header = lines[0]
    if header != [_CORNER, *de_labels]:
        raise ConfigError(
            f"{source}, line {n}: header must be '{_CORNER} {cols_text}'; "
            f"found '{' '.join(header)}'"
        )
    rows = lines[1:]
    if len(rows) != len(e_labels):
        raise ConfigError(
            f"{source}: expected {len(e_labels)} rows (e = {' '.join(e_labels)}); "
            f"found {len(rows)}"
        )
    cells = []
    for i, (n, tokens) in enumerate(rows):
        if tokens[0] != e_labels[i]:
            raise ConfigError(
                f"{source}, line {n}: row {i + 1} must be e={e_labels[i]}; found '{tokens[0]}'"
            )
        if len(tokens) != 1 + len(de_labels):
            raise ConfigError(
                f"{source}, line {n}, row e={e_labels[i]}: expected {len(de_labels)} cells "
                f"(de = {cols_text}); found {len(tokens) - 1}"
            )
        row = []
        for j, token in enumerate(tokens[1:]):
            cell = tuple(token.split(","))
            _check_cell(cell, f"{source}, line {n}, row e={e_labels[i]}, column de={de_labels[j]}",
                        out_labels)
            row.append(cell)
        cells.append(tuple(row))
    return RuleTable(cells=tuple(cells), source=source, e_labels=tuple(e_labels),
                     de_labels=tuple(de_labels), out_labels=tuple(out_labels))


def load_rule_table(path: str | Path | None = None, **labels: tuple[str, ...]) -> RuleTable:
    """Read a rule table file; by default the package's ``data/table3.txt`` (Table 3).

    Parameters
    ----------
    path : str or Path, optional
        A file in the layout `parse_rule_table` describes.
    **labels
        ``e_labels``, ``de_labels``, ``out_labels`` as `parse_rule_table` takes them.

    Raises
    ------
    ConfigError
        The file is missing or malformed; the message names the file.
    """
    if path is None:
        resource = resources.files("autopilot").joinpath("data/table3.txt")
        return parse_rule_table(resource.read_text(encoding="utf-8"), source=str(resource),
                                **labels)
    path = Path(path)
    try:
        text = read_file(path).decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the rule table ({exc})") from None
    return parse_rule_table(text, source=str(path), **labels)


#: Grid points per axis of the default surface: step 0.005 on [-1, 1], so every knot of
#: `DEFAULT_PARTITION` (multiples of 0.05) is a grid line.
DEFAULT_GRID_POINTS = 401


def _show(values) -> str:
    """A TOML-like list as a user wrote it (ints as ints), for messages."""
    return "[" + ", ".join(f"{v:g}" if isinstance(v, float) else repr(v) for v in values) + "]"


def partition_from_corners(sets: object, corners: object, *, where: str) -> Partition:
    """The `Partition` of named trapezoids ``(a, b, c, d)``, checked as a profile gives them.

    The sets must tile the universe [-1, 1] as `Partition` does: the first starts as an open
    shoulder at -1 (``a = b = -1``), the last ends as one at 1 (``c = d = 1``), each corner
    list is ordered, and each set rises over its left neighbour's falling ramp (``a, b`` of
    set k + 1 are ``c, d`` of set k), so memberships sum to 1 with no gap, and only
    neighbours overlap, in order.

    Parameters
    ----------
    sets : list of str
        The set names, in universe order (at least 2, distinct; no spaces, commas or '#':
        they are the tokens of the rules file).
    corners : list of (4,) list of float
        ``[a, b, c, d]`` of each set, as `skfuzzy.trapmf` takes them.
    where : str
        ``"<profile>: fuzzy.e"``: the prefix of every message (file and table).

    Raises
    ------
    ConfigError
        One line naming ``where``, the key (``.sets`` or ``.corners[k]``), the value and what
        was expected.
    """
    if (not isinstance(sets, (list, tuple)) or len(sets) < 2
            or not all(isinstance(v, str) for v in sets)):
        raise ConfigError(f"{where}.sets = {sets!r}: expected a list of at least 2 set names")
    for v in sets:
        if not v or any(ch.isspace() or ch in ",#" for ch in v) or v == _CORNER:
            raise ConfigError(f"{where}.sets = {list(sets)!r}: set name {v!r}: expected a name "
                              "without spaces, commas or '#' (the rules file's cells are "
                              "'Kp,Ki,Kd')")
    if len(set(sets)) != len(sets):
        dup = next(v for v in sets if list(sets).count(v) > 1)
        raise ConfigError(f"{where}.sets = {list(sets)!r}: {dup!r} appears twice; expected "
                          "distinct names")
    m = len(sets)
    if not isinstance(corners, (list, tuple)) or len(corners) != m:
        raise ConfigError(f"{where}.corners = {corners!r}: expected {m} lists [a, b, c, d], one "
                          f"per set of {where}.sets ({' '.join(sets)})")
    x: list[tuple[float, float, float, float]] = []
    for k, c in enumerate(corners):
        key = f"{where}.corners[{k}]"
        if (not isinstance(c, (list, tuple)) or len(c) != 4
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in c)
                or not all(math.isfinite(v) for v in c)):
            raise ConfigError(f"{key} = {c!r}: expected 4 finite numbers [a, b, c, d] "
                              f"(set {sets[k]})")
        a, b, cc, d = (float(v) for v in c)
        if not a <= b <= cc <= d:
            raise ConfigError(f"{key} = {_show(c)}: expected ordered corners a <= b <= c <= d "
                              f"(set {sets[k]})")
        x.append((a, b, cc, d))
    if x[0][:2] != (-1.0, -1.0):
        raise ConfigError(f"{where}.corners[0] = {_show(corners[0])}: expected the first set "
                          f"({sets[0]}) to start at the edge of the universe, a = b = -1 (an "
                          "open shoulder: the sets must cover [-1, 1])")
    if x[-1][2:] != (1.0, 1.0):
        raise ConfigError(f"{where}.corners[{m - 1}] = {_show(corners[-1])}: expected the last "
                          f"set ({sets[-1]}) to end at the edge of the universe, c = d = 1 (an "
                          "open shoulder: the sets must cover [-1, 1])")
    for k in range(m - 1):
        (_, b0, c0, d0), (a1, b1, _, _) = x[k], x[k + 1]
        key = f"{where}.corners[{k + 1}]"
        expected = (f"expected {sets[k + 1]} to rise over {sets[k]}'s falling ramp, a, b = "
                    f"{c0:g}, {d0:g}")
        if c0 == d0:
            raise ConfigError(f"{where}.corners[{k}] = {_show(corners[k])}: {sets[k]} drops from "
                              f"1 to 0 at {c0:g}; expected a falling ramp c < d that "
                              f"{sets[k + 1]} rises over")
        if a1 < b0:
            raise ConfigError(f"{key} = {_show(corners[k + 1])}: overlap out of order: "
                              f"{sets[k + 1]} starts at {a1:g}, before {sets[k]}'s plateau "
                              f"starts at {b0:g}; expected the sets in universe order, each "
                              f"overlapping only its neighbours ({expected})")
        if a1 >= d0:
            raise ConfigError(f"{key} = {_show(corners[k + 1])}: a gap between {sets[k]} and "
                              f"{sets[k + 1]}: {sets[k]} is 0 from {d0:g}, {sets[k + 1]} rises "
                              f"from {a1:g}; {expected}")
        if (a1, b1) != (c0, d0):
            kind = ("overlap out of order" if a1 < c0 or b1 < d0 else "a gap")
            raise ConfigError(f"{key} = {_show(corners[k + 1])}: {kind} between {sets[k]} and "
                              f"{sets[k + 1]}: the ramps [{c0:g}, {d0:g}] and [{a1:g}, {b1:g}] "
                              f"differ, so the memberships would not sum to 1; {expected}")
    knots = tuple(v for (_, b, c, _) in x for v in (b, c))
    return Partition(knots=knots, labels=tuple(sets))


@dataclass(frozen=True)
class FuzzyConfig:
    """The fuzzy inference an aircraft profile's ``[fuzzy]`` table gives (aircraft/*.toml);
    `autopilot.controllers.fuzzy.config_engine` and `config_surface` build its engine and surface.

    Parameters
    ----------
    e, de, output : Partition
        The sets of the error, of its rate and of the three gain corrections (Fig. 4, 5).
    rules : RuleTable
        Table 3 or the profile's ``fuzzy.rules`` file, in those sets' names.
    grid_points : int
        Points per axis of the precomputed surface the frame loop reads.
    rules_path : str or None
        The rules file as resolved (None: the package's Table 3); not compared.
    rules_text : str or None
        That file's contents, for the log and the caches' keys; not compared.
    """

    e: Partition = DEFAULT_PARTITION
    de: Partition = DEFAULT_PARTITION
    output: Partition = DEFAULT_PARTITION
    rules: RuleTable = field(default_factory=load_rule_table)
    grid_points: int = DEFAULT_GRID_POINTS
    rules_path: str | None = field(default=None, compare=False)
    rules_text: str | None = field(default=None, compare=False)
