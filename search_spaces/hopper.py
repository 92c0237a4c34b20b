"""Hopper-v5: the paper preset (Table 2 as the base); the tune stage searches update epochs and d_model at p = 1.

Its 12 configurations run once each, as a grid: at most 0.75 x the env steps of the threshold
stage's first wave. What the five default files share, and why: search_spaces/__init__.py.

The threshold stage's budget: 180M env steps for the whole stage (the committed study's 108.0M x 1.67),
with seeds up to 30 per p. A seed run costs 1.2M env steps (about 134 s at the committed 9.0k env
steps/s), so the 72M beyond the committed study buy 60 seed runs (2.2 h): settling the paper's p = 0.75
takes 20 seeds per side there (45 seed runs with its controls, 54M: the dry run's power plan), and the
18M left give one more p (0.85 or 0.7) its 20.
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
    "threshold": {"arms": ["subsample", "steps_matched", "resampled"], "arm_p_grid": [0.75, 0.5],
                  "seeds": {"initial": 5, "step": 5, "max": 30}, "budget": {"env_steps": 1.8e8}},
}
