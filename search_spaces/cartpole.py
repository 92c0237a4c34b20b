"""CartPole-v1: the paper preset (Table 1's CartPole-v1 column as the base); the tune stage searches update epochs and d_model at p = 1.

Its 9 configurations run once each, as a grid: at most 0.56 x the env steps of the threshold
stage's first wave. What the five default files share, and why: search_spaces/__init__.py.

The threshold stage's budget: 90M env steps for the whole stage (the committed study's 45.1M x 2.0),
with seeds up to 40 per p. A seed run costs 0.50M env steps (about 6 s of the stage at the committed
80k env steps/s), so the 45M beyond the committed study buy about 90 seed runs (10 min): the paper's
p = 0.75 (3 cells with its controls) and p = 1 to about 30 seeds, where the design figures of its
settleable criteria are 32 or less (eval_return 32, explained_variance learning 24-26); critic_loss and
explained_variance in the tail need more than 100 and are left to the model and the settleability rule
(the dry run's power plan lists them).
"""

STUDY = {
    "name": "cartpole",
    "env_id": "CartPole-v1",
    "base": {"gradient_diagnostics": True, "gradient_diagnostics_every": 4},
    "tune": {
        "space": {"subsample_fraction": {"choice": [1.0]}, "update_epochs": {"choice": [1, 2, 4]},
                  "d_model": {"choice": [64, 128, 256]}},
        "num_samples": 9,
    },
    "threshold": {"arms": ["subsample", "steps_matched", "resampled"], "arm_p_grid": [0.75, 0.5],
                  "seeds": {"initial": 5, "step": 5, "max": 40}, "budget": {"env_steps": 9e7}},
}
