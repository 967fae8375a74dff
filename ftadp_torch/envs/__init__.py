"""Gymnasium environments (optional extra ``[rl]``): the delayed WMR for RL baselines."""

from .wmr_env import DelayedWMREnv, DelayedWMRVectorEnv, RobotBatch, register

__all__ = ["DelayedWMREnv", "DelayedWMRVectorEnv", "RobotBatch", "register"]

register()
