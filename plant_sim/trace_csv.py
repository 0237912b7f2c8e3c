"""Writing and reading plant traces as CSV (one row per ECU sample, SI units)."""

from __future__ import annotations

import os
import tempfile

import numpy as np


def write_trace_csv(path: str, t_s: np.ndarray, columns: dict[str, np.ndarray]) -> None:
    """Write ``t`` and the given columns atomically: the file appears complete or not at all."""
    names = ["t", *columns]
    table = np.column_stack([t_s, *columns.values()])
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp_path = tempfile.mkstemp(prefix=".trace-", suffix=".csv", dir=directory)
    try:
        with os.fdopen(fd, "w") as handle:
            np.savetxt(handle, table, delimiter=",", header=",".join(names), comments="",
                       fmt="%.10g")
        os.replace(tmp_path, path)
    except BaseException:
        os.unlink(tmp_path)
        raise


def read_trace_csv(path: str) -> dict[str, np.ndarray]:
    """Read a trace written by ``write_trace_csv`` into {column: values}."""
    with open(path) as handle:
        names = handle.readline().strip().split(",")
    table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {name: table[:, i] for i, name in enumerate(names)}
