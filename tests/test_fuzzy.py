"""Tests of autopilot.controllers.fuzzy: Table 3 as data, the exact engine against scikit-fuzzy,
the precomputed surface against the engine."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import skfuzzy as fuzz
from skfuzzy import control as ctrl

from autopilot.controllers.fuzzy import (
    DEFAULT_GRID_POINTS,
    DEFAULT_PARTITION,
    GAINS,
    LABELS,
    SURFACE_ERROR_BOUND,
    FuzzyEngine,
    aggregated_centroid,
    FuzzySurface,
    Partition,
    RuleTable,
    default_surface,
    load_rule_table,
    parse_rule_table,
)
from autopilot.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO.parent / "shared" / "paper.txt"
TABLE3_FILE = REPO / "autopilot" / "data" / "table3.txt"

# Table 3 of the paper, transcribed by hand: rows e = NB..PB, columns de = NB..PB.
TABLE3_LITERAL = [
    ["PB,NB,NS", "PB,NB,NM", "PB,NM,NB", "PB,NM,NB", "PM,NS,NB", "PS,Z,NB", "Z,Z,Z"],
    ["PM,NB,NS", "PM,NM,NS", "PS,NM,NM", "PS,NS,NM", "PS,NS,NM", "Z,Z,NS", "Z,Z,Z"],
    ["PM,NB,Z", "PS,NM,NS", "Z,NS,NM", "Z,NS,NM", "Z,Z,NS", "NS,PS,NS", "NM,PS,Z"],
    ["PM,NM,Z", "PM,NM,NS", "PS,NS,NS", "Z,Z,NS", "NS,PS,NS", "NM,PS,NS", "NM,PM,Z"],
    ["PM,NM,Z", "PS,NS,Z", "Z,Z,Z", "Z,PS,Z", "NS,PS,Z", "NS,PM,Z", "NM,PM,Z"],
    ["PS,Z,PM", "Z,Z,PS", "NS,PS,PS", "NS,PS,PS", "NM,PM,PS", "NM,PB,PS", "NB,PB,PB"],
    ["Z,Z,PB", "Z,Z,PM", "NS,PS,PM", "NM,PM,PM", "NM,PM,PS", "NB,PB,PS", "NB,PB,PB"],
]


def _cells(rows: list[list[str]]) -> tuple:
    return tuple(tuple(tuple(c.split(",")) for c in row) for row in rows)


def _paper_table3(text: str) -> list[list[str]]:
    """Table 3 read from the paper's text, independently of `parse_rule_table`."""
    lines = text.splitlines()
    start = next(n for n, line in enumerate(lines) if line.startswith("Table 3"))
    header = next(n for n in range(start, len(lines)) if lines[n].split() == list(LABELS))
    rows = []
    for line in lines[header + 1 : header + 8]:
        tokens = line.split()
        # The paper writes the row heading "e" in front of the middle row: "e Z ...".
        label, cells = tokens[-8], tokens[-7:]
        assert label == LABELS[len(rows)], line
        rows.append(cells)
    return rows


def _trapezoid_centroid(a: float, b: float, c: float, d: float) -> float:
    """Centroid of the trapezoid (a, b, c, d), by geometry."""
    return ((d * d + c * d + c * c) - (a * a + a * b + b * b)) / (3.0 * (d + c - a - b))


@pytest.fixture(scope="module")
def engine() -> FuzzyEngine:
    return FuzzyEngine(load_rule_table())


# --- Table 3 as data ---------------------------------------------------------------------


def test_table3_file_equals_literal_transcription():
    assert load_rule_table(TABLE3_FILE).cells == _cells(TABLE3_LITERAL)
    assert load_rule_table().cells == _cells(TABLE3_LITERAL)


@pytest.mark.skipif(not PAPER.exists(), reason=f"{PAPER} not present")
def test_table3_file_equals_paper_cell_by_cell():
    paper = _paper_table3(PAPER.read_text(encoding="utf-8"))
    table = load_rule_table()
    for i, row in enumerate(paper):
        for j, cell in enumerate(row):
            assert table.cells[i][j] == tuple(cell.split(",")), (LABELS[i], LABELS[j])
    assert paper == TABLE3_LITERAL


def test_rule_table_consequents_index_labels():
    idx = load_rule_table().consequents()
    assert idx.shape == (7, 7, 3)
    # e = NB, de = NB: "PB,NB,NS"; e = PB, de = PB: "NB,PB,PB".
    np.testing.assert_array_equal(idx[0, 0], [6, 0, 2])
    np.testing.assert_array_equal(idx[6, 6], [0, 6, 6])


def _table_text(rows: list[list[str]], header: str = "e\\de  NB NM NS Z PS PM PB") -> str:
    body = "\n".join(f"{LABELS[i]} " + " ".join(row) for i, row in enumerate(rows))
    return f"# a comment\n\n{header}\n{body}\n"


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "rules.txt"
    path.write_text(text, encoding="utf-8")
    return path


def test_malformed_cell_names_file_row_and_column(tmp_path):
    rows = [list(r) for r in TABLE3_LITERAL]
    rows[2][5] = "NS,PX,NS"
    path = _write(tmp_path, _table_text(rows))
    with pytest.raises(
        ConfigError,
        match=re.escape(
            f"{path}, line 6, row e=NS, column de=PM: cell 'NS,PX,NS' has unknown label 'PX'; "
            "expected one of NB NM NS Z PS PM PB"
        ),
    ):
        load_rule_table(path)


def test_cell_with_two_labels_is_rejected(tmp_path):
    rows = [list(r) for r in TABLE3_LITERAL]
    rows[6][0] = "Z,Z"
    path = _write(tmp_path, _table_text(rows))
    with pytest.raises(
        ConfigError,
        match=re.escape(
            f"{path}, line 10, row e=PB, column de=NB: cell 'Z,Z' must be 'Kp,Ki,Kd'"
        ),
    ):
        load_rule_table(path)


def test_missing_cell_rows_and_header_are_rejected(tmp_path):
    rows = [list(r) for r in TABLE3_LITERAL]
    short = [list(r) for r in rows]
    short[1] = short[1][:6]
    path = _write(tmp_path, _table_text(short))
    with pytest.raises(ConfigError, match=re.escape(f"{path}, line 5, row e=NM: expected 7 cells")):
        load_rule_table(path)
    path = _write(tmp_path, _table_text(rows[:6]))
    message = f"{path}: expected 7 rows (e = NB NM NS Z PS PM PB); found 6"
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_rule_table(path)
    path = _write(tmp_path, _table_text(rows, header="e\\de NB NM NS ZE PS PM PB"))
    message = f"{path}, line 3: header must be 'e\\de NB NM NS Z PS PM PB'"
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_rule_table(path)
    swapped = _table_text(rows).replace("\nNS ", "\nXX ")
    path = _write(tmp_path, swapped)
    message = f"{path}, line 6: row 3 must be e=NS; found 'XX'"
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_rule_table(path)
    message = f"{tmp_path / 'none.txt'}: cannot read the rule table"
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_rule_table(tmp_path / "none.txt")
    with pytest.raises(ConfigError, match="<string>: no table found"):
        parse_rule_table("# only a comment\n")


def test_rule_table_constructor_validates():
    rows = [list(r) for r in TABLE3_LITERAL]
    rows[3][3] = "Z,Z,QQ"
    message = "mine: row e=Z, column de=Z: cell 'Z,Z,QQ' has unknown label 'QQ'"
    with pytest.raises(ConfigError, match=re.escape(message)):
        RuleTable(cells=_cells(rows), source="mine")


# --- sets ----------------------------------------------------------------------------------


def test_partition_matches_skfuzzy_trapmf_and_sums_to_one():
    x = np.linspace(-1.0, 1.0, 4001)
    mu = DEFAULT_PARTITION.membership(x)
    for k in range(7):
        expected = fuzz.trapmf(x, DEFAULT_PARTITION.trapezoid(k))
        np.testing.assert_allclose(mu[:, k], expected, atol=1e-12)
    np.testing.assert_allclose(mu.sum(axis=1), 1.0, atol=1e-12)
    # Open shoulders: beyond the universe NB and PB stay at 1.
    np.testing.assert_allclose(DEFAULT_PARTITION.membership([-7.0, 7.0]), np.eye(7)[[0, 6]])
    # "Designed around the Zero value": the sets widen away from zero.
    widths = [d - a for a, b, c, d in map(DEFAULT_PARTITION.trapezoid, range(1, 6))]
    assert widths[2] < widths[1] < widths[0] and widths[2] < widths[3] < widths[4]


@pytest.mark.parametrize(
    ("knots", "message"),
    [
        ((-1.0, 1.0), "Partition knots: expected 14 values; found 2"),
        ((-0.9,) + DEFAULT_PARTITION.knots[1:],
         "expected the first -1 and the last 1; found -0.9 and 1.0"),
        (DEFAULT_PARTITION.knots[:8] + (0.05,) + DEFAULT_PARTITION.knots[9:],
         "ramp [0.05, 0.05] (knots 7, 8) is reversed or empty"),
        (DEFAULT_PARTITION.knots[:6] + (0.06,) + DEFAULT_PARTITION.knots[7:],
         "plateau [0.06, 0.05] (knots 6, 7) is reversed or empty"),
        (DEFAULT_PARTITION.knots[:5] + (float("nan"),) + DEFAULT_PARTITION.knots[6:],
         "expected finite values"),
    ],
)
def test_partition_rejects_bad_knots(knots, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        Partition(knots=knots)


# --- the exact engine -------------------------------------------------------------------------


def test_engine_single_rule_outputs_are_set_centroids(engine):
    # At (0, 0) only rule (Z, Z) = "Z,Z,NS" fires, fully: the outputs are the centroids of Z,
    # Z and NS. At (-1, -1) only (NB, NB) = "PB,NB,NS" fires.
    ns = _trapezoid_centroid(*DEFAULT_PARTITION.trapezoid(2))
    pb = _trapezoid_centroid(*DEFAULT_PARTITION.trapezoid(6))
    np.testing.assert_allclose(engine.evaluate(0.0, 0.0), [0.0, 0.0, ns], atol=1e-12)
    np.testing.assert_allclose(engine.evaluate(-1.0, -1.0), [pb, -pb, ns], atol=1e-12)
    np.testing.assert_allclose(engine.output_range, (-pb, pb), rtol=1e-12)
    np.testing.assert_allclose(pb, 0.8202380952380952, rtol=1e-12)


def test_engine_clips_and_broadcasts(engine):
    out = engine.evaluate(np.array([[-5.0], [0.3]]), np.array([2.0, -0.7, 0.1]))
    assert out.shape == (2, 3, 3)
    np.testing.assert_allclose(out[0, 0], engine.evaluate(-1.0, 1.0), atol=1e-15)
    np.testing.assert_allclose(out[1, 1], engine.evaluate(0.3, -0.7), atol=1e-15)
    lo, hi = engine.output_range
    x = np.random.default_rng(5).uniform(-1.5, 1.5, (5000, 2))
    y = engine.evaluate(x[:, 0], x[:, 1])
    assert lo - 1e-12 <= y.min() and y.max() <= hi + 1e-12


def test_engine_rejects_wrong_types():
    message = "FuzzyEngine rules = 'table3'; expected a RuleTable"
    with pytest.raises(ConfigError, match=re.escape(message)):
        FuzzyEngine("table3")
    message = "FuzzyEngine partition = None; expected a Partition"
    with pytest.raises(ConfigError, match=re.escape(message)):
        FuzzyEngine(load_rule_table(), partition=None)


def test_engine_rejects_nan(engine):
    with pytest.raises(ConfigError, match=re.escape("FuzzyEngine: de has 1 NaN value(s)")):
        engine.evaluate([0.1, 0.2], [0.0, np.nan])


def _oracle_inputs(n_random: int, seed: int) -> np.ndarray:
    """Seeded random inputs plus knots, corners and points beyond the universe."""
    rng = np.random.default_rng(seed)
    knots = np.array(DEFAULT_PARTITION.knots)
    grid = np.stack(np.meshgrid(knots[::3], knots[1::3]), axis=-1).reshape(-1, 2)
    beyond = np.array([[1.5, -2.0], [-3.0, 0.12], [0.0, 9.0]])
    return np.vstack([rng.uniform(-1.0, 1.0, (n_random, 2)), grid, beyond])


# skfuzzy 0.5 calls np.maximum with a positional out argument, deprecated in numpy 2.
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_engine_agrees_with_skfuzzy_control(engine):
    """skfuzzy.control, same sets (trapmf), same 49 rules, min AND, centroid, on 1000+ inputs.

    The universes: 0.01 steps for e and de (every knot is a sample, so interp_membership of
    the sampled trapmf is exact) and 0.001 steps for the outputs. skfuzzy adds the points
    where each set meets its clip level to the output universe, but not the points where a
    clipped set crosses its clipped neighbour; there it interpolates linearly across a kink
    (slope jump <= 1 / 0.1 per unit), an area error <= h**2 * 10 / 8 per kink: with at most
    12 kinks and an aggregated area >= 0.15 the centroids differ by < 1e-4 (measured 2.3e-6).
    """
    table = load_rule_table()
    u_in = np.linspace(-1.0, 1.0, 201)
    u_out = np.linspace(-1.0, 1.0, 2001)
    e = ctrl.Antecedent(u_in, "e")
    de = ctrl.Antecedent(u_in, "de")
    outs = [ctrl.Consequent(u_out, g, defuzzify_method="centroid") for g in GAINS]
    for var in (e, de, *outs):
        for k, label in enumerate(LABELS):
            var[label] = fuzz.trapmf(var.universe, DEFAULT_PARTITION.trapezoid(k))
    rules = [
        ctrl.Rule(e[LABELS[i]] & de[LABELS[j]], [outs[o][table.cells[i][j][o]] for o in range(3)])
        for i in range(7)
        for j in range(7)
    ]
    system = ctrl.ControlSystem(rules)
    x = _oracle_inputs(1000, seed=20240611)
    # One simulation over the whole array: skfuzzy evaluates each input once, all three
    # outputs from the same rule firing (about 3 ms an input, against 20-70 ms scalar).
    sim = ctrl.ControlSystemSimulation(system, cache=False)
    sim.input["e"] = x[:, 0]
    sim.input["de"] = x[:, 1]
    sim.compute()
    expected = np.stack([sim.output[g] for g in GAINS], axis=-1)
    np.testing.assert_allclose(engine.evaluate(x[:, 0], x[:, 1]), expected, rtol=0, atol=2e-5)
    # The array mode is the scalar mode input by input: check a few scalar simulations.
    scalar = ctrl.ControlSystemSimulation(system, cache=False)
    for a, b in x[:5]:
        scalar.input["e"] = a
        scalar.input["de"] = b
        scalar.compute()
        expected = [scalar.output[g] for g in GAINS]
        np.testing.assert_allclose(engine.evaluate(a, b), expected, atol=2e-5)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_engine_agrees_with_skfuzzy_primitives(engine):
    """Second oracle: interp_membership, fmin / fmax and defuzz(..., 'centroid').

    The clip levels agree to rounding; the centroid against defuzz on a 0.0005-step sampled
    output universe agrees within its O(h**2) sampling error (measured 1.3e-6 at h = 0.0005).
    """
    table = load_rule_table()
    u = np.linspace(-1.0, 1.0, 4001)
    mf = [fuzz.trapmf(u, DEFAULT_PARTITION.trapezoid(k)) for k in range(7)]
    x = _oracle_inputs(150, seed=7)
    W = engine.strengths(x[:, 0], x[:, 1])
    y = engine.evaluate(x[:, 0], x[:, 1])
    for n, (a, b) in enumerate(x):
        a, b = np.clip([a, b], -1.0, 1.0)
        mu_e = [fuzz.interp_membership(u, m, a) for m in mf]
        mu_de = [fuzz.interp_membership(u, m, b) for m in mf]
        for o in range(3):
            cut = np.zeros(7)
            for i in range(7):
                for j in range(7):
                    k = LABELS.index(table.cells[i][j][o])
                    cut[k] = np.fmax(cut[k], np.fmin(mu_e[i], mu_de[j]))
            np.testing.assert_allclose(W[n, o], cut, atol=1e-12)
            aggregated = np.zeros_like(u)
            for k in range(7):
                aggregated = np.fmax(aggregated, np.fmin(cut[k], mf[k]))
            np.testing.assert_allclose(y[n, o], fuzz.defuzz(u, aggregated, "centroid"), atol=1e-5)


@pytest.mark.parametrize("partition", ["default", "triangle Z"])
def test_aggregated_centroid_agrees_with_skfuzzy_defuzz_for_any_clip_levels(partition):
    """Arbitrary clip levels, including neighbours both above 1/2 (which rule firing on a
    partition of the inputs never produces) and zeros, against defuzz on 0.00025 steps."""
    knots = list(DEFAULT_PARTITION.knots)
    if partition == "triangle Z":
        knots[6] = knots[7] = 0.0
    sets = Partition(knots=tuple(knots))
    rng = np.random.default_rng(17)
    W = rng.uniform(0.0, 1.0, (60, 7))
    W[rng.uniform(size=W.shape) < 0.4] = 0.0
    W[:, 3] = np.maximum(W[:, 3], 0.05)
    W[:10, 2:4] = rng.uniform(0.5, 1.0, (10, 2))
    u = np.linspace(-1.0, 1.0, 8001)
    mf = [fuzz.trapmf(u, sets.trapezoid(k)) for k in range(7)]
    expected = [
        fuzz.defuzz(u, np.max([np.fmin(w[k], mf[k]) for k in range(7)], axis=0), "centroid")
        for w in W
    ]
    np.testing.assert_allclose(aggregated_centroid(W, partition=sets), expected, atol=2e-6)


def test_aggregated_centroid_rejects_bad_levels():
    with pytest.raises(ConfigError, match=re.escape("W has shape (3, 6); expected (..., 7)")):
        aggregated_centroid(np.zeros((3, 6)))
    with pytest.raises(ConfigError, match=re.escape("W has values outside [0, 1]")):
        aggregated_centroid(np.full(7, 1.5))
    with pytest.raises(ConfigError, match=re.escape("W has an all-zero row")):
        aggregated_centroid(np.zeros((2, 7)))


# --- the surface ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def surface() -> FuzzySurface:
    return default_surface()


def test_default_surface_is_built_once_with_the_default_grid(surface):
    assert default_surface() is surface
    assert surface.n == DEFAULT_GRID_POINTS
    assert surface.values.shape == (DEFAULT_GRID_POINTS, DEFAULT_GRID_POINTS, 3)
    assert not surface.values.flags.writeable
    # The corners fire one rule alone: the grid reaches the engine's bounds exactly.
    np.testing.assert_allclose(surface.output_range, FuzzyEngine(load_rule_table()).output_range,
                               rtol=1e-12)


def test_surface_lookup_within_bound_of_engine(surface, engine):
    rng = np.random.default_rng(11)
    x = rng.uniform(-1.0, 1.0, (20000, 2))
    exact = engine.evaluate(x[:, 0], x[:, 1])
    vectorised = surface.evaluate(x[:, 0], x[:, 1])
    assert np.abs(vectorised - exact).max() <= SURFACE_ERROR_BOUND
    scalar = np.array([surface.lookup(a, b) for a, b in x[:2000].tolist()])
    np.testing.assert_allclose(scalar, vectorised[:2000], rtol=0, atol=1e-14)
    # The bound is not slack by orders of magnitude: the error is O(h) at kinks.
    assert np.abs(vectorised - exact).max() > SURFACE_ERROR_BOUND / 10


def test_surface_is_exact_at_nodes_edges_and_clips(surface, engine):
    x = np.linspace(-1.0, 1.0, DEFAULT_GRID_POINTS)
    rng = np.random.default_rng(3)
    i, j = rng.integers(0, DEFAULT_GRID_POINTS, (2, 300))
    nodes = np.array([surface.lookup(a, b) for a, b in zip(x[i].tolist(), x[j].tolist())])
    np.testing.assert_allclose(nodes, engine.evaluate(x[i], x[j]), atol=1e-12)
    for a, b in [(-1.0, -1.0), (1.0, 1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 0.0), (0.0, -1.0)]:
        np.testing.assert_allclose(surface.lookup(a, b), engine.evaluate(a, b), atol=1e-12)
    assert surface.lookup(5.0, -7.0) == surface.lookup(1.0, -1.0)
    assert surface.lookup(-1.0000001, 0.3) == surface.lookup(-1.0, 0.3)
    assert surface.lookup(float("inf"), float("-inf")) == surface.lookup(1.0, -1.0)
    assert all(type(v) is float for v in surface.lookup(0.123, -0.456))


def test_surface_error_shrinks_with_grid(engine):
    x = np.random.default_rng(13).uniform(-1.0, 1.0, (4000, 2))
    exact = engine.evaluate(x[:, 0], x[:, 1])
    coarse = FuzzySurface(engine, n=41)
    fine = FuzzySurface(engine, n=81)
    err_coarse = np.abs(coarse.evaluate(x[:, 0], x[:, 1]) - exact).max()
    err_fine = np.abs(fine.evaluate(x[:, 0], x[:, 1]) - exact).max()
    assert err_fine < 0.75 * err_coarse


@pytest.mark.parametrize("n", [1, 2.5, True])
def test_surface_rejects_bad_grid(engine, n):
    message = f"FuzzySurface n = {n!r}; expected an int >= 2"
    with pytest.raises(ConfigError, match=re.escape(message)):
        FuzzySurface(engine, n=n)


# --- the surfaces' disk cache --------------------------------------------------------------


def _same_surface(a: FuzzySurface, b: FuzzySurface) -> None:
    """Bit for bit: values, the compiled lookup's table, the range, and the arrays' flags."""
    assert a.values.tobytes() == b.values.tobytes() and a.table.tobytes() == b.table.tobytes()
    assert (a.values.shape, a.table.shape, a.inv_h, a.output_range) == \
        (b.values.shape, b.table.shape, b.inv_h, b.output_range)
    for x, y in ((a.values, b.values), (a.table, b.table)):
        assert (x.dtype, x.flags.c_contiguous, x.flags.writeable) == \
            (y.dtype, y.flags.c_contiguous, y.flags.writeable)


def _moved_z(engine: FuzzyEngine) -> FuzzyEngine:
    """The engine with the output set Z's plateau narrowed: another surface."""
    knots = list(DEFAULT_PARTITION.knots)
    knots[6], knots[7] = knots[6] / 2.0, knots[7] / 2.0
    return FuzzyEngine(engine.rules, output_partition=Partition(knots=tuple(knots)))


def test_the_process_default_surface_is_the_computed_one_bit_for_bit(surface, engine):
    """`default_surface` (read from the package's cache when an earlier process stored it)
    against the engine evaluated now, with no cache at all."""
    computed = FuzzySurface(engine, cache_dir=None)
    assert not computed.from_cache
    _same_surface(surface, computed)


@pytest.mark.parametrize("case", ["default sets", "another output partition"])
def test_a_stored_surface_reads_back_as_the_computed_one(tmp_path, engine, case):
    e = engine if case == "default sets" else _moved_z(engine)
    computed = FuzzySurface(e, n=41, cache_dir=None)
    first = FuzzySurface(e, n=41, cache_dir=tmp_path)
    files = list(tmp_path.glob("fuzzy-surface-*.npz"))
    assert not first.from_cache and len(files) == 1
    again = FuzzySurface(e, n=41, cache_dir=tmp_path)
    assert again.from_cache and list(tmp_path.glob("fuzzy-surface-*.npz")) == files
    _same_surface(first, computed)
    _same_surface(again, computed)
    # And the lookups the frame loop makes.
    x = np.random.default_rng(5).uniform(-1.2, 1.2, (50, 2))
    assert [again.lookup(a, b) for a, b in x.tolist()] == [computed.lookup(a, b) for a, b in x.tolist()]


def test_each_surface_has_its_own_file(tmp_path, engine):
    """The key covers the grid, the sets and the rules: none is served another's values."""
    cells = [list(row) for row in engine.rules.cells]
    cells[3][3] = ("PB", "PB", "PB")
    other_rules = RuleTable(cells=tuple(tuple(r) for r in cells))
    variants = {"n=41": (engine, 41), "n=81": (engine, 81), "Z moved": (_moved_z(engine), 41),
                "one rule": (FuzzyEngine(other_rules), 41)}
    for name, (e, n) in variants.items():
        s = FuzzySurface(e, n=n, cache_dir=tmp_path)
        assert not s.from_cache, name
        _same_surface(s, FuzzySurface(e, n=n, cache_dir=None))
    assert len(list(tmp_path.glob("fuzzy-surface-*.npz"))) == len(variants)
    for name, (e, n) in variants.items():
        s = FuzzySurface(e, n=n, cache_dir=tmp_path)
        assert s.from_cache, name
        _same_surface(s, FuzzySurface(e, n=n, cache_dir=None))


@pytest.mark.parametrize("damage", ["truncated", "a byte flipped", "not a zip", "another surface's file"])
def test_an_unreadable_surface_file_is_recomputed_and_replaced(tmp_path, engine, damage):
    from autopilot.files import CacheWarning

    computed = FuzzySurface(engine, n=41, cache_dir=None)
    FuzzySurface(engine, n=41, cache_dir=tmp_path)
    (path,) = tmp_path.glob("fuzzy-surface-*.npz")
    data = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "a byte flipped":
        k = len(data) // 2        # inside the values' member: its CRC-32 no longer matches
        path.write_bytes(data[:k] + bytes([data[k] ^ 0x10]) + data[k + 1:])
    elif damage == "not a zip":
        path.write_text("hello\n")
    else:
        other = tmp_path / "other"
        FuzzySurface(_moved_z(engine), n=41, cache_dir=other)
        (theirs,) = other.glob("fuzzy-surface-*.npz")
        path.write_bytes(theirs.read_bytes())
    with pytest.warns(CacheWarning, match=r"fuzzy surface cache: ignoring unreadable .*recomputing"):
        s = FuzzySurface(engine, n=41, cache_dir=tmp_path)
    assert not s.from_cache
    _same_surface(s, computed)
    again = FuzzySurface(engine, n=41, cache_dir=tmp_path)     # replaced by a good file
    assert again.from_cache
    _same_surface(again, computed)


def test_surfaces_of_other_code_stay_and_a_killed_writers_temporary_file_goes(tmp_path, engine):
    """Two checkouts can share the folder: a file named for other code is not removed by a
    store (only the size bound removes files). A temporary file older than ten minutes (its
    writer was killed) goes; a younger one (a write in progress) stays."""
    import os
    import time

    FuzzySurface(engine, n=41, cache_dir=tmp_path)
    (mine,) = tmp_path.glob("fuzzy-surface-*.npz")
    code = mine.name[len("fuzzy-surface-"):].split("-")[0]
    theirs = tmp_path / f"fuzzy-surface-{'0' * len(code)}-{'1' * 32}.npz"
    theirs.write_bytes(mine.read_bytes())
    killed = tmp_path / ".fuzzy-surface-0123-abcd.npz"
    writing = tmp_path / ".fuzzy-surface-4567-efgh.npz"
    for f in (killed, writing):
        f.write_bytes(b"half a file")
    old = time.time() - 601
    os.utime(killed, (old, old))
    (tmp_path / "notes.txt").write_text("mine\n")
    FuzzySurface(engine, n=81, cache_dir=tmp_path)
    left = {p.name for p in tmp_path.iterdir()}
    assert {theirs.name, mine.name, writing.name, "notes.txt"} <= left and killed.name not in left
    assert len([n for n in left if n.startswith("fuzzy-surface-")]) == 3


def test_a_folder_that_cannot_hold_the_cache_costs_nothing_but_the_computation(tmp_path, engine, recwarn):
    """A cache folder that cannot be made (its parent is a file) is not used, without a
    warning: the surface is computed, as with no cache."""
    blocker = tmp_path / "file"
    blocker.write_text("x\n")
    s = FuzzySurface(engine, n=41, cache_dir=blocker / "cache")
    assert not s.from_cache and blocker.read_text() == "x\n"
    assert not [w for w in recwarn if "surface" in str(w.message)]
    _same_surface(s, FuzzySurface(engine, n=41, cache_dir=None))


def test_the_surfaces_folder_is_the_users_and_off_with_the_cache(tmp_path, engine, monkeypatch):
    """The user's cache folder, in a campaign too (its folder is not the surfaces'), and
    nothing read or stored with the cache off (``--no-cache``)."""
    from autopilot.plant.cache import settings

    monkeypatch.setenv("AUTOPILOT_CACHE_DIR", str(tmp_path / "user"))
    stored = tmp_path / "user" / "surfaces"
    first = FuzzySurface(engine, n=41)
    assert not first.from_cache and len(list(stored.glob("*.npz"))) == 1
    assert FuzzySurface(engine, n=41).from_cache
    with settings(folder=tmp_path / "campaign" / "cache"):
        assert FuzzySurface(engine, n=41).from_cache
        assert not (tmp_path / "campaign").exists()
    with settings(enabled=False):
        off = FuzzySurface(engine, n=41)
        assert not off.from_cache and not FuzzySurface(engine, n=81).from_cache
    assert len(list(stored.glob("*.npz"))) == 1   # nothing stored with the cache off
    for s in (first, off):
        _same_surface(s, FuzzySurface(engine, n=41, cache_dir=None))


def _one_rule(engine: FuzzyEngine, out: str) -> FuzzyEngine:
    """The engine with rule (NB, NB)'s dKd changed to ``out``: another surface whose file is
    the same size (the labels are two letters each)."""
    cells = [list(row) for row in engine.rules.cells]
    cells[0][0] = (cells[0][0][0], cells[0][0][1], out)
    return FuzzyEngine(RuleTable(cells=tuple(tuple(r) for r in cells)))


def test_the_cache_keeps_the_most_recently_used_surfaces(tmp_path, engine, monkeypatch):
    """A sweep over the sets stores each surface; the folder keeps SURFACE_CACHE_BYTES of
    them, the least recently used going first (a read counts as a use)."""
    import os
    import time

    from autopilot.controllers import fuzzy

    variants = {k: _one_rule(engine, out) for k, out in enumerate(("NB", "NM", "PS", "PM", "PB", "NS"))}
    files: dict[int, Path] = {}

    def store(k: int, at_s: int) -> None:
        before = set(tmp_path.glob("fuzzy-surface-*.npz"))
        assert not FuzzySurface(variants[k], n=41, cache_dir=tmp_path).from_cache
        (files[k],) = set(tmp_path.glob("fuzzy-surface-*.npz")) - before
        os.utime(files[k], ns=(at_s * 10**9,) * 2)   # a clock that ticks between the uses

    store(0, 0)
    size = files[0].stat().st_size
    monkeypatch.setattr(fuzzy, "SURFACE_CACHE_BYTES", 4 * size)    # room for four
    for k in (1, 2, 3):
        store(k, k)
    assert {f.stat().st_size for f in files.values()} == {size}
    assert set(tmp_path.glob("fuzzy-surface-*.npz")) == set(files.values())   # 4: all kept
    assert FuzzySurface(variants[0], n=41, cache_dir=tmp_path).from_cache     # 0 used:
    assert files[0].stat().st_mtime > time.time() - 600                       # touched
    os.utime(files[0], ns=(4 * 10**9,) * 2)
    store(4, 5)                    # the least recently used, 1, goes
    assert set(tmp_path.glob("fuzzy-surface-*.npz")) == {files[k] for k in (0, 2, 3, 4)}
    store(5, 6)                    # then 2
    assert set(tmp_path.glob("fuzzy-surface-*.npz")) == {files[k] for k in (0, 3, 4, 5)}
    for k in (0, 3, 4, 5):
        s = FuzzySurface(variants[k], n=41, cache_dir=tmp_path)
        assert s.from_cache
        _same_surface(s, FuzzySurface(variants[k], n=41, cache_dir=None))


def test_a_stored_file_must_be_this_code_and_platforms_and_agree_with_it(tmp_path, engine, monkeypatch):
    """The stamps are in the file and in its name, and a read computes the first and the last
    chunk of rows again: a file that another version of the code or another platform wrote
    (or whose values differ from what this process computes, with everything else right) is
    not served."""
    from autopilot.controllers import fuzzy
    from autopilot.files import CacheWarning

    computed = FuzzySurface(engine, n=41, cache_dir=None)
    FuzzySurface(engine, n=41, cache_dir=tmp_path)
    (path,) = tmp_path.glob("fuzzy-surface-*.npz")
    with np.load(path) as z:
        stored = {k: z[k] for k in z.files}
    assert str(stored["code"][()]) == fuzzy._CODE and str(stored["platform"][()]) == fuzzy._platform_stamp()

    # Another platform: another file name, so a miss (the first file stays for its platform).
    monkeypatch.setattr(fuzzy, "_platform_stamp", lambda: "f" * 64)
    other = FuzzySurface(engine, n=41, cache_dir=tmp_path)
    assert not other.from_cache and len(list(tmp_path.glob("fuzzy-surface-*.npz"))) == 2
    monkeypatch.undo()

    def tampered(**change) -> None:
        np.savez(path, **{**stored, **change})
        with pytest.warns(CacheWarning, match=r"fuzzy surface cache: ignoring unreadable"):
            s = FuzzySurface(engine, n=41, cache_dir=tmp_path)
        assert not s.from_cache
        _same_surface(s, computed)

    tampered(platform=np.array("e" * 64))
    tampered(code=np.array("d" * 64))
    for row in (0, 40):                    # inside the first chunk, and the last row
        values = stored["values"].copy()
        values[row, 7, 1] = np.nextafter(values[row, 7, 1], 2.0)   # one ulp
        tampered(values=values)
    assert FuzzySurface(engine, n=41, cache_dir=tmp_path).from_cache      # replaced: a hit


def test_no_home_folder_means_no_cache_not_an_error(tmp_path):
    """With no HOME and a user the password database does not know (a container run as an
    arbitrary uid), Path.home() raises: the surface is computed, and nothing is said. The
    child imports as root, then becomes uid 54321, which has no passwd entry."""
    import os
    import pwd
    import subprocess
    import sys

    if os.geteuid() != 0:
        pytest.skip("needs root to become a uid with no passwd entry")
    try:
        pwd.getpwuid(54321)
        pytest.skip("uid 54321 has a passwd entry here")
    except KeyError:
        pass
    code = ("import os, warnings\n"
            "from autopilot.controllers.fuzzy import FuzzySurface, FuzzyEngine, load_rule_table, "
            "surface_cache_dir\n"
            "engine = FuzzyEngine(load_rule_table())\n"
            "os.setuid(54321)\n"
            "warnings.simplefilter('error')\n"
            "from autopilot.files import default_cache_dir\n"
            "assert default_cache_dir() is None and surface_cache_dir() is None\n"
            "s = FuzzySurface(engine, n=41)\n"
            "print(s.from_cache, s.values.shape)\n")
    env = {k: v for k, v in os.environ.items()
           if k not in ("HOME", "XDG_CACHE_HOME", "AUTOPILOT_CACHE_DIR")}
    env["PYTHONPATH"] = str(REPO)
    r = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False (41, 41, 3)"


def test_processes_sharing_the_folder_store_read_and_prune_it_at_once(tmp_path):
    """Three processes store, read and prune one folder at the same time (Dask workers,
    pytest-xdist): no error, no warning, every surface bit for bit the computed one."""
    import os
    import subprocess
    import sys

    code = ("import sys, warnings\n"
            "warnings.simplefilter('error')\n"
            "from autopilot.controllers import fuzzy\n"
            "from autopilot.controllers.fuzzy import FuzzySurface, FuzzyEngine, load_rule_table\n"
            "fuzzy.SURFACE_CACHE_BYTES = 3 * 17_000   # three of the five files (14-17 kB)\n"
            "engine = FuzzyEngine(load_rule_table())\n"
            "hits = 0\n"
            "for k in range(40):\n"
            "    n = 11 + (k * 7 + int(sys.argv[1])) % 5\n"
            "    s = FuzzySurface(engine, n=n, cache_dir=sys.argv[2])\n"
            "    assert s.values.tobytes() == FuzzySurface(engine, n=n, cache_dir=None).values.tobytes()\n"
            "    hits += s.from_cache\n"
            "print(hits)\n")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    folder = tmp_path / "shared"
    procs = [subprocess.Popen([sys.executable, "-c", code, str(i), str(folder)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(3)]
    hits = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        hits.append(int(out))
    assert sum(hits) > 0                 # surfaces were read, not only computed and pruned
    assert len(list(folder.glob("fuzzy-surface-*.npz"))) <= 4   # the bound held (3 + newest)
    assert not list(folder.glob(".fuzzy-surface-*"))        # no temporary file left behind


def test_a_blas_kernel_chosen_at_run_time_is_another_platform(tmp_path):
    """OPENBLAS_CORETYPE picks OpenBLAS's kernels when NumPy starts, and other kernels sum
    the centroids to other bits: a process under another choice does not read the
    surfaces of this one, and reads its own."""
    import os
    import subprocess
    import sys

    code = ("import sys, hashlib\n"
            "from autopilot.controllers.fuzzy import FuzzySurface, FuzzyEngine, load_rule_table\n"
            "s = FuzzySurface(FuzzyEngine(load_rule_table()), n=41, cache_dir=sys.argv[1])\n"
            "print(s.from_cache, hashlib.sha256(s.values.tobytes()).hexdigest())\n")

    def child(coretype: str | None) -> tuple[bool, str]:
        env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
        env["PYTHONPATH"] = str(REPO)
        if coretype:
            env["OPENBLAS_CORETYPE"] = coretype
        r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], env=env,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        hit, digest = r.stdout.split()
        return hit == "True", digest

    assert child(None)[0] is False
    native = child(None)
    assert native[0] is True
    first = child("Prescott")
    assert first[0] is False                       # not served the native kernels' surface
    assert child("Prescott") == (True, first[1])   # its own, read back
    assert child(None) == native
