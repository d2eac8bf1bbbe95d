"""Production code never imports the test doubles (gear_testing) or the tests: every
module under flows, tasks, gear_core, envs and infra is parsed and its imports read,
static and dynamic (importlib.import_module / __import__ with a literal name)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PRODUCTION = ("flows", "tasks", "gear_core", "envs", "infra")
FORBIDDEN = ("gear_testing", "tests")


def imported_modules(source: str) -> list[tuple[int, str]]:
    """(line, module) of every import in ``source``, relative ones left out (they stay in
    their own package), and of calls to import_module / __import__ with a literal name."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if name in ("import_module", "__import__"):
                found.append((node.lineno, node.args[0].value))
    return found


def forbidden_imports(source: str) -> list[tuple[int, str]]:
    return sorted((line, mod) for line, mod in imported_modules(source)
            if any(mod == f or mod.startswith(f + ".") for f in FORBIDDEN))


def test_the_checker_sees_every_kind_of_import():
    source = ("import gear_testing\nfrom gear_testing.mturk_server import LocalMTurkServer\n"
              "def f():\n    import tests.s3_server\n    return importlib.import_module('gear_testing.s3_server')\n"
              "from infra.shards import RunStore\nimport testsuite\nfrom . import sibling\n")
    assert forbidden_imports(source) == [(1, "gear_testing"), (2, "gear_testing.mturk_server"),
                                         (4, "tests.s3_server"), (5, "gear_testing.s3_server")]


def test_production_code_never_imports_the_test_doubles_or_the_tests():
    modules = [p for pkg in PRODUCTION for p in sorted((ROOT / pkg).rglob("*.py"))]
    assert len(modules) > 40 and any(p.name == "mturk_client.py" for p in modules)
    offenders = [f"{p.relative_to(ROOT)}:{line} imports {mod}"
                 for p in modules for line, mod in forbidden_imports(p.read_text())]
    assert offenders == [], "production code imports test code: " + "; ".join(offenders)


@pytest.mark.parametrize("name", ["mturk_server", "simulated_workers", "background_http"])
def test_the_test_doubles_live_outside_infra(name):
    assert not (ROOT / "infra" / f"{name}.py").exists()
    assert (ROOT / "gear_testing" / f"{name}.py").exists()
