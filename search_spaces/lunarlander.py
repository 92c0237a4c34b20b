"""LunarLander-v3: the paper preset (Table 1's LunarLander column as the base); the tune stage searches update epochs and d_model at p = 1.

Its 9 configurations run once each, as a grid: at most 0.56 x the env steps of the threshold
stage's first wave. What the five default files share, and why: search_spaces/__init__.py.
"""

STUDY = {
    "name": "lunarlander",
    "env_id": "LunarLander-v3",
    "base": {"gradient_diagnostics": True, "gradient_diagnostics_every": 4},
    "tune": {
        "space": {"subsample_fraction": {"choice": [1.0]}, "update_epochs": {"choice": [1, 2, 4]},
                  "d_model": {"choice": [64, 128, 256]}},
        "num_samples": 9,
    },
    "threshold": {"arms": ["subsample", "steps_matched", "resampled"], "arm_p_grid": [0.75, 0.5]},
}
