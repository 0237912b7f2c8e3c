"""The lockstep floor's exchange (benchmarks/lockstep_floor.py, printed by hil_bench.py): every
process runs its cycles to the end and no frame is lost on the way."""

import sys
from pathlib import Path

from dbc.embedded_bus import EmbeddedBusProcess

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from lockstep_floor import ROLES, floor  # noqa: E402


def test_the_floor_exchange_runs_every_cycle_and_the_logger_gets_every_frame(tmp_path):
    cycles = 45
    with EmbeddedBusProcess(0) as server:
        res = floor(f"embedded:{server.url}", server.pid, tmp_path, cycles, logger=True)
    assert all(res[r]["ok"] for r in ROLES)
    sent = sum(res[r]["sent"] for r in ROLES)
    # the plant's five frames a cycle and the corners' and the supervisor's one, besides the
    # heartbeats, the speed and the truth frames when due
    assert sent > cycles * (5 + 4 + 1)
    assert res["LOGGER"]["received"] == sent
    assert res["HUB"]["cpu_s"] > 0
