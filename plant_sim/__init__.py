"""The plant: 7-DOF vehicle, MR dampers, leaks, roads, its bench process."""

from dbc.compiled_cache import use_source_keyed_cache

use_source_keyed_cache()  # before any kernel is compiled or loaded (dbc.compiled_cache)
