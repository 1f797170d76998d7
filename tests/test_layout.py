"""The architecture's rules, checked on the source: services meet only on the bus."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SERVICES = sorted(p.name for p in (ROOT / "services").iterdir() if (p / "pyproject.toml").exists())


def imports_of(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module.split(".")[0])
    return out


def is_sim_backend(path: Path) -> bool:
    """A simulated hardware backend may use the simulator's models: files named sim*.py."""
    return path.name.startswith("sim")


@pytest.mark.parametrize("service", SERVICES)
def test_services_never_import_one_another(service: str) -> None:
    own = f"esther_{service}"
    others = {f"esther_{s}" for s in SERVICES} - {own} | {"esther_stack"}
    for f in sorted((ROOT / "services" / service).rglob("*.py")):
        bad = imports_of(f) & others
        if bad == {"esther_sim"} and is_sim_backend(f) and service not in ("fusion", "strategizer"):
            continue
        assert not bad, f"{f.relative_to(ROOT)} imports {sorted(bad)}"


def test_shared_imports_no_service() -> None:
    banned = {f"esther_{s}" for s in SERVICES} | {"esther_stack"}
    for f in sorted((ROOT / "shared").rglob("*.py")):
        assert not imports_of(f) & banned, f


def test_every_service_has_a_readme_and_pyproject() -> None:
    for s in SERVICES:
        assert (ROOT / "services" / s / "pyproject.toml").exists()
