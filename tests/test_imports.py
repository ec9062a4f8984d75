"""The layering of the tree, read from the source with `ast` (nothing is imported or run):

- a service package (a package under services/ with a `__main__.py`) imports no other service
  package: what two services share lives in the shared modules (services/bus, services/*.py);
- no service but services/sim imports from sim/ or analysis/, the simulator and the analysis
  of runs;
- the shared modules and the bus import no service, nor sim/ or analysis/; the bus imports
  nothing of services/ but itself, the package's version and the lab's identities (the
  certificate a session presents, services/identity.py).

Every import counts, including those inside functions; relative imports are resolved.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SERVICES_DIR = ROOT / "services"
SERVICE_PACKAGES = frozenset(p.parent.name for p in SERVICES_DIR.glob("*/__main__.py"))
SIMULATION = ("sim", "analysis")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(source: str, module: str, is_package: bool = False) -> Iterator[tuple[int, str]]:
    """(line, module) for every import in ``source``, the source of ``module``. A name taken
    from a package (`from services import radio`) counts as that submodule too."""
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            yield node.lineno, base
            for alias in node.names:
                yield node.lineno, f"{base}.{alias.name}"


def service_of(module: str) -> str | None:
    """The service package ``module`` belongs to, or None (shared, or not under services/)."""
    parts = module.split(".")
    if parts[0] == "services" and len(parts) > 1 and parts[1] in SERVICE_PACKAGES:
        return parts[1]
    return None


def sources(where: Path) -> list[Path]:
    return sorted(p for p in where.rglob("*.py") if "__pycache__" not in p.parts)


def imports_in(path: Path) -> Iterator[tuple[int, str]]:
    yield from imports_of(path.read_text(encoding="utf-8"), module_name(path), path.name == "__init__.py")


def shared_sources() -> list[Path]:
    return [p for p in sources(SERVICES_DIR) if service_of(module_name(p)) is None]


def test_the_tree_has_the_services_and_shared_modules_this_test_speaks_of():
    assert SERVICE_PACKAGES == {"console", "controller", "force", "foxglove", "radio", "recorder", "router", "sim", "uwb"}
    shared = {module_name(p) for p in shared_sources()}
    assert {"services.bus.node", "services.serial_link", "services.estop", "services.recordings", "services.acl",
            "services.scene"} <= shared


@pytest.mark.parametrize("service", sorted(SERVICE_PACKAGES))
def test_a_service_imports_no_other_service(service):
    crossing = {f"{p.relative_to(ROOT)}:{line} imports from services.{service_of(name)}"
                for p in sources(SERVICES_DIR / service) for line, name in imports_in(p)
                if service_of(name) not in (None, service)}
    assert not crossing, "\n".join(sorted(crossing))


def test_only_the_sim_service_imports_the_simulator_or_the_analysis():
    wrong = {f"{p.relative_to(ROOT)}:{line} imports from {name.split('.')[0]}/"
             for p in sources(SERVICES_DIR) if service_of(module_name(p)) != "sim"
             for line, name in imports_in(p) if name.split(".")[0] in SIMULATION}
    assert not wrong, "\n".join(sorted(wrong))


def test_the_shared_modules_import_no_service():
    wrong = {f"{p.relative_to(ROOT)}:{line} imports {name}"
             for p in shared_sources() for line, name in imports_in(p)
             if service_of(name) is not None or name.split(".")[0] in SIMULATION}
    assert not wrong, "\n".join(sorted(wrong))


def test_the_bus_imports_nothing_of_services_but_itself():
    wrong = {f"{p.relative_to(ROOT)}:{line} imports {name}"
             for p in sources(SERVICES_DIR / "bus") for line, name in imports_in(p)
             if name.split(".")[0] == "services" and name not in ("services", "services.__version__")
             and not name.startswith(("services.bus", "services.identity"))}
    assert not wrong, "\n".join(sorted(wrong))


def test_the_reader_sees_every_form_of_import():
    source = (
        "import sim.world\n"
        "from services import radio\n"
        "from .. import uwb\n"
        "from .laws import clamp\n"
        "def later():\n"
        "    from analysis.metrics import rms\n"
    )
    found = {name for _line, name in imports_of(source, "services.controller.service")}
    assert {"sim.world", "services.radio", "services.uwb", "services.controller.laws", "analysis.metrics"} <= found
    assert {service_of(n) for n in found} >= {"radio", "uwb", "controller"}
