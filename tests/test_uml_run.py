"""hil/uml-run: User-Mode Linux with a real vcan0 (needs Debian's user-mode-linux; .ci/run installs it)."""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UML_RUN = str(ROOT / "hil" / "uml-run")
needs_uml = pytest.mark.skipif(shutil.which("linux.uml") is None, reason="user-mode-linux not installed")


def run(*args, timeout=300):
    return subprocess.run([UML_RUN, *args], capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def test_usage_errors_exit_2_and_help_lists_the_exit_codes():
    assert run().returncode == 2 and "exactly one COMMAND" in run().stderr
    assert run("--bogus", "true").returncode == 2
    helped = run("--help")
    assert helped.returncode == 0 and "125" in helped.stdout and "124" in helped.stdout


@needs_uml
def test_the_command_runs_in_the_checkout_with_vcan0_up_and_its_exit_code_returns():
    done = run("pwd; ip -details link show vcan0; test -w hil; touch /etc/uml-run-probe; exit 7")
    assert done.returncode == 7, done.stderr
    assert str(ROOT) in done.stdout and "vcan" in done.stdout and "UP" in done.stdout
    assert "\r" not in done.stdout
    assert not Path("/etc/uml-run-probe").exists()  # the host root is read-only in the guest


@needs_uml
def test_nothing_is_left_behind():
    before = set(Path("/tmp").glob("uml-run.*"))
    assert run("true").returncode == 0
    assert set(Path("/tmp").glob("uml-run.*")) == before


@needs_uml
def test_a_guest_that_dies_before_the_command_ends_is_exit_125():
    done = run("poweroff -f; sleep 30")
    assert done.returncode == 125 and "guest died" in done.stderr
