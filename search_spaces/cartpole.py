"""CartPole-v1: the paper preset (Table 1's CartPole-v1 column as the base); the tune stage sweeps p, update epochs and d_model.

Everything else is the default of study/spec.py: the preset's budget for the threshold stage (half of it
per tune trial), the default p grid (1.0 ... 0.5) in both stages, 5 seeds per trial, and threshold seeds
in waves of 5 up to 20 where the answer is still open; every p of the threshold stage runs the p = 1
settings, so only p changes.
"""

STUDY = {
    "name": "cartpole",
    "env_id": "CartPole-v1",
    "tune": {
        "space": {"update_epochs": {"choice": [1, 2, 4]}, "d_model": {"choice": [64, 128, 256]}},
        "num_samples": 24,
    },
    "threshold": {},
}
