"""The package layering (DESIGN, issue 15): no import cycle anywhere in ``fusion/``, ``factors/``,
``logs/``, and no arrow across the layers that are kept apart.

Every ``import`` / ``from ... import`` statement of every module counts, wherever it stands (module
level, inside a function, under ``if TYPE_CHECKING``): a function-level import only postpones a cycle
to the first call, it does not remove it. The graph is built from the source with ``ast`` (nothing is
imported, so gtsam is not needed to check it). Strongly connected components come from
``scipy.sparse.csgraph`` (Tarjan's algorithm, a dependency already); each one is named by a shortest
cycle through it, so the failure message is the chain to cut.

Written here rather than with grimp / import-linter: neither is a dependency, and the rules below are
three lines each; the resolution of ``from pkg import name`` (a submodule or an attribute of the
package) is the same as Python's.
"""
from __future__ import annotations

import ast
from collections import deque
from pathlib import Path

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fusion", "factors", "logs")

# (importer prefix, imported prefix): a module under the first never imports one under the second
FORBIDDEN = (
    ("factors", "logs"), ("factors", "fusion.cli"), ("factors", "fusion.simulate"),
    ("fusion.estimators", "logs"), ("fusion.estimators", "fusion.cli"), ("fusion.estimators", "fusion.simulate"),
    ("logs", "fusion.estimators"),
)


def module_files(root: Path, packages=PACKAGES) -> dict[str, Path]:
    """Dotted module name -> source file, for every ``.py`` under the packages (recursively)."""
    out = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _resolve(name: str, modules) -> str | None:
    """The longest prefix of dotted ``name`` that is a module of the tree (None: outside it)."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return candidate
        parts.pop()
    return None


def imports_of(module: str, path: Path, modules, external: set | None = None) -> set[str]:
    """The modules of the tree that ``module`` imports, from every import statement in its source (the
    top-level names of the imports from outside the tree go into ``external`` when given)."""
    is_package = path.name == "__init__.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:   # relative: strip the module's own name (not for a package) then level - 1 more
                base = module.split(".")
                drop = node.level - (1 if is_package else 0)
                base = base[:len(base) - drop] if drop else base
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module
            # `from pkg import name`: the submodule pkg.name when there is one, else the package itself
            targets = [f"{stem}.{alias.name}" if f"{stem}.{alias.name}" in modules else stem
                       for alias in node.names]
        else:
            continue
        for target in targets:
            resolved = _resolve(target, modules)
            if resolved is not None and resolved != module:
                out.add(resolved)
            elif resolved is None and external is not None and target:
                external.add(target.split(".")[0])
    return out


def import_graph(root: Path = ROOT, packages=PACKAGES) -> dict[str, set[str]]:
    modules = module_files(root, packages)
    return {m: imports_of(m, p, modules) for m, p in modules.items()}


def reaches(graph: dict[str, set[str]], external: dict[str, set[str]], module: str, package: str) -> list[str]:
    """A shortest import chain from ``module`` to a module that imports the outside ``package`` ([] if none)."""
    parent = {module: None}
    queue = deque([module])
    while queue:
        node = queue.popleft()
        if package in external[node]:
            chain = [node]
            while parent[chain[-1]] is not None:
                chain.append(parent[chain[-1]])
            return chain[::-1] + [package]
        for nxt in sorted(graph[node]):
            if nxt not in parent:
                parent[nxt] = node
                queue.append(nxt)
    return []


def _shortest_cycle(graph, members: set[str]) -> list[str]:
    """A shortest cycle inside one strongly connected component, as [a, b, ..., a]."""
    best = None
    for start in sorted(members):
        parent = {start: None}
        queue = deque([start])
        while queue:
            node = queue.popleft()
            for nxt in sorted(graph[node] & members):
                if nxt == start:     # node closes the loop: walk the parents back to start
                    path = [node]
                    while parent[path[-1]] is not None:
                        path.append(parent[path[-1]])
                    cycle = path[::-1] + [start]
                    if best is None or len(cycle) < len(best):
                        best = cycle
                    queue.clear()
                    break
                if nxt not in parent:
                    parent[nxt] = node
                    queue.append(nxt)
    return best


def find_cycles(graph: dict[str, set[str]]) -> list[tuple[set[str], list[str]]]:
    """Every strongly connected component with more than one module: (its modules, a shortest cycle)."""
    names = sorted(graph)
    index = {n: i for i, n in enumerate(names)}
    rows = [index[a] for a in names for b in graph[a] if b in index]
    cols = [index[b] for a in names for b in graph[a] if b in index]
    adjacency = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(names), len(names)))
    _, labels = connected_components(adjacency, directed=True, connection="strong")
    out = []
    for label in np.unique(labels):
        members = {names[i] for i in np.flatnonzero(labels == label)}
        if len(members) > 1:
            out.append((members, _shortest_cycle(graph, members)))
    return sorted(out, key=lambda c: c[1])


def _under(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def forbidden_arrows(graph: dict[str, set[str]], rules=FORBIDDEN) -> list[str]:
    return sorted(f"{a} -> {b}" for a, targets in graph.items() for b in targets
                  for src, dst in rules if _under(a, src) and _under(b, dst))


def _cycle_report(cycles) -> str:
    return "\n".join(f"  {' -> '.join(cycle)}   (component of {len(members)}: {', '.join(sorted(members))})"
                     for members, cycle in cycles)


# --- the checker itself can fail ----------------------------------------------------------------

def _write_tree(root: Path, files: dict[str, str]):
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_checker_finds_a_function_level_cycle_and_names_it(tmp_path):
    # a -> b at module level, b -> c inside a function, c -> a through `from pkg import a`:
    # one cycle of three, hidden from a plain `import pkg.a` by the function-level import
    _write_tree(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": "from pkg.b import thing\n",
        "pkg/b.py": "def thing():\n    from pkg import c\n    return c\n",
        "pkg/c.py": "from . import a\n",
        "pkg/d.py": "import pkg.a\n",           # imports into the cycle, not part of it
        "other/__init__.py": "",
        "other/x.py": "import numpy\nfrom pkg.sub import nothing\n",   # outside modules and a missing one: no edge
    })
    graph = import_graph(tmp_path, ("pkg", "other"))
    assert graph["pkg.b"] == {"pkg.c"}
    assert graph["pkg.c"] == {"pkg.a"}
    assert graph["other.x"] == {"pkg"}
    cycles = find_cycles(graph)
    assert len(cycles) == 1
    members, cycle = cycles[0]
    assert members == {"pkg.a", "pkg.b", "pkg.c"}
    assert cycle == ["pkg.a", "pkg.b", "pkg.c", "pkg.a"]


def test_checker_finds_a_forbidden_arrow(tmp_path):
    _write_tree(tmp_path, {
        "fusion/__init__.py": "",
        "fusion/estimators/__init__.py": "",
        "fusion/estimators/mekf.py": "def f():\n    from fusion.simulate.profiles import lowpass_delay_s\n",
        "fusion/simulate/__init__.py": "",
        "fusion/simulate/profiles.py": "from fusion.estimators import mekf\n",
        "logs/__init__.py": "",
    })
    graph = import_graph(tmp_path)
    assert forbidden_arrows(graph) == ["fusion.estimators.mekf -> fusion.simulate.profiles"]
    assert [c for _, c in find_cycles(graph)] == [
        ["fusion.estimators.mekf", "fusion.simulate.profiles", "fusion.estimators.mekf"]]


# --- the tree -----------------------------------------------------------------------------------

# Cycles known and being cut (listed exactly: any other cycle fails, and a listed one that is gone fails too,
# so the list is emptied as they are removed). Empty: the tree has none.
CYCLES_BEING_REMOVED: tuple = ()


def test_tree_has_no_import_cycle():
    cycles = find_cycles(import_graph())
    new = [(members, cycle) for members, cycle in cycles if frozenset(members) not in CYCLES_BEING_REMOVED]
    assert not new, "import cycles (cut one arrow of each):\n" + _cycle_report(new)
    gone = set(CYCLES_BEING_REMOVED) - {frozenset(members) for members, _ in cycles}
    assert not gone, ("cycles listed in CYCLES_BEING_REMOVED are gone; delete them from the list: "
                      + "; ".join(", ".join(sorted(c)) for c in gone))


# The filters written in numpy / numba and what they are built from never load gtsam (issue 15), at import
# or at any call: the MEKF, the thesis filter, their problem, alignment, rotations and gravity windows.
NO_GTSAM = ("fusion.attitude", "fusion.constants", "fusion.sensors", "fusion.gaps", "fusion.estimators.base",
            "fusion.estimators.mekf_config", "fusion.estimators.mekf_kernels", "fusion.estimators.mekf_numpy",
            "fusion.estimators.mekf", "fusion.estimators.mekf_bank", "fusion.estimators.thesis_kf",
            "fusion.estimators.problem", "fusion.estimators.stillness", "fusion.estimators.alignment",
            "fusion.estimators.rotations", "fusion.estimators.gravity_windows", "fusion.estimators.bias_init")
NO_GTSAM_PENDING: dict = {}     # module -> what still pulls gtsam in (listed exactly; empty: none)


def test_numpy_filters_never_import_gtsam():
    modules = module_files(ROOT)
    external = {m: set() for m in modules}
    graph = {m: imports_of(m, p, modules, external[m]) for m, p in modules.items()}
    chains = {m: reaches(graph, external, m, "gtsam") for m in NO_GTSAM}
    new = {m: c for m, c in chains.items() if c and m not in NO_GTSAM_PENDING}
    assert not new, "gtsam reached from numpy-only modules:\n  " + "\n  ".join(" -> ".join(c) for c in new.values())
    gone = sorted(m for m, c in NO_GTSAM_PENDING.items() if not chains[m])
    assert not gone, f"no longer reach gtsam, delete from NO_GTSAM_PENDING: {gone}"


def test_checker_follows_an_import_chain_to_an_outside_package(tmp_path):
    _write_tree(tmp_path, {"pkg/__init__.py": "", "pkg/a.py": "def f():\n    from pkg import b\n",
                           "pkg/b.py": "import pkg.c\n", "pkg/c.py": "import gtsam.noiseModel\n",
                           "pkg/d.py": "import numpy\n"})
    modules = module_files(tmp_path, ("pkg",))
    external = {m: set() for m in modules}
    graph = {m: imports_of(m, p, modules, external[m]) for m, p in modules.items()}
    assert reaches(graph, external, "pkg.a", "gtsam") == ["pkg.a", "pkg.b", "pkg.c", "gtsam"]
    assert reaches(graph, external, "pkg.d", "gtsam") == []


def test_tree_has_no_forbidden_import():
    arrows = forbidden_arrows(import_graph())
    assert not arrows, ("forbidden imports (factors/ and fusion/estimators/ never import logs/, fusion.cli* or "
                        "fusion.simulate; logs/ never imports fusion.estimators):\n  " + "\n  ".join(arrows))


if __name__ == "__main__":   # `python tests/test_imports.py`: print the graph's cycles and forbidden arrows
    g = import_graph()
    print(_cycle_report(find_cycles(g)) or "no cycle")
    print("\n".join(forbidden_arrows(g)) or "no forbidden arrow")
