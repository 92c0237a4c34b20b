"""LunarLander-v3 (the paper's LunarLander-v2): Table 1 as the base; sweep p, epochs and width."""

STUDY = {
    "name": "lunarlander",
    "env_id": "LunarLander-v3",
    "preset": "paper",
    "tune": {
        "space": {
            "subsample_fraction": {"choice": [1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5]},
            "update_epochs": {"choice": [1, 2, 4]},
            "d_model": {"choice": [64, 128, 256]},
        },
        "num_samples": 24,
        "budget_steps": 500_000,
        "seed": 0,
        "scheduler": {"type": "asha", "grace_steps": 60_000, "reduction_factor": 3},
        "search": {"type": "optuna", "seed": 0},
    },
    # Default grid (1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5) and seeds (0-4), full budget.
    "threshold": {
        "budget_steps": 1_000_000,
    },
}
