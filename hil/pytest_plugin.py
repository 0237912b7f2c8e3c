"""pytest plugin of the HIL bench: ``-p hil.pytest_plugin`` (the project's tests load it).

* ``--hil-bus SPEC``: the bus the HIL tests use (``socketcan:vcan0`` on a machine with vcan, or
  ``embedded:PORT`` for a running embedded bus); by default the plugin starts an embedded bus
  for the session and stops it at the end.
* fixture ``hil_bench``: runs scenarios the way a user does (``hil run ... --bus SPEC``) and
  starts single nodes (``ecu-corner``, ``ecu-supervisor``, ``plant-sim run``) on that bus.
* marker ``hil``: the tests that need a bus (``pytest -m hil`` runs only those).
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from dbc.embedded_bus import EmbeddedBusProcess


def pytest_addoption(parser):
    parser.addoption("--hil-bus", default=None, metavar="SPEC",
                     help="bus for the HIL tests (default: an embedded bus started for the session)")


def pytest_configure(config):
    config.addinivalue_line("markers", "hil: needs the HIL bench on a bus (see --hil-bus)")
    config.addinivalue_line("markers", "vcan: needs a real vcan0 and can-utils (run inside hil/uml-run)")
    config.addinivalue_line("markers", "host_only: a HIL case CI leaves out inside User-Mode Linux (10x slower)")


@dataclass
class BenchRun:
    returncode: int
    out: Path
    stdout: str
    stderr: str

    @property
    def metrics(self) -> dict:
        return json.loads((self.out / "metrics.json").read_text())

    @property
    def log_lines(self) -> list[str]:
        return (self.out / "candump.log").read_text().splitlines()


class HilBench:
    def __init__(self, bus: str, tmp_path_factory):
        self.bus = bus
        self._tmp = tmp_path_factory
        self._nodes: list[subprocess.Popen] = []

    def run(self, *flags: str, out: Path | None = None, timeout_s: float = 600.0) -> BenchRun:
        """``hil run FLAGS --bus SPEC --out DIR`` as a user would type it."""
        out = out or self._tmp.mktemp("hil_run")
        command = [sys.executable, "-m", "hil.cli", "run", *flags, "--bus", self.bus, "--out", str(out)]
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s)
        return BenchRun(done.returncode, out, done.stdout, done.stderr)

    def start_node(self, kind: str, *flags: str) -> subprocess.Popen:
        """One node process on the bench's bus: kind = corner, supervisor or plant."""
        module = {"corner": ["ecu.corner_process"], "supervisor": ["ecu.supervisor_process"],
                  "plant": ["plant_sim.cli", "run"]}[kind]
        process = subprocess.Popen([sys.executable, "-m", *module, *flags, "--bus", self.bus],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self._nodes.append(process)
        return process

    def stop_all(self) -> None:
        for process in self._nodes:
            if process.poll() is None:
                process.terminate()
        for process in self._nodes:
            try:
                process.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.communicate()
        self._nodes.clear()


@pytest.fixture(scope="session")
def hil_bus(request):
    """The bus spec of the HIL tests (an embedded bus for the session unless --hil-bus is given)."""
    spec = request.config.getoption("--hil-bus")
    if spec:
        yield spec
        return

    server = EmbeddedBusProcess(0)
    try:
        yield f"embedded:{server.url}"
    finally:
        server.stop()


@pytest.fixture
def hil_bench(hil_bus, tmp_path_factory):
    bench = HilBench(hil_bus, tmp_path_factory)
    try:
        yield bench
    finally:
        bench.stop_all()
