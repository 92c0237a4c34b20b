"""Hopper-v5: the paper preset (Table 2 as the base); the tune stage sweeps p, update epochs and d_model.

Everything else is the default of study/spec.py: the preset's budget for the threshold stage (half of it
per tune trial), the default p grid (1.0 ... 0.5) in both stages, 5 seeds per trial, and threshold seeds
in waves of 5 up to 20 where the answer is still open; every p of the threshold stage runs the p = 1
settings, so only p changes.
"""

STUDY = {
    "name": "hopper",
    "env_id": "Hopper-v5",
    "tune": {
        "space": {"update_epochs": {"choice": [4, 6, 8, 10]}, "d_model": {"choice": [64, 96, 128]}},
        "num_samples": 32,
    },
    "threshold": {},
}
