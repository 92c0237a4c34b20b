"""Hopper-v5: the paper preset (Table 2 as the base); the tune stage searches update epochs and d_model at p = 1.

Its 12 configurations run once each, as a grid: at most 0.75 x the env steps of the threshold
stage's first wave. What the five default files share, and why: search_spaces/__init__.py.
"""

STUDY = {
    "name": "hopper",
    "env_id": "Hopper-v5",
    "base": {"gradient_diagnostics": True, "gradient_diagnostics_every": 4},
    "tune": {
        "space": {"subsample_fraction": {"choice": [1.0]}, "update_epochs": {"choice": [4, 6, 8, 10]},
                  "d_model": {"choice": [64, 96, 128]}},
        "num_samples": 12,
    },
    "threshold": {"arms": ["subsample", "steps_matched", "resampled"], "arm_p_grid": [0.75, 0.5]},
}
