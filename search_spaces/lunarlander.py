"""LunarLander-v3: the paper preset (Table 1's LunarLander column as the base); the tune stage searches update epochs and d_model at p = 1.

Its 9 configurations run once each, as a grid: at most 0.56 x the env steps of the threshold
stage's first wave. What the five default files share, and why: search_spaces/__init__.py.

The threshold stage's budget: 180M env steps for the whole stage (the committed study's 90.1M x 2.0),
with seeds up to 40 per p. A seed run costs 1.0M env steps (about 2 min at the committed 8.2k env
steps/s), so the 90M beyond the committed study buy about 90 seed runs (3 h): p = 0.75 and p = 1 to about
30 seeds; its critic_loss variability_tail needs 70 per side at 0.75 (245M more: the dry run's power
plan), which this budget does not reach.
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
    "threshold": {"arms": ["subsample", "steps_matched", "resampled"], "arm_p_grid": [0.75, 0.5],
                  "seeds": {"initial": 5, "step": 5, "max": 40}, "budget": {"env_steps": 1.8e8}},
}
