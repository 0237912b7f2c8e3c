"""The network layer: the DBC, the codec, the node runtime, the buses."""

from dbc.compiled_cache import use_source_keyed_cache

use_source_keyed_cache()  # before any kernel is compiled or loaded (dbc.compiled_cache)
