"""Hopper-v5: Table 2 as the base (its p columns change epochs, d_model and clip); sweep p, epochs, d_model."""

STUDY = {
    "name": "hopper",
    "env_id": "Hopper-v5",
    "preset": "paper",
    "tune": {
        "space": {
            "subsample_fraction": {"choice": [1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5]},
            "update_epochs": {"choice": [4, 6, 8, 10]},
            "d_model": {"choice": [64, 96, 128]},
        },
        "num_samples": 32,
        "budget_steps": 600_000,
        "seed": 0,
        "scheduler": {"type": "asha", "grace_steps": 75_000, "reduction_factor": 3},
        "search": {"type": "optuna", "seed": 0},
    },
    # Default grid (1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5) and seeds (0-4), full budget.
    "threshold": {
        "budget_steps": 1_200_000,
    },
}
