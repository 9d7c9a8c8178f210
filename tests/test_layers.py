"""The project's layers: imports point one way (train -> duskill_mjx -> experts -> envs,
each of them -> duskill_base, which imports nothing of ours), no module imports another
that imports it back, function-local imports counted, and no source file is over 600
lines."""

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LAYERS = ("duskill_base", "envs", "experts", "duskill_mjx", "train")  # bottom to top
MAX_LINES = 600


def _modules() -> dict[str, str]:
    """Dotted module name -> file path, for every .py file of the layers."""
    found = {}
    for top in LAYERS:
        for dirpath, dirnames, filenames in os.walk(os.path.join(ROOT, top)):
            dirnames[:] = [d for d in dirnames if d != "__pycache__"]
            for f in filenames:
                if f.endswith(".py"):
                    rel = os.path.relpath(os.path.join(dirpath, f), ROOT)[:-3]
                    name = rel.replace(os.sep, ".")
                    found[name[:-len(".__init__")] if name.endswith(".__init__") else name] = (
                        os.path.join(dirpath, f))
    return found


def _imports(path: str, name: str, modules: dict) -> set[str]:
    """The project modules that ``name`` (at ``path``) imports anywhere in its body. ``from
    pkg import sub`` counts as an import of the submodule ``pkg.sub`` where that is one."""
    is_pkg = path.endswith("__init__.py")
    out = set()
    for node in ast.walk(ast.parse(open(path).read(), path)):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = name if is_pkg else name.rpartition(".")[0]
                for _ in range(node.level - 1):
                    pkg = pkg.rpartition(".")[0]
                base = f"{pkg}.{base}" if base else pkg
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                       for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in modules:  # `import a.b.c` imports a.b.c's closest module
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def _graph():
    modules = _modules()
    return modules, {m: _imports(p, m, modules) for m, p in modules.items()}


def _layer(module: str) -> int:
    return LAYERS.index(module.split(".")[0])


def test_imports_point_down_the_layers():
    _, graph = _graph()
    upward = sorted(f"{m} imports {t}" for m, ts in graph.items() for t in ts
                    if _layer(t) > _layer(m))
    assert not upward, "\n".join(upward)


def test_no_import_cycle_among_the_modules():
    _, graph = _graph()
    # A package's __init__ that imports its own submodules, and those submodules importing
    # their siblings, is no cycle; a submodule that imports its package's __init__ (for a
    # name it re-exports) while that __init__ imports it is one.
    state, cycles = {}, []

    def visit(m, stack):
        state[m] = 1
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycles.append(" -> ".join(stack[stack.index(t):] + [t]))
            elif t not in state:
                visit(t, stack)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
    assert not cycles, "\n".join(cycles)


def test_the_base_module_imports_nothing_of_ours():
    _, graph = _graph()
    leaks = sorted(f"{m} imports {t}" for m, ts in graph.items() if m.startswith("duskill_base")
                   for t in ts if not t.startswith("duskill_base"))
    assert not leaks, "\n".join(leaks)


def test_no_source_file_is_over_600_lines():
    modules, _ = _graph()
    long = sorted(f"{p}: {n} lines" for p in modules.values()
                  if (n := len(open(p).read().splitlines())) > MAX_LINES)
    assert not long, "\n".join(long)


def test_the_checks_see_a_cycle_and_an_upward_import(tmp_path, monkeypatch):
    """The graph these tests read catches what they claim to: a two-module cycle and an
    import of a higher layer, function-local ones included."""
    for top in LAYERS:
        (tmp_path / top).mkdir()
        (tmp_path / top / "__init__.py").write_text("")
    (tmp_path / "envs" / "a.py").write_text("def f():\n    from envs import b\n")
    (tmp_path / "envs" / "b.py").write_text("from envs.a import f\n")
    (tmp_path / "experts" / "c.py").write_text("def g():\n    import train.d\n")
    (tmp_path / "train" / "d.py").write_text("X = 1\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", str(tmp_path))
    import pytest

    with pytest.raises(AssertionError, match="envs.a -> envs.b -> envs.a"):
        test_no_import_cycle_among_the_modules()
    with pytest.raises(AssertionError, match="experts.c imports train.d"):
        test_imports_point_down_the_layers()
