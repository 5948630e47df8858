"""House rules of the package's shape, checked from the source (no JAX import in this process).

1. **Layers.** The README's "What is in the box" diagram is the one list of layers: each line
   that starts with a number opens a layer (0 is the bottom) and names the module prefixes it
   holds, then ``--`` and what it does. A prefix holds its submodules too, except the bare
   ``diffffd``, which is the package root alone. Every module under ``diffffd/`` must belong to
   exactly one layer, and every layer prefix must name a module that exists.
2. **Imports.** Every ``diffffd/**/*.py`` is parsed with :mod:`ast` (nothing is imported) and
   every import of a ``diffffd`` module is collected: module-level ones, and lazy ones inside
   functions. ``from diffffd import X`` targets the root unless ``diffffd.X`` is a module, and
   ``from diffffd._fit import x`` targets the package ``diffffd._fit`` (unless ``x`` is a
   submodule); relative imports are resolved. Imports under ``if TYPE_CHECKING:`` are exempt.
   (a) No module imports a module of a higher layer; lazy imports count here too.
   (b) No import cycles among the modules' *module-level* imports. Lazy (function-level) imports
   do not count for cycles: they run after every module involved has finished importing. A
   package ``__init__`` importing its own submodules is fine on its own; it only closes a cycle
   if one of them imports the package back at module level.
3. **Small functions.** No function or method takes more than 8 parameters (``self``/``cls``
   first in a method not counted), except the public fits of :mod:`diffffd._fit`; and no
   function body (after its docstring) is over 120 lines.
4. **Public names.** Every name in ``diffffd.__all__`` resolves and its docstring (a class's own
   docstring) has a ``>>>`` example; ``import diffffd`` alone does not import JAX (checked in a
   fresh interpreter).
5. **One list of public names.** Once ``diffffd/__init__.pyi`` exists, ``diffffd/__init__.py``
   no longer spells out the public names, ``__all__`` is what the stub re-exports, and every
   re-export in the stub is written ``X as X``.
"""

from __future__ import annotations

import ast
import functools
import inspect
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "diffffd"
README = ROOT / "README.md"

MAX_PARAMETERS = 8
MAX_BODY_LINES = 120
# The public fits take their settings as keywords, on purpose (see docs/method.md §Fitting).
MANY_PARAMETERS_ALLOWED = {"fit", "fit_image", "fit_landmarks", "fit_pose"}
MANY_PARAMETERS_PACKAGE = "diffffd._fit"


# --- the layers, from the README ---------------------------------------------------------------


@dataclass(frozen=True)
class Layer:
    number: int
    name: str
    prefixes: tuple[str, ...]


_MODULE_TOKEN = re.compile(r"diffffd(\.\w+)*")


def _layer_diagram() -> list[str]:
    """The lines of the first ```text block after the README's "What is in the box" heading."""
    lines = README.read_text(encoding="utf-8").splitlines()
    heading = next(i for i, line in enumerate(lines) if line.startswith("## What is in the box"))
    start = next(i for i in range(heading, len(lines)) if lines[i].strip() == "```text")
    end = next(i for i in range(start + 1, len(lines)) if lines[i].strip() == "```")
    return lines[start + 1 : end]


def _parse_layer(text: str) -> Layer:
    """One layer's text (its lines joined): number, name words, module prefixes, ``--``, text."""
    head, dashes, _ = text.partition(" -- ")
    if not dashes:
        raise ValueError(f"layer without ' -- ' before its description: {text!r}")
    number, *words = head.split()
    first = next((i for i, w in enumerate(words) if _MODULE_TOKEN.fullmatch(w)), None)
    if first is None or first == 0:
        raise ValueError(f"layer needs a name and then module prefixes: {text!r}")
    name, prefixes = words[:first], words[first:]
    stray = [w for w in prefixes if not _MODULE_TOKEN.fullmatch(w)]
    if stray:
        raise ValueError(f"not module prefixes {stray} in layer {number}: {text!r}")
    return Layer(int(number), " ".join(name), tuple(prefixes))


@functools.cache
def readme_layers() -> tuple[Layer, ...]:
    """The layers of the README diagram, bottom (0) first."""
    chunks: list[list[str]] = []
    for line in _layer_diagram():
        if re.match(r"\s*\d+\s", line):
            chunks.append([line])
        elif chunks:
            chunks[-1].append(line)
    layers = sorted((_parse_layer(" ".join(chunk)) for chunk in chunks), key=lambda l: l.number)
    return tuple(layers)


def _matches(prefix: str, module: str) -> bool:
    if prefix == "diffffd":  # the package root alone
        return module == "diffffd"
    return module == prefix or module.startswith(prefix + ".")


def layer_of(module: str) -> Layer | None:
    """The layer holding ``module`` (its longest matching prefix), or None."""
    best: tuple[int, Layer] | None = None
    for layer in readme_layers():
        for prefix in layer.prefixes:
            if _matches(prefix, module) and (best is None or len(prefix) > best[0]):
                best = (len(prefix), layer)
    return None if best is None else best[1]


# --- the modules and their imports, from the source ---------------------------------------------


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@functools.cache
def source_modules() -> dict[str, Path]:
    """Every module under diffffd/: dotted name -> file."""
    paths = sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)
    return {_module_name(p): p for p in paths}


@functools.cache
def parsed(module: str) -> ast.Module:
    path = source_modules()[module]
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


@dataclass(frozen=True)
class Import:
    module: str
    target: str
    line: int
    lazy: bool  # inside a function: runs on call, not on import


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _resolve_from(module: str, node: ast.ImportFrom) -> str | None:
    """The absolute module a ``from ... import`` reads from (None if outside diffffd)."""
    if node.level == 0:
        return node.module
    package = (
        module if source_modules()[module].name == "__init__.py" else module.rpartition(".")[0]
    )
    parts = package.split(".")
    if node.level > 1:
        parts = parts[: -(node.level - 1)]
    return ".".join(parts + ([node.module] if node.module else []))


def _targets(module: str, node: ast.Import | ast.ImportFrom) -> list[str]:
    def ours(name: str | None) -> bool:
        return name is not None and (name == "diffffd" or name.startswith("diffffd."))

    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names if ours(alias.name)]
    base = _resolve_from(module, node)
    if not ours(base):
        return []
    targets = []
    for alias in node.names:
        submodule = f"{base}.{alias.name}"
        targets.append(submodule if submodule in source_modules() else base)
    return list(dict.fromkeys(targets))


def _walk_imports(module: str, node: ast.AST, lazy: bool, found: list[Import]) -> None:
    if isinstance(node, (ast.Import, ast.ImportFrom)):
        found += [Import(module, t, node.lineno, lazy) for t in _targets(module, node)]
        return
    if isinstance(node, ast.If) and _is_type_checking(node.test):
        children = node.orelse  # only the TYPE_CHECKING branch is exempt
    else:
        children = list(ast.iter_child_nodes(node))
        lazy = lazy or isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
    for child in children:
        _walk_imports(module, child, lazy, found)


@functools.cache
def imports_of(module: str) -> tuple[Import, ...]:
    found: list[Import] = []
    _walk_imports(module, parsed(module), False, found)
    return tuple(found)


def all_imports() -> list[Import]:
    return [imp for module in source_modules() for imp in imports_of(module)]


def _strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of ``graph`` (node -> successors)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for succ in sorted(graph.get(node, ())):
            if succ not in index:
                visit(succ)
                low[node] = min(low[node], low[succ])
            elif succ in on_stack:
                low[node] = min(low[node], index[succ])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return components


def _where(imp: Import) -> str:
    return f"{source_modules()[imp.module].relative_to(ROOT)}:{imp.line}" + (
        ", lazy" if imp.lazy else ""
    )


def _report(title: str, offenders: list[str]) -> str:
    return f"{title} ({len(offenders)}):\n  " + "\n  ".join(offenders)


# --- 1. layers ---------------------------------------------------------------------------------


def test_readme_layers_are_numbered_from_zero_and_disjoint():
    layers = readme_layers()
    assert [layer.number for layer in layers] == list(range(len(layers))), (
        "the README's layers must be numbered 0, 1, 2, ... with no gaps or repeats"
    )
    prefixes = [p for layer in layers for p in layer.prefixes]
    repeated = sorted({p for p in prefixes if prefixes.count(p) > 1})
    assert not repeated, f"prefixes in more than one layer: {repeated}"


def test_every_module_has_a_layer():
    unplaced = sorted(m for m in source_modules() if layer_of(m) is None)
    assert not unplaced, _report("modules under diffffd/ in no layer of the README", unplaced)


def test_every_layer_prefix_names_a_module():
    modules = source_modules()
    stale = [
        f"{prefix} (layer {layer.number} {layer.name})"
        for layer in readme_layers()
        for prefix in layer.prefixes
        if prefix not in modules
    ]
    assert not stale, _report("README layer prefixes that name no module under diffffd/", stale)


# --- 2. imports --------------------------------------------------------------------------------


def test_imports_go_down_the_layers():
    offenders = []
    for imp in all_imports():
        source, target = layer_of(imp.module), layer_of(imp.target)
        if source is None or target is None:
            if target is None:
                offenders.append(
                    f"{imp.module} -> {imp.target} (target in no layer)  {_where(imp)}"
                )
            continue  # an unplaced importer is reported by test_every_module_has_a_layer
        if target.number > source.number:
            offenders.append(
                f"{imp.module} -> {imp.target} (layer {source.number} -> layer {target.number})"
                f"  {_where(imp)}"
            )
    assert not offenders, _report("imports from a lower layer to a higher one", offenders)


def test_no_import_cycles_at_module_level():
    modules = source_modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    edges: dict[tuple[str, str], Import] = {}
    for imp in all_imports():
        if not imp.lazy and imp.target in modules and imp.target != imp.module:
            graph[imp.module].add(imp.target)
            edges.setdefault((imp.module, imp.target), imp)
    cycles = []
    for component in _strongly_connected(graph):
        if len(component) > 1:
            inside = [
                f"{a} -> {b}  {_where(imp)}"
                for (a, b), imp in sorted(edges.items())
                if a in component and b in component
            ]
            cycles.append(f"{component}:\n    " + "\n    ".join(inside))
    assert not cycles, _report("import cycles among module-level imports", cycles)


# --- 3. parameters and body length ---------------------------------------------------------------


@dataclass(frozen=True)
class Function:
    module: str
    qualname: str
    node: ast.FunctionDef | ast.AsyncFunctionDef
    is_method: bool
    top_level: bool


def _functions(module: str) -> list[Function]:
    found: list[Function] = []

    def walk(node: ast.AST, scope: str, in_class: bool, top: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                qualname = f"{scope}{child.name}"
                found.append(Function(module, qualname, child, in_class, top))
                walk(child, f"{qualname}.", False, False)
            elif isinstance(child, ast.ClassDef):
                walk(child, f"{scope}{child.name}.", True, False)
            else:
                walk(child, scope, in_class, top)

    walk(parsed(module), "", False, True)
    return found


def all_functions() -> list[Function]:
    return [f for module in source_modules() for f in _functions(module)]


def parameter_count(function: Function) -> int:
    args = function.node.args
    positional = [*args.posonlyargs, *args.args]
    count = len(positional) + len(args.kwonlyargs) + (args.vararg is not None)
    count += args.kwarg is not None
    if function.is_method and positional and positional[0].arg in {"self", "cls"}:
        count -= 1
    return count


def body_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """Lines from the first statement after the docstring to the end of the function."""
    body = node.body
    if (
        body
        and isinstance(body[0], ast.Expr)
        and isinstance(body[0].value, ast.Constant)
        and isinstance(body[0].value.value, str)
    ):
        body = body[1:]
    if not body:
        return 0
    first = body[0]
    start = min([first.lineno] + [d.lineno for d in getattr(first, "decorator_list", [])])
    return node.end_lineno - start + 1


def _name(function: Function) -> str:
    path = source_modules()[function.module].relative_to(ROOT)
    return f"{function.module}.{function.qualname} ({path}:{function.node.lineno})"


def _allowed_many_parameters(function: Function) -> bool:
    in_fit = _matches(MANY_PARAMETERS_PACKAGE, function.module)
    return in_fit and function.top_level and function.qualname in MANY_PARAMETERS_ALLOWED


def test_functions_take_at_most_eight_parameters():
    offenders = [
        f"{_name(f)}: {n} parameters"
        for f in all_functions()
        if (n := parameter_count(f)) > MAX_PARAMETERS and not _allowed_many_parameters(f)
    ]
    assert not offenders, _report(
        f"functions with more than {MAX_PARAMETERS} parameters", offenders
    )


def test_function_bodies_are_at_most_120_lines():
    offenders = [
        f"{_name(f)}: {n} lines"
        for f in all_functions()
        if (n := body_lines(f.node)) > MAX_BODY_LINES
    ]
    assert not offenders, _report(f"function bodies over {MAX_BODY_LINES} lines", offenders)


# --- 4. public names ---------------------------------------------------------------------------


def _public_names() -> list[str]:
    import diffffd

    return list(diffffd.__all__)


def test_import_does_not_import_jax():
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    )
    code = "import diffffd, sys; assert 'jax' not in sys.modules, 'import diffffd imported jax'"
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-3000:]


def test_every_public_name_resolves():
    import diffffd

    missing = []
    for name in _public_names():
        try:
            getattr(diffffd, name)
        except Exception as error:  # noqa: BLE001 (report every failure, not the first)
            missing.append(f"{name}: {type(error).__name__}: {error}")
    duplicates = sorted({n for n in _public_names() if _public_names().count(n) > 1})
    assert not missing, _report("names in diffffd.__all__ that do not resolve", missing)
    assert not duplicates, f"names listed twice in diffffd.__all__: {duplicates}"


def _docstring(value: object) -> str:
    if inspect.isclass(value):
        return vars(value).get("__doc__") or ""  # its own, not a base class's
    return getattr(value, "__doc__", None) or ""


def test_every_public_name_has_a_doctest():
    import diffffd

    without = []
    for name in _public_names():
        try:
            value = getattr(diffffd, name)
        except Exception:  # noqa: BLE001 (reported by test_every_public_name_resolves)
            continue
        if ">>>" not in _docstring(value):
            without.append(name)
    assert not without, _report("public names whose docstring has no >>> example", without)


# --- 5. one list of public names ---------------------------------------------------------------


STUB = PACKAGE / "__init__.pyi"


def _stub_reexports() -> list[ast.alias]:
    tree = ast.parse(STUB.read_text(encoding="utf-8"), filename=str(STUB))
    return [
        alias
        for node in ast.walk(tree)
        if isinstance(node, (ast.Import, ast.ImportFrom))
        for alias in node.names
    ]


def _spelled_names(path: Path) -> set[str]:
    """Every string constant and imported name written in a module."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            names.add(node.value)
        elif isinstance(node, ast.alias):
            names.add(node.asname or node.name)
    return names


def test_public_names_are_written_once():
    if not STUB.exists():
        pytest.skip(
            "diffffd/__init__.pyi does not exist yet (the public names live in __init__.py)"
        )
    aliases = _stub_reexports()
    not_as = sorted(
        f"{a.name} as {a.asname}" if a.asname else a.name for a in aliases if a.asname != a.name
    )
    assert not not_as, _report("re-exports in __init__.pyi not written `X as X`", not_as)
    stub_names = {a.asname or a.name for a in aliases}
    public = set(_public_names())
    assert public == stub_names, (
        f"diffffd.__all__ and the stub's re-exports differ: only in __all__ "
        f"{sorted(public - stub_names)}, only in the stub {sorted(stub_names - public)}"
    )
    spelled = sorted(_spelled_names(PACKAGE / "__init__.py") & public)
    assert not spelled, _report("public names still spelled out in diffffd/__init__.py", spelled)
