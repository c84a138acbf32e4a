"""The package's layers (docs/design.md, "Layers"): no module imports from a higher layer or from a
sibling of its own layer, and no two subpackages import each other.

Every `import` and `from ... import` counts, at module level or inside a function (a deferred import
is still a dependency); relative imports are resolved. A violation names the importing file, the
line and the imported module.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "arforcing"

# Bottom to top. A unit is a subpackage or a top-level module of `arforcing` ("__init__" is the
# package root: `__version__`). A unit may import units of lower rows only; units in one row are
# independent of each other. Rows from `report` up are the applications, the rest the library.
LAYERS: list[tuple[str, ...]] = [
    ("__init__", "utils"),
    ("config",),
    ("data",),
    ("tokenizers", "models", "diffusion"),
    ("context",),
    ("assemble", "rollout"),
    ("training", "metrics"),
    ("planning", "policies"),
    ("world",),
    ("evaluation",),
    ("report",),
    ("demo",),
    ("play",),
    ("commands",),
    ("cli",),
    ("__main__",),
]

# (importing module, imported unit) -> why that import may go against the table. None is needed; keep it so.
ALLOWED: dict[tuple[str, str], str] = {}


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, root: Path) -> list[tuple[int, str]]:
    """(line, absolute module) of every import in `path` of a module inside the package `root`."""
    package = root.name
    name = module_name(path, root)
    here = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")[: len(here.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            # `from pkg import sub` imports the submodule pkg.sub where one exists, else a name of pkg
            for alias in node.names:
                candidate = root.parent.joinpath(*f"{module}.{alias.name}".split("."))
                is_module = candidate.with_suffix(".py").is_file() or (candidate / "__init__.py").is_file()
                found.append((node.lineno, f"{module}.{alias.name}" if is_module else module))
    return [(line, m) for line, m in dict.fromkeys(found) if m == package or m.startswith(package + ".")]


def unit_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def check(root: Path, layers: list[tuple[str, ...]], allowed: dict[tuple[str, str], str]) -> list[str]:
    """Every violation of the layer table under `root`, one line each (empty: the contract holds)."""
    rank = {unit: i for i, row in enumerate(layers) for unit in row}
    problems, edges = [], {}
    for path in sorted(root.rglob("*.py")):
        source = module_name(path, root)
        a = unit_of(source)
        if a not in rank:
            problems.append(f"{path.relative_to(root.parent)}: unit {a!r} is in no layer of the table")
            continue
        for line, target in imported_modules(path, root):
            b = unit_of(target)
            where = f"{path.relative_to(root.parent)}:{line} imports {target}"
            if b == a or (source, b) in allowed:
                continue
            edges.setdefault((a, b), where)
            if b not in rank:
                problems.append(f"{where}: unit {b!r} is in no layer of the table")
            elif rank[b] > rank[a]:
                problems.append(f"{where}: {b} is a higher layer than {a}")
            elif rank[b] == rank[a]:
                problems.append(f"{where}: {b} and {a} are siblings of one layer and stay independent")
    for (a, b), where in sorted(edges.items()):
        if a < b and (b, a) in edges:
            problems.append(f"cycle {a} <-> {b}: {where}; {edges[(b, a)]}")
    return problems


def test_the_package_follows_its_layers():
    problems = check(PACKAGE, LAYERS, ALLOWED)
    assert not problems, "imports against the layers of docs/design.md:\n" + "\n".join(problems)
    stale = [pair for pair in ALLOWED if not check(PACKAGE, LAYERS, {k: v for k, v in ALLOWED.items() if k != pair})]
    assert not stale, f"allowances no import needs any more (remove them): {stale}"


def _units(text: str) -> tuple[str, ...]:
    """The units named in backticks outside parentheses: `data/` -> data, `config.py` -> config."""
    names = re.findall(r"`([\w.]+/?)`", re.sub(r"\([^)]*\)", "", text))
    return tuple(n.removesuffix("/").removesuffix(".py") for n in names)


def test_design_and_readme_state_the_same_layers():
    root = PACKAGE.parent
    design = (root / "docs" / "design.md").read_text(encoding="utf-8").split("## Layers", 1)[1].split("\n## ", 1)[0]
    table = [_units(line.split("|")[2]) for line in design.splitlines() if re.match(r"\| \d+ \|", line)]
    assert table == LAYERS, "docs/design.md's table of layers differs from LAYERS"
    readme = (root / "README.md").read_text(encoding="utf-8").split("## Layout", 1)[1].split("\n## ", 1)[0]
    bullets = re.findall(r"^- \w+: (.*(?:\n  .*)*)", readme, re.M)  # "- library: ..." and its indented lines
    rows = [_units(row) for row in " → ".join(bullets).split("→")]
    # README leaves out the package root and __main__
    assert rows == [("utils",), *LAYERS[1:-1]], "README's Layout lists other layers than LAYERS"


def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "pkg"
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    for directory in [root, *(p for p in root.rglob("*") if p.is_dir())]:
        (directory / "__init__.py").touch()
    return root


def test_the_checker_names_a_deferred_relative_upward_import(tmp_path):
    root = _package(tmp_path, {
        "low/a.py": "import os\n\ndef f():\n    from ..high import b\n",
        "high/b.py": "from pkg.low import a\n",
    })
    problems = check(root, [("__init__",), ("low",), ("high",)], {})
    cycle = "cycle high <-> low: pkg/high/b.py:1 imports pkg.low.a; pkg/low/a.py:4 imports pkg.high.b"
    assert problems == ["pkg/low/a.py:4 imports pkg.high.b: high is a higher layer than low", cycle]
    assert check(root, [("__init__",), ("high",), ("low",)], {}) == [
        "pkg/high/b.py:1 imports pkg.low.a: low is a higher layer than high", cycle]


def test_the_checker_keeps_siblings_apart_and_knows_every_unit(tmp_path):
    root = _package(tmp_path, {"left.py": "from pkg import right\n", "right.py": "", "stray.py": ""})
    problems = check(root, [("__init__",), ("left", "right")], {})
    assert problems == ["pkg/left.py:1 imports pkg.right: right and left are siblings of one layer and stay "
                        "independent", "pkg/stray.py: unit 'stray' is in no layer of the table"]
    assert check(root, [("__init__", "stray"), ("left", "right")], {("pkg.left", "right"): "a named exception"}) == []


@pytest.mark.parametrize("statement", [
    "import arforcing.config",
    "from arforcing.config import Config; Config()",
    "from arforcing.config import config_from_dict; config_from_dict({'objective': {'name': 'parallel'}})",
])
def test_the_config_engine_does_not_import_torch(statement):
    probe = f"import sys\n{statement}\nprint('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120,
                          cwd=PACKAGE.parent)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "False"
