"""Memory of building the filter's tables: a Raspberry Pi has little, and what the builder
frees is not always given back to the system (the daemon's RSS keeps the peak)."""

from __future__ import annotations

import gc
import tracemalloc

from bench.livesim import world_map  # the live_load bench's map
from haskond.measurement import MeasurementModel, MeasurementOptions


def test_building_the_interpolated_model_peaks_near_what_it_keeps() -> None:
    """The kriging runs in blocks: the transient peak stays within 2x the tables kept
    (with blocks of 2,000,000 elements it was 83 MB against 16 MB kept on this map)."""
    radio_map = world_map("grid", 30)
    gc.collect()
    tracemalloc.start()
    try:
        model = MeasurementModel(radio_map, 2000, MeasurementOptions(model="interpolated"))
        kept, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert model.n_units > 5000  # a raster big enough to need blocks
    assert peak <= 2.0 * kept, (peak / 2**20, kept / 2**20)
