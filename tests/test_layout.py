"""The package's import graph has no circle (function-local imports count), and no module of
``tsopt`` names a private attribute of numpy, scipy, torchdiffeq or cma."""

from __future__ import annotations

import ast
from pathlib import Path

TSOPT = Path(__file__).resolve().parents[1] / "tsopt"


def _modules() -> dict[str, Path]:
    out = {}
    for path in TSOPT.rglob("*.py"):
        name = ".".join(path.relative_to(TSOPT.parent).with_suffix("").parts)
        out[name[: -len(".__init__")] if name.endswith(".__init__") else name] = path
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The tsopt modules ``name`` imports, anywhere in its body (``if TYPE_CHECKING:`` left out)."""
    tree = ast.parse(path.read_text())
    skip = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
            for n in ast.walk(node)}
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([node.module] if node.module else []))
            targets = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in modules] or [base]
        elif isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            continue
        for t in targets:
            # a package's own submodules are part of it, not an edge back to it
            if t in modules and t != name and not (path.name == "__init__.py" and t.startswith(name + ".")):
                found.add(t)
    return found


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in edges:
        if v not in index:
            visit(v)
    return out


def test_no_import_circle_anywhere_in_tsopt():
    modules = _modules()
    edges = {name: _imports(name, path, modules) for name, path in modules.items()}
    assert sum(len(e) for e in edges.values()) > 100  # the graph was read
    assert _cycles(edges) == []


def test_the_checker_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_private_name_of_a_dependency():
    """``from scipy.integrate._ivp import ...``, ``torchdiffeq._impl``, ``cma.<module>._Logger``: a
    dependency's private names break without notice (numbakit-ode broke on one of scipy's)."""
    offenders = []
    for path in TSOPT.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                root = node.module.split(".")[0]
                if root in ("scipy", "torchdiffeq", "cma", "numpy", "numba") and (
                        any(part.startswith("_") for part in node.module.split("."))
                        or any(a.name.startswith("_") for a in node.names)):
                    offenders.append(f"{path.name}: from {node.module} import ...")
            elif isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                base = node.value
                while isinstance(base, ast.Attribute):
                    base = base.value
                if isinstance(base, ast.Name) and base.id in ("scipy", "torchdiffeq", "cma", "np", "numpy", "numba", "torch"):
                    offenders.append(f"{path.name}: {ast.unparse(node)}")
    assert offenders == []
