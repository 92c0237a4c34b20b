"""Acrobot-v1: the paper preset (Table 1's Acrobot-v1 column as the base); the tune stage searches update epochs and d_model at p = 1.

Its 9 configurations run once each, as a grid: at most 0.56 x the env steps of the threshold
stage's first wave. What the five default files share, and why: search_spaces/__init__.py.

The threshold stage's budget: 160M env steps for the whole stage (the committed study's 81.0M x 1.98),
with seeds up to 40 per p. A seed run costs 0.90M env steps (about 41 s at the committed 21.9k env
steps/s), so the 79M beyond the committed study buy about 87 seed runs (1 h): p = 0.75 and p = 1 to
about 30 seeds, which settles its criteria with design figures of 25 or less (entropy level_learning 25,
critic_loss 8); the learning-window variabilities need 59-94 at 0.75 and stay open.
"""

STUDY = {
    "name": "acrobot",
    "env_id": "Acrobot-v1",
    "base": {"gradient_diagnostics": True, "gradient_diagnostics_every": 4},
    "tune": {
        "space": {"subsample_fraction": {"choice": [1.0]}, "update_epochs": {"choice": [1, 2, 4]},
                  "d_model": {"choice": [64, 128, 256]}},
        "num_samples": 9,
    },
    "threshold": {"arms": ["subsample", "steps_matched", "resampled"], "arm_p_grid": [0.75, 0.5],
                  "seeds": {"initial": 5, "step": 5, "max": 40}, "budget": {"env_steps": 1.6e8}},
}
