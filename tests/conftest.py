"""Shared test set-up: single-threaded torch (small nets, deterministic and fast on 2 cores)."""

import os

import threadpoolctl
import torch

os.environ.setdefault("RAY_AUTH_MODE", "disabled")
torch.set_num_threads(1)
threadpoolctl.threadpool_limits(1, user_api="blas")  # numpy's BLAS single-threaded too: one trial = one CPU
