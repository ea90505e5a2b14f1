"""The code's structure: no import cycle between the project's modules, no over-long function without a reason."""

import ast
from pathlib import Path

PROJECT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "agent", "lab_sim", "deploy")
MAX_LINES = 60
REASON = "# long:"  # a function longer than MAX_LINES says why in a comment starting with this


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in (PROJECT / pkg).rglob("*.py"):
            parts = list(f.relative_to(PROJECT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """Every project module imported anywhere in the file (function-local imports included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name:
                found.add(name)
    return found


def test_no_import_cycle():
    modules = _modules()
    graph = {m: _imports(f, modules) - {m} for m, f in modules.items()}
    state: dict[str, int] = {}
    cycles = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for dep in sorted(graph[m]):
            if state.get(dep) == 1:
                cycles.append(" -> ".join(stack[stack.index(dep):] + [dep]))
            elif dep not in state:
                visit(dep, stack + [dep])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_core_packages_do_not_import_the_shells_above_them():
    modules = _modules()
    for m, f in modules.items():
        deps = _imports(f, modules)
        if m.startswith("common"):
            assert not any(d.split(".")[0] in ("agent", "lab_sim", "deploy") for d in deps), (m, deps)
        if m.startswith(("agent", "lab_sim")):
            assert not any(d.startswith("deploy") for d in deps), (m, deps)


def test_no_function_over_the_limit_without_a_reason():
    long = []
    for m, f in _modules().items():
        lines = f.read_text().splitlines()
        for node in ast.walk(ast.parse("\n".join(lines))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                body = "\n".join(lines[node.lineno - 1:node.end_lineno])
                if n > MAX_LINES and REASON not in body:
                    long.append(f"{m}.{node.name}: {n} lines")
    assert not long, f"functions over {MAX_LINES} lines without a `{REASON}` comment: {long}"
