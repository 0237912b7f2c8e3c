"""The benchmarks' command lines (benchmarks/benchmark_args.py): ``--help`` shows the script's
docstring, a bad flag is one line and exit 2, before anything is measured."""

import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
SCRIPTS = sorted(p.name for p in BENCHMARKS.glob("*.py") if p.name != "benchmark_args.py")


def test_every_benchmark_script_is_covered():
    assert len(SCRIPTS) >= 9 and "hil_bench.py" in SCRIPTS


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_benchmark_shows_its_help_and_refuses_a_bad_flag_in_one_line(script):
    path = BENCHMARKS / script
    helped = subprocess.run([sys.executable, str(path), "--help"], capture_output=True, text=True, timeout=120)
    first_line = path.read_text().split('"""', 2)[1].strip().splitlines()[0]
    assert helped.returncode == 0 and " ".join(first_line.split()) in " ".join(helped.stdout.split()), helped.stderr
    bad = subprocess.run([sys.executable, str(path), "--no-such-flag"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stdout == ""
    assert bad.stderr.splitlines() == [f"{script}: error: unrecognized arguments: --no-such-flag"]
