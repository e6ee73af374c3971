"""The house rules, read from the code's AST: layers import only downwards, no import circles (imports inside
functions included), project imports at module top, modules of one concept (<= 500 lines), docs that speak of the
project only."""

import ast
import functools
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
INFRA = {"errors", "cache", "host_threads", "xla_options", "distributed", "files"}
MAX_LINES = 500


def _modules() -> dict[str, Path]:
    mods = {}
    for base, pkg in ((ROOT / "jaxdrive", "jaxdrive"), (ROOT / "kernels", "jaxdrive.kernels")):
        for p in base.rglob("*.py"):
            parts = [pkg, *p.relative_to(base).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = p
    return mods


MODS = _modules()


def _resolve(name: str) -> str | None:
    while name and name not in MODS:
        name = name.rpartition(".")[0]
    return name or None


def _imports(mod: str) -> list[tuple[str, bool, int]]:
    """(imported project module, inside a function?, line) for every import statement of ``mod``."""
    p = MODS[mod]
    pkg = mod if p.name == "__init__.py" else mod.rpartition(".")[0]
    out = []

    def visit(node, in_func):
        for ch in ast.iter_child_nodes(node):
            f = in_func or isinstance(ch, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
            names = []
            if isinstance(ch, ast.Import):
                names = [a.name for a in ch.names]
            elif isinstance(ch, ast.ImportFrom):
                if ch.level:
                    b = pkg.split(".")
                    base = ".".join(b[: len(b) - ch.level + 1] + ([ch.module] if ch.module else []))
                else:
                    base = ch.module or ""
                names = [f"{base}.{a.name}" for a in ch.names]  # a submodule, else resolves to ``base``
            for n in names:
                r = _resolve(n) if n.startswith("jaxdrive") else None
                if r and r != mod and not (p.name == "__init__.py" and r.startswith(mod + ".")):
                    out.append((r, in_func, ch.lineno))
            visit(ch, f)

    visit(ast.parse(p.read_text()), False)
    return out


@functools.cache
def edges() -> dict:
    """{module: _imports(module)}, parsed at first use (not at collection, which every worker repeats)."""
    return {m: _imports(m) for m in MODS}


def layer(mod: str) -> tuple[int, str]:
    """(rank, group): kernels 0 < domain 1 < sim 2 < scenarios 3 < workflows/env/rl/paper/gym 4 < commands 5;
    infra is -1 (importable by every layer, imports only infra)."""
    parts = mod.split(".")
    top = parts[1] if len(parts) > 1 else ""
    if top == "kernels":
        return 0, "kernels"
    if top in INFRA:
        return -1, "infra"
    if top == "sim":
        return 2, "sim"
    if top == "scenarios":
        return 3, "scenarios"
    if top == "workflows":
        return 4, ".".join(parts[:3])
    if top in ("env", "rl", "paper", "gym"):
        return 4, top
    if top in ("commands", "cli") or mod == "jaxdrive":
        return 5, "commands"
    return 1, "domain"


def test_the_module_map_sees_the_whole_package():
    assert {"jaxdrive.kernels.vehicle", "jaxdrive.sim", "jaxdrive.cli", "jaxdrive.files"} <= set(MODS)
    assert layer("jaxdrive.kernels.tire")[0] < layer("jaxdrive.params")[0] < layer("jaxdrive.sim.physics")[0]
    assert layer("jaxdrive.sim.rollout")[0] < layer("jaxdrive.scenarios.dist")[0] < layer("jaxdrive.workflows.tune")[0]


@pytest.mark.parametrize("mod", sorted(MODS))
def test_imports_go_down_the_layers(mod):
    rank, group = layer(mod)
    bad = []
    for target, _, line in edges()[mod]:
        t_rank, t_group = layer(target)
        if rank == -1:
            ok = t_rank == -1
        elif t_rank == -1:
            ok = True
        elif rank == 4 and t_rank == 4:
            # a workflow package imports only itself; env/rl/paper/gym never import a workflow
            ok = t_group == group or (not group.startswith("jaxdrive.workflows")
                                      and not t_group.startswith("jaxdrive.workflows"))
        else:
            ok = t_rank <= rank
        if not ok:
            bad.append(f"line {line}: {target} ({t_group})")
    assert not bad, f"{mod} ({group}) imports upward or sideways: {bad}"


def test_no_import_circles():
    graph = {m: {t for t, _, _ in e} for m, e in edges().items()}
    index, low, stack, on, circles, counter = {}, {}, [], set(), [], [0]

    def strong(v):  # Tarjan
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strong(w)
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
                circles.append(sorted(comp))

    for v in graph:
        if v not in index:
            strong(v)
    assert circles == []


def test_project_imports_at_module_top():
    local = [f"{MODS[m].relative_to(ROOT)}:{line} imports {t}" for m, e in edges().items() for t, f, line in e if f]
    assert local == []


def test_modules_keep_to_one_concept():
    big = {str(p.relative_to(ROOT)): n for p in MODS.values() if (n := p.read_text().count("\n")) > MAX_LINES}
    assert big == {}


S, SP = "session", "SPEC"  # split so that this file does not match its own pattern
HISTORY = re.compile("|".join([rf"\b(this|previous|latest|earlier|in this) {S}", r"\bissue #?\d+", "earlier" + " name",
                               "used" + " to be", rf"{SP}\.md", f"{SP} §"]), re.I)


def test_code_and_docs_speak_of_the_project_only():
    paths = [*ROOT.glob("jaxdrive/**/*.py"), *ROOT.glob("kernels/*.py"), *ROOT.glob("experiments/**/*.py"),
             *ROOT.glob("tests/*.py"), *ROOT.glob("docs/*.md"), ROOT / "README.md", ROOT / "Makefile"]
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in paths
            for i, line in enumerate(p.read_text(errors="ignore").splitlines(), 1) if HISTORY.search(line)]
    assert hits == []


def test_docs_cited_by_the_code_exist():
    cited = set()
    for p in [*ROOT.glob("jaxdrive/**/*.py"), *ROOT.glob("kernels/*.py")]:
        cited |= set(re.findall(r"docs/([\w.-]+\.md)", p.read_text()))
    assert cited and all((ROOT / "docs" / name).is_file() for name in cited), cited
    model = (ROOT / "docs" / "model.md").read_text()
    for sec in range(1, 9):
        assert re.search(rf"^## §{sec} ", model, re.M), f"docs/model.md lacks section §{sec}"


def test_readme_is_for_users():
    text = (ROOT / "README.md").read_text()
    assert text.count("\n") <= 200
    assert "make demo" in text and "make test" in text and "docs/performance.md" in text
