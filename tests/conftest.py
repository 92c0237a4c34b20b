"""Shared test set-up: single-threaded torch (small nets, deterministic and fast on 2 cores)."""

import os

import threadpoolctl
import torch

os.environ.setdefault("RAY_AUTH_MODE", "disabled")
# Every local Ray of the suite (in-process and in study subprocesses, which inherit it) starts without the
# three processes a one-machine study does not use (study/ray_setup.py, _lean_local_start): about 2 to 3
# CPU-seconds less per start, over the suite's dozens of starts.
os.environ.setdefault("STUDY_RAY_LEAN", "1")
torch.set_num_threads(1)
threadpoolctl.threadpool_limits(1, user_api="blas")  # numpy's BLAS single-threaded too: one trial = one CPU

