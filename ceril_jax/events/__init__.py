"""On-device event camera (ESIM semantics) and its representations."""

from ceril_jax.events.env import EventEnv, EventPipelineState, wrap
from ceril_jax.events.representations import (
    TONIC_DTYPE,
    Crossings,
    Events,
    count_volume,
    event_frame,
    event_list,
    voxel_grid,
)
from ceril_jax.events.simulator import (
    EventConfig,
    SimState,
    crossings,
    init,
    log_intensity,
    max_count,
    reference_level,
    scan_crossings,
    simulate,
    step,
)
from ceril_jax.events.timestamp import Timestamp

__all__ = [
    "EventConfig",
    "SimState",
    "EventEnv",
    "EventPipelineState",
    "wrap",
    "Crossings",
    "Events",
    "Timestamp",
    "TONIC_DTYPE",
    "init",
    "step",
    "reference_level",
    "simulate",
    "crossings",
    "scan_crossings",
    "log_intensity",
    "max_count",
    "event_list",
    "count_volume",
    "event_frame",
    "voxel_grid",
]
