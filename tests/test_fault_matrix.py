"""The fault matrix (issue 14): every ``--inject`` kind on the bench, each case asserting its
reaction (``hil.fault_matrix`` holds the cases; ``python -m hil.fault_matrix`` prints the README's
table). Runs marked ``host_only`` are left out inside User-Mode Linux, where a run is ~10x slower."""

import pytest

from hil.fault_matrix import judge, matrix, run_case_set

RUNS = matrix()
pytestmark = pytest.mark.hil


def test_the_matrix_has_every_kind_and_at_least_25_cases():
    from dbc.injection import KINDS
    specs = [case.spec for run in RUNS for case in run.cases]
    assert len(specs) >= 25 and len(set(specs)) == len(specs)
    assert {spec.split(":")[0] for spec in specs} == set(KINDS)


@pytest.mark.parametrize("run", [pytest.param(r, id=r.name, marks=() if r.uml else pytest.mark.host_only)
                                 for r in RUNS])
def test_each_injection_gives_its_expected_reaction(run, hil_bench, tmp_path):
    result = run_case_set(run, hil_bench.bus, tmp_path / run.name)
    problems = {spec: found for spec, found in judge(run, result).items() if found}
    assert not problems, f"{run.name}: {problems}\n{result.stderr[-2000:]}"
