"""Imports run one way: nabrt.common <- nabrt.brt_cache <- nabrt.services <- nabrt (the package face).

Every module of the tree is parsed with ``ast`` (no import is executed) and every import it holds is
read: module-level ones and function-local (lazy) ones alike, ``from . import x`` too. File paths map
to module names through pyproject's ``package-dir`` (``common/x.py`` -> ``nabrt.common.x``). Checked:

* no cycle in the module graph (a package's ``__init__`` importing its own submodules is not an
  edge of a cycle: importing the package runs it first anyway);
* no import from a lower layer to a higher one;
* outside ``nabrt/``, nothing imports the face (``nabrt`` itself or ``nabrt.api``);
* no service package (one with a ``service.py`` shell) imports another service's shell.
"""

from __future__ import annotations

import ast
import tomllib
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FACE = frozenset({"nabrt", "nabrt.api"})
LAYERS = (("nabrt.common", 0), ("nabrt.data", 0), ("nabrt.brt_cache", 1), ("nabrt.services", 2))


@dataclass(frozen=True)
class Import:
    source: str  # importing module
    target: str  # imported module (the most specific module of the tree it names)
    line: int


def package_dirs(root: Path = ROOT) -> dict[str, Path]:
    """pyproject's ``[tool.setuptools] package-dir``: package name -> folder."""
    cfg = tomllib.loads((root / "pyproject.toml").read_text())
    mapping = cfg["tool"]["setuptools"]["package-dir"]
    return {name: root / folder for name, folder in mapping.items()}


def module_files(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the tree by its installed name (``__init__.py`` gives the package's name)."""
    dirs = package_dirs(root)
    out: dict[str, Path] = {}
    for pkg, folder in dirs.items():
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(folder).with_suffix("")
            parts = list(rel.parts)
            if "__pycache__" in parts or any(not p.isidentifier() for p in parts):
                continue
            if parts[-1] == "__init__":
                parts = parts[:-1]
            name = ".".join([pkg, *parts])
            if name in out and out[name] != path:
                raise AssertionError(f"{name} is both {out[name]} and {path}")
            out[name] = path
    return out


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def _known(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of ``name`` that is a module of the tree (None when it is not ours)."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        cand = ".".join(parts[:n])
        if cand in modules:
            return cand
    return None


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> list[Import]:
    """Every import in ``path`` (anywhere in the file) that names a module of the tree."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if _is_package(path) else module.rpartition(".")[0]
    out: list[Import] = []

    def add(name: str, line: int) -> None:
        target = _known(name, modules)
        if target is not None and target != module:
            out.append(Import(module, target, line))

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".")
                if node.level - 1 > len(base_parts) - 1:
                    raise AssertionError(f"{path}:{node.lineno}: relative import above the top package")
                base = ".".join(base_parts[: len(base_parts) - (node.level - 1)])
                base = f"{base}.{node.module}" if node.module else base
            else:
                base = node.module or ""
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                if alias.name != "*" and sub in modules:
                    add(sub, node.lineno)  # from pkg import module
                else:
                    add(base, node.lineno)  # from module import name
    return out


def import_graph(root: Path = ROOT) -> tuple[dict[str, Path], list[Import]]:
    modules = module_files(root)
    edges = [imp for name, path in modules.items() for imp in imports_of(name, path, modules)]
    return modules, edges


def layer_of(module: str) -> int:
    if module in FACE or not any(module == p or module.startswith(p + ".") for p, _ in LAYERS):
        return 3 if module in FACE else -1  # -1: the package face's helpers (nabrt._version, ...)
    return max(lvl for p, lvl in LAYERS if module == p or module.startswith(p + "."))


def find_cycles(nodes: set[str], edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    comps: list[list[str]] = []
    counter = 0
    for start in sorted(nodes):
        if start in index:
            continue
        work = [(start, iter(sorted(edges.get(start, ()))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            nxt = next(it, None)
            if nxt is not None:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(edges.get(nxt, ())))))
                elif nxt in on_stack:
                    low[v] = min(low[v], index[nxt])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    comps.append(sorted(comp))
    return comps


def cycle_path(comp: list[str], edges: dict[str, set[str]]) -> list[str]:
    """One concrete cycle through the component's first module (for the failure message)."""
    members = set(comp)
    start = comp[0]
    prev: dict[str, str] = {}
    frontier = [start]
    seen = {start}
    while frontier:
        nxt_frontier = []
        for v in frontier:
            for w in sorted(edges.get(v, ())):
                if w not in members:
                    continue
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return [start, *reversed(path[:-1]), start] if len(path) > 1 else [start, v, start]
                if w not in seen:
                    seen.add(w)
                    prev[w] = v
                    nxt_frontier.append(w)
        frontier = nxt_frontier
    return comp


def cycle_edges(imports: list[Import]) -> dict[str, set[str]]:
    """The graph the cycle check walks: a package importing its own submodules is left out."""
    edges: dict[str, set[str]] = {}
    for imp in imports:
        if imp.target.startswith(imp.source + "."):
            continue
        edges.setdefault(imp.source, set()).add(imp.target)
    return edges


def _service_package(module: str, modules: dict[str, Path]) -> str | None:
    """The service package ``module`` belongs to: a package under nabrt.services with a ``service.py``
    shell (evaluation, which drives a whole stack, has none and is no service)."""
    parts = module.split(".")
    if len(parts) >= 4 and parts[:2] == ["nabrt", "services"]:
        pkg = ".".join(parts[:3])
        return parts[2] if f"{pkg}.service" in modules else None
    return None


@pytest.fixture(scope="module")
def graph() -> tuple[dict[str, Path], list[Import]]:
    return import_graph()


def test_the_walk_sees_the_tree(graph: tuple[dict[str, Path], list[Import]]) -> None:
    modules, imports = graph
    for name in (
        "nabrt",
        "nabrt.common.keys",
        "nabrt.brt_cache",
        "nabrt.services.arbiter.service",
        "nabrt.services.pipeline",
    ):
        assert name in modules, name
    assert modules["nabrt.common.keys"] == ROOT / "common" / "keys.py"
    # a lazy import inside a function is seen (the arbiter shell builds its service that way)
    pairs = {(i.source, i.target) for i in imports}
    assert ("nabrt.services.arbiter.service", "nabrt.common.service") in pairs
    assert ("nabrt.services.pipeline", "nabrt.brt_cache.cache") in pairs
    assert layer_of("nabrt.common.keys") < layer_of("nabrt.brt_cache.lookup") < layer_of("nabrt.services.cli")
    assert layer_of("nabrt.services.cli") < layer_of("nabrt.api")


def test_the_walk_reads_lazy_and_relative_imports(tmp_path: Path) -> None:
    (tmp_path / "pyproject.toml").write_text(
        '[tool.setuptools]\npackage-dir = { "nabrt" = "face", '
        '"nabrt.common" = "low", "nabrt.services" = "high" }\n'
    )
    for folder in ("face", "low", "high", "high/svc"):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "__init__.py").write_text("")
    (tmp_path / "low" / "a.py").write_text("def f():\n    from nabrt.services.svc import b\n")
    (tmp_path / "high" / "svc" / "b.py").write_text(
        "from . import c\nfrom .c import x\nfrom .. import top\nimport nabrt.common.a\n"
    )
    (tmp_path / "high" / "svc" / "c.py").write_text("x = 1\n")
    (tmp_path / "high" / "top.py").write_text("")
    modules, imports = import_graph(tmp_path)
    assert modules["nabrt.common.a"] == tmp_path / "low" / "a.py"
    pairs = {(i.source, i.target) for i in imports}
    assert ("nabrt.common.a", "nabrt.services.svc.b") in pairs  # lazy, upward
    assert ("nabrt.services.svc.b", "nabrt.services.svc.c") in pairs  # from . import c / from .c import x
    assert ("nabrt.services.svc.b", "nabrt.services.top") in pairs  # from .. import top
    assert ("nabrt.services.svc.b", "nabrt.common.a") in pairs
    cycles = find_cycles(set(modules), cycle_edges(imports))
    assert cycles == [["nabrt.common.a", "nabrt.services.svc.b"]]
    assert layer_of("nabrt.common.a") < layer_of("nabrt.services.svc.b")


def test_no_import_cycle(graph: tuple[dict[str, Path], list[Import]]) -> None:
    modules, imports = graph
    edges = cycle_edges(imports)
    cycles = find_cycles(set(modules), edges)
    where = {(i.source, i.target): i.line for i in imports}

    def show(comp: list[str]) -> str:
        path = cycle_path(comp, edges)
        steps = [f"{a} (line {where.get((a, b), '?')}) -> {b}" for a, b in pairwise(path)]
        return f"cycle among {len(comp)} modules:\n    " + "\n    ".join(steps)

    assert not cycles, "\n".join(show(c) for c in cycles)


def test_imports_run_one_way(graph: tuple[dict[str, Path], list[Import]]) -> None:
    modules, imports = graph
    face_folder = package_dirs()["nabrt"]
    bad = []
    for imp in imports:
        src, dst = imp.source, imp.target
        if dst in FACE and not modules[src].is_relative_to(face_folder):
            bad.append(f"{src}:{imp.line} imports the package face {dst}")
        elif layer_of(src) >= 0 and layer_of(dst) > layer_of(src):
            bad.append(f"{src}:{imp.line} imports {dst}, a higher layer")
    assert not bad, "\n".join(bad)


def test_no_service_imports_another_services_shell(graph: tuple[dict[str, Path], list[Import]]) -> None:
    modules, imports = graph
    assert _service_package("nabrt.services.arbiter.logic", modules) == "arbiter"
    bad = []
    for imp in imports:
        src_pkg, dst_pkg = _service_package(imp.source, modules), _service_package(imp.target, modules)
        if (
            src_pkg is not None
            and dst_pkg is not None
            and src_pkg != dst_pkg
            and imp.target.endswith(".service")
        ):
            bad.append(f"{imp.source}:{imp.line} imports {imp.target}")
    assert not bad, "\n".join(bad)
