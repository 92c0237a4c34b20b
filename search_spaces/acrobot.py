"""Acrobot-v1: the paper preset (Table 1's Acrobot-v1 column as the base); the tune stage searches update epochs and d_model at p = 1.

The threshold stage's default settings are ``baseline``: every p runs the p = 1 settings, so only p changes,
and the tune stage's only result it uses is its best at p = 1. The tune stage therefore tunes p = 1 alone:
its 9 configurations (update epochs x d_model) each run once, as a grid, with ASHA stopping the weak ones.
At most 9 trials x 5 seeds x half the budget = 0.56 x the env steps of the threshold stage's first
wave's 8 p (8 x 5 seeds x the budget), where a search over p as well (24-32 trials over 8 p) cost 1.5-2 x it
and gave p = 1 only the few trials that happened to draw it. For ``"settings": "per_p"`` (each p with its
own tuned settings), sweep p as well: ``"subsample_fraction": {"choice": [1.0, 0.9, 0.85, 0.8, 0.75, 0.7,
0.65, 0.5]}`` and ``"num_samples"`` of a few trials per p.

Everything else is the default of study/spec.py: the preset's budget for the threshold stage (half of it
per tune trial), the default p grid (1.0 ... 0.5), 5 seeds per trial, and threshold seeds in waves of 5 up
to 20 where the answer is still open.

The mechanism controls (steps_matched, resampled at p = 0.75 and 0.5) and the gradient diagnostics (every
4th update) are those of every default file: search_spaces/__init__.py says why and what they cost.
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
    "threshold": {"arms": ["subsample", "steps_matched", "resampled"], "arm_p_grid": [0.75, 0.5]},
}
