"""The data pipeline: one chain from RLDS files to model batches, in tf.data on the CPU.

    trajectories.py  read (each process its own files) -> standardise -> validate -> [statistics] -> normalise
    frames.py        -> drop unlabelled -> flatten to frames -> decode + resize -> augment (training)
    batches.py       -> mix datasets by weight -> shuffle -> batch -> numpy batches with prompt tokens

config.py builds the chain's settings from a run config, statistics.py computes and caches each dataset's
statistics, validate.py applies `config.data.on_bad_data`. Everything that holds frames in memory (the in-memory
source, calibration samples, evaluation) materialises this chain's output (mosvla_jax.data.frame_set); nothing
in this package imports from those consumers.
"""
