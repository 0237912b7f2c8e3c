"""Where numba caches the project's compiled kernels: one directory per version of the sources.

numba keys a cached kernel by its own source file alone: a kernel that calls kernels of other
files keeps its cached machine code when those files change (numba/numba#8396, not merged). Our
kernels call across files and packages (``hil.scenario.compiled_loop`` runs ``ecu.corner_ecu``'s,
``ecu.supervisor_ecu``'s and ``plant_sim.simulation``'s; ``ecu.corner_ecu.corner_kernel`` runs
``ecu.lpv_fixed_point``'s), so an edit of a callee would leave its callers' caches stale, silently.
Every package of ours with kernels therefore calls ``use_source_keyed_cache`` in its ``__init__``,
before any kernel is defined: numba then caches under ``<base>/<this checkout>/<hash of every .py
file of dbc, ecu, plant_sim and hil>``, so any source change starts a fresh cache (the first run
after it compiles, about 30 s for all kernels) and the other versions' directories of this
checkout are removed. ``<base>``: $NUMBA_CACHE_DIR if set, else $XDG_CACHE_HOME (``~/.cache``)
``/ftc-suspension-numba``. Where it cannot be created, numba's own default applies.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import numba

PACKAGES = ("dbc", "ecu", "plant_sim", "hil")
SOURCE_ROOT = Path(__file__).resolve().parents[1]
CACHE_SUBDIR = "ftc-suspension-numba"


def source_key(root: Path = SOURCE_ROOT) -> str:
    """A hash of every .py file of the packages (names and contents), 16 hex digits."""
    digest = hashlib.sha256()
    for package in PACKAGES:
        for path in sorted((root / package).glob("*.py")):
            digest.update(f"{package}/{path.name}\0".encode())
            digest.update(path.read_bytes())
            digest.update(b"\0")
    return digest.hexdigest()[:16]


def cache_directory(root: Path = SOURCE_ROOT) -> Path:
    """The directory numba caches in for this checkout and this version of its sources."""
    base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), CACHE_SUBDIR)
    checkout = hashlib.sha256(str(root).encode()).hexdigest()[:12]
    return Path(base) / checkout / source_key(root)


def use_source_keyed_cache() -> None:
    """Point numba's cache at ``cache_directory()`` (once per process; nothing with the JIT off)."""
    if numba.config.DISABLE_JIT or getattr(use_source_keyed_cache, "done", False):
        return
    use_source_keyed_cache.done = True
    path = cache_directory()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # numba's default: beside the sources
    for other in path.parent.iterdir():  # the other versions of this checkout's sources
        if other != path and other.is_dir():
            shutil.rmtree(other, ignore_errors=True)
    numba.config.CACHE_DIR = str(path)
