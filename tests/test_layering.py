"""The package layering (issue 13): dbc is the network layer, ecu and plant_sim build on it and
never on each other or on the bench, and the step functions touch no bus, clock or socket.

Every import statement of every module is walked with ``ast``, those inside functions included.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dbc", "ecu", "plant_sim", "hil")
# what each package may import of the project's packages
ALLOWED = {"dbc": {"dbc"}, "ecu": {"dbc", "ecu"}, "plant_sim": {"dbc", "plant_sim"},
           "hil": {"dbc", "ecu", "plant_sim", "hil"}}
# pure step functions and models: no bus, clock, socket, process or node runtime
STEP_MODULES = ("ecu/corner_ecu.py", "ecu/supervisor_ecu.py", "ecu/chassis_control.py", "ecu/fdi.py",
                "ecu/fdi_fixed_point.py", "ecu/fault_isolation.py", "ecu/lpv_controller.py",
                "ecu/lpv_fixed_point.py", "ecu/current_allocation.py", "ecu/constrained_allocation.py",
                "ecu/reallocation.py", "ecu/parity_space.py", "ecu/vehicle_model.py",
                "plant_sim/dynamics.py", "plant_sim/simulation.py", "plant_sim/roads.py", "plant_sim/leak_fault.py")
FORBIDDEN_IN_STEPS = {"can", "time", "socket", "select", "selectors", "signal", "subprocess", "threading",
                      "dbc.node_runtime", "dbc.bus", "dbc.embedded_bus"}


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, dotted name) of every import in the file, at any depth."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
            found += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return found


def modules_of(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", PACKAGES)
def test_a_package_imports_only_the_layers_below_it(package):
    wrong = []
    for path in modules_of(package):
        for line, name in imported_modules(path):
            top = name.split(".")[0]
            if top in PACKAGES and top not in ALLOWED[package]:
                wrong.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("module", STEP_MODULES)
def test_step_functions_touch_no_bus_clock_or_socket(module):
    wrong = [f"{module}:{line} imports {name}" for line, name in imported_modules(ROOT / module)
             if name in FORBIDDEN_IN_STEPS or name.split(".")[0] in FORBIDDEN_IN_STEPS]
    assert not wrong, "\n".join(wrong)


def test_the_checker_sees_an_import_hidden_in_a_function(tmp_path):
    hidden = tmp_path / "hidden.py"
    hidden.write_text("def f():\n    from hil.scenario import InProcessBench\n    return InProcessBench\n")
    assert (2, "hil.scenario") in imported_modules(hidden)
