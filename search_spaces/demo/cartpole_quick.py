"""A small real CartPole-v1 study for `make demo`: both stages, budgets a 2-core machine runs in minutes.

Not a research setting: 50k env steps instead of the paper's 500k (CartPole reaches 500 by about 40k with
the paper preset), a four-p grid, and 5 seeds per p in one seed-batched trial each, with up to 5 more
where the answer is still open.
"""

STUDY = {
    "name": "cartpole-quick",
    "env_id": "CartPole-v1",
    "base": {"eval_interval": 5_000},
    "tune": {
        "space": {
            "subsample_fraction": {"choice": [1.0, 0.75, 0.5]},
            "update_epochs": {"choice": [1, 2]},
            "d_model": {"choice": [64, 128]},
        },
        "num_samples": 6,
        "budget_steps": 30_000,
        "scheduler": {"grace_steps": 7_000, "reduction_factor": 2},
    },
    "threshold": {
        "p_grid": [1.0, 0.85, 0.75, 0.5],
        "seeds": {"initial": 5, "step": 5, "max": 10},
        "budget_steps": 50_000,
    },
}
