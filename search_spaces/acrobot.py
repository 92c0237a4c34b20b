"""Acrobot-v1: the paper's Table 1 column as the base; sweep p, epochs and width (paper: 1 epoch, 64-128-64)."""

STUDY = {
    "name": "acrobot",
    "env_id": "Acrobot-v1",
    "preset": "paper",
    "tune": {
        "space": {
            "subsample_fraction": {"choice": [1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5]},
            "update_epochs": {"choice": [1, 2, 4]},
            "d_model": {"choice": [64, 128, 256]},
        },
        "num_samples": 24,
        "budget_steps": 450_000,
        "seed": 0,
        "scheduler": {"type": "asha", "grace_steps": 50_000, "reduction_factor": 3},
        "search": {"type": "optuna", "seed": 0},
    },
    # Default grid (1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5) and seeds (0-4), full budget.
    "threshold": {
        "budget_steps": 900_000,
    },
}
