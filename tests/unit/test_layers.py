"""The layering of DESIGN.md, read from the code: every module's imports (module level,
inside functions and under ``TYPE_CHECKING`` alike) point down.

- ``fitting`` imports only numpy, scipy, numba, the standard library and itself;
- ``storage`` imports nothing of ``service``, ``acquisition`` or ``fitting``;
- ``acquisition`` imports nothing of ``service`` or ``storage``, and of ``fitting`` only
  ``fitting.samples`` (the sample type it writes).
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("fitting", "storage", "acquisition", "service")
NUMERIC = {"numpy", "scipy", "numba"}


def imports(source: str, module: str) -> Iterator[tuple[int, str]]:
    """(line, dotted name) of every import in ``source``, relative ones resolved against
    ``module`` (the dotted name of the file, ``pkg.__init__`` for a package);
    ``from a import b`` yields ``a.b``."""
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = module.split(".")[:-node.level]
                base = ".".join([*parent, base] if base else parent)
            for alias in node.names:
                yield node.lineno, f"{base}.{alias.name}" if alias.name != "*" else base


def _top(name: str) -> str:
    return name.split(".")[0]


def fitting_allows(name: str) -> bool:
    top = _top(name)
    return top in NUMERIC or top == "fitting" or top in sys.stdlib_module_names


def storage_allows(name: str) -> bool:
    return _top(name) not in {"service", "acquisition", "fitting"}


def acquisition_allows(name: str) -> bool:
    top = _top(name)
    if top in {"service", "storage"}:
        return False
    return top != "fitting" or name == "fitting.samples" or name.startswith("fitting.samples.")


RULES: dict[str, Callable[[str], bool]] = {
    "fitting": fitting_allows, "storage": storage_allows, "acquisition": acquisition_allows}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts)


def violations(package: str, source: str, module: str) -> list[str]:
    allows = RULES[package]
    return [f"{module}:{line} imports {name}" for line, name in imports(source, module)
            if not allows(name)]


def test_every_package_is_seen() -> None:
    for pkg in PACKAGES:
        assert len(list((ROOT / pkg).rglob("*.py"))) > 3, pkg


@pytest.mark.parametrize("package", sorted(RULES))
def test_imports_point_down(package: str) -> None:
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        bad += violations(package, path.read_text(), module_name(path))
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize(("package", "source"), [
    ("fitting", "import pandas"),
    ("fitting", "def f():\n    from acquisition.texels import TexelMap\n"),
    ("storage", "from service.jobs import JobError"),
    ("storage", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import fitting\n"),
    ("acquisition", "from fitting.ssf import SSF"),
    ("acquisition", "from fitting import metrics"),
    ("acquisition", "import storage.blobs"),
    ("acquisition", "from service.jobs.errors import JobInputError"),
])
def test_a_forbidden_import_is_found(package: str, source: str) -> None:
    assert violations(package, source, f"{package}.sub.mod")


@pytest.mark.parametrize(("package", "source"), [
    ("fitting", "import numpy as np\nfrom scipy import linalg\nimport numba, json"),
    ("fitting", "from . import make_model\nfrom ..samples import Samples"),
    ("storage", "from sqlalchemy import select\nfrom storage.models import Job"),
    ("acquisition", "from fitting.samples import Samples\nfrom fitting import samples"),
])
def test_allowed_imports_pass(package: str, source: str) -> None:
    assert violations(package, source, f"{package}.sub.mod") == []
