"""HalfCheetah-v5: the paper preset (Table 2 as the base); the tune stage searches update epochs and d_model at p = 1.

Its 12 configurations run once each, as a grid: at most 0.75 x the env steps of the threshold
stage's first wave. What the five default files share, and why: search_spaces/__init__.py.

The threshold stage's budget: 160M env steps for the whole stage (the committed study's 108.0M x 1.48),
with seeds up to 30 per p. A seed run costs 1.2M env steps (about 100 s at the committed 11.6k env
steps/s), so the 52M beyond the committed study buy about 43 seed runs (1.2 h). At p = 0.75 its design
figures run to 85 (eval_return) and past 100 (critic_loss variabilities): no affordable count settles
0.75 pairwise, so the budget buys the seeds that settle its criteria of 30 or less (value_bias,
explained_variance) and narrow the model across p, and stops there.
"""

STUDY = {
    "name": "halfcheetah",
    "env_id": "HalfCheetah-v5",
    "base": {"gradient_diagnostics": True, "gradient_diagnostics_every": 4},
    "tune": {
        "space": {"subsample_fraction": {"choice": [1.0]}, "update_epochs": {"choice": [4, 6, 8, 10]},
                  "d_model": {"choice": [64, 96, 128]}},
        "num_samples": 12,
    },
    "threshold": {"arms": ["subsample", "steps_matched", "resampled"], "arm_p_grid": [0.75, 0.5],
                  "seeds": {"initial": 5, "step": 5, "max": 30}, "budget": {"env_steps": 1.6e8}},
}
