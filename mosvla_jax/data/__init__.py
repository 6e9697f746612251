"""Data: RLDS reading and writing, the generated default dataset, prompts, batches, calibration buffers."""
