"""The co-simulation: SUMO (through :mod:`cosim.world`) driven by the taxi controller."""

from cosim.schema import (  # noqa: F401  (the model versions live in cosim.schema)
    CHANGED_RUNS,
    CHANGED_WORLDS,
    MODEL_VERSION,
    RESTORED_FILE,
    WORLDS,
    current_version,
    is_current,
    unchanged_by,
)
