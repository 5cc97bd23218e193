"""The code contracts of issue 13: the import layers of pyproject.toml hold (import-linter),
breaking them is caught, and no function of the package is longer than 80 lines but the frame
loop."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "autopilot"

_LINT = ("import sys; from importlinter.cli import lint_imports; "
         "sys.exit(lint_imports(config_filename='pyproject.toml', no_cache=True, no_logo=True))")


def _lint(root: Path) -> subprocess.CompletedProcess:
    """import-linter on the package under `root` with the contract of its pyproject.toml.

    In a child process: grimp finds the package through the import system, and this process
    has already imported the package from the checkout.
    """
    return subprocess.run([sys.executable, "-c", _LINT], cwd=root, capture_output=True,
                          text=True, timeout=300, env={"PYTHONPATH": str(root), "PATH": ""})


def _copy(tmp_path: Path) -> Path:
    shutil.copytree(PACKAGE, tmp_path / "autopilot", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


def _append(path: Path, text: str) -> None:
    path.write_text(path.read_text() + text)


def test_the_import_contract_holds():
    r = _lint(REPO)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Contracts: 4 kept, 0 broken." in r.stdout


def test_the_packages_keep_their_own_layers(tmp_path):
    """Inside autopilot.log the writer is at the bottom: it must not read logs back."""
    root = _copy(tmp_path)
    _append(root / "autopilot" / "log" / "writer.py",
            "\n\ndef _hidden():\n    from autopilot.log.reader import read_run_log\n    return read_run_log\n")
    r = _lint(root)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "The log package: reader over scan over writer over packer BROKEN" in r.stdout
    assert "autopilot.log.writer is not allowed to import autopilot.log.reader" in r.stdout


def test_a_lower_layer_importing_a_higher_one_breaks_the_layers(tmp_path):
    # The kind of import the issue found: hidden inside a function (metrics -> loop).
    root = _copy(tmp_path)
    _append(root / "autopilot" / "metrics.py",
            "\n\ndef _hidden():\n    from autopilot.loop import run_scenario\n    return run_scenario\n")
    r = _lint(root)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "The command line down to the plant, the metrics and the errors BROKEN" in r.stdout
    assert "autopilot.metrics is not allowed to import autopilot.loop" in r.stdout


def test_the_replay_loop_cycle_breaks_the_contract_again(tmp_path):
    # issue 13: the loop took its metrics helpers from replay while replay.resimulate
    # imported the loop; the helpers now live in run_metrics.
    root = _copy(tmp_path)
    _append(root / "autopilot" / "loop.py",
            "\n\ndef _helpers():\n    from autopilot import replay\n    return replay\n")
    r = _lint(root)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "autopilot.loop is not allowed to import autopilot.replay" in r.stdout
    assert "No cycles are allowed in autopilot." in r.stdout


def test_a_cycle_inside_a_package_breaks_the_acyclic_contract(tmp_path):
    root = _copy(tmp_path)
    _append(root / "autopilot" / "controllers" / "pid.py",
            "\n\ndef _cycle():\n    from autopilot.controllers import fuzzy_pid\n    return fuzzy_pid\n")
    r = _lint(root)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "The command line down to the plant, the metrics and the errors KEPT" in r.stdout
    assert "No cycles are allowed in autopilot.controllers." in r.stdout
    assert "- .pid -> .fuzzy_pid (1 import)" in r.stdout


def test_the_module_graph_has_no_cycle():
    grimp = pytest.importorskip("grimp")
    import networkx as nx

    g = grimp.build_graph("autopilot", cache_dir=None)
    G = nx.DiGraph()
    G.add_nodes_from(g.modules)
    G.add_edges_from((m, i) for m in g.modules for i in g.find_modules_directly_imported_by(m)
                     if m != "autopilot")   # the package's __init__ sits outside the layers
    assert nx.is_directed_acyclic_graph(G), list(nx.simple_cycles(G))[:5]


# ------------------------------------------------------------------------ function length

MAX_FUNCTION_LINES = 80   # docstring not counted
EXEMPT = {("autopilot/loop.py", "_fly")}   # the frame loop: one frame's order of events in one place


def _docstring_lines(node: ast.AST) -> int:
    first = node.body[0]
    if (isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
            and isinstance(first.value.value, str)):
        return first.end_lineno - first.lineno + 1
    return 0


def long_functions(root: Path = REPO) -> list[tuple[str, str, int]]:
    """(module path, qualified name, lines) of every function over MAX_FUNCTION_LINES lines.

    A function's lines run from its first decorator to its last line, nested functions
    included (and counted again on their own), its docstring left out: the rule is about the
    length of the logic, and the numpydoc docstrings the conventions ask for are not logic.
    """
    out = []
    for path in sorted((root / "autopilot").rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        tree = ast.parse(path.read_text(), filename=rel)

        def visit(node, prefix=""):
            for child in ast.iter_child_nodes(node):
                if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    name = f"{prefix}{child.name}"
                    if not isinstance(child, ast.ClassDef):
                        first = min([child.lineno] + [d.lineno for d in child.decorator_list])
                        n = child.end_lineno - first + 1 - _docstring_lines(child)
                        if n > MAX_FUNCTION_LINES and (rel, name) not in EXEMPT:
                            out.append((rel, name, n))
                    visit(child, f"{name}.")
        visit(tree)
    return out


# Written in parallel with the length rule and not yet split (issue 13, named in the notes):
# the list is exact, so a new long function fails the test and so does splitting one of these
# without taking it off the list.
NOT_YET_SPLIT: set = set()


def test_no_function_is_longer_than_80_lines_but_the_frame_loop():
    assert {(f, name) for f, name, _ in long_functions()} == NOT_YET_SPLIT


def test_the_length_rule_sees_a_long_function(tmp_path):
    (tmp_path / "autopilot").mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    doc = '    """' + "\n" * MAX_FUNCTION_LINES + '    """'
    (tmp_path / "autopilot" / "m.py").write_text(
        f"def documented():\n{doc}\n    pass\n\n\ndef long():\n{body}\n")
    assert long_functions(tmp_path) == [("autopilot/m.py", "long", MAX_FUNCTION_LINES + 1)]


def test_every_jsbsim_property_is_named_in_plant_properties():
    """Issue 13: a JSBSim property path is written once, in autopilot/plant/properties.py (the
    aircraft's command properties are the profile's [commands])."""
    import re

    pat = re.compile(r'"(?:velocities|attitude|position|aero|accelerations|atmosphere|ic|'
                     r'propulsion|inertia|simulation|gear|ap)/[A-Za-z0-9_/-]+"')
    where = [f"{p.relative_to(REPO)}:{i}" for p in sorted((REPO / "autopilot").rglob("*.py"))
             if p.name != "properties.py"
             for i, line in enumerate(p.read_text().splitlines(), start=1) if pat.search(line)]
    assert where == []
