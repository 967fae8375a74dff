"""Gymnasium environments (optional extra ``[rl]``): the delayed WMR for RL baselines."""

from .wmr_env import DelayedWMREnv, register

__all__ = ["DelayedWMREnv", "register"]

register()
