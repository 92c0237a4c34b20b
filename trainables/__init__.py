"""Trainables: the pure PPO core (``trainables.ppo``) and, beside it, the Ray Tune adapter."""
