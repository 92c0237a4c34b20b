"""Shared test set-up: single-threaded torch (small nets, deterministic and fast on 2 cores)."""

import os

import torch

os.environ.setdefault("RAY_AUTH_MODE", "disabled")
torch.set_num_threads(1)
