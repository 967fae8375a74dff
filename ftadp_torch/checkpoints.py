"""Checkpoints of a run: everything it needs to continue bit for bit (state, weights,
buffers, optimizers, the recorder, the accumulators, the generator), written atomically,
and the check that a resume uses the same config."""

from __future__ import annotations

from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from .build import Run
from .config import ConfigError
from .io import save_torch
from .samples import Recorder

CHECKPOINT = "checkpoint.pt"


def check_resumable(saved: DictConfig, cfg: DictConfig) -> None:
    a = OmegaConf.to_container(saved, resolve=True)
    b = OmegaConf.to_container(cfg, resolve=True)
    for d in (a, b):
        d.get("trainer", {}).pop("resume", None)
        d.get("trainer", {}).pop("progress", None)
        d.pop("hydra", None)
    for key in sorted(set(a) | set(b)):
        if a.get(key) != b.get(key):
            raise ConfigError(
                "trainer.resume",
                cfg.trainer.resume,
                f"the run was made with a different '{key}' config; resume with the same overrides",
            )


def save_checkpoint(
    run_dir: Path,
    cfg: DictConfig,
    run: Run,
    rec: Recorder,
    step: int,
    acc,
    max_u,
    diverged_at,
    wall: float,
) -> None:
    ctrl = run.controller
    state = {
        "step": step,
        "config": OmegaConf.to_container(cfg, resolve=True),
        "sim": run.sim.state_dict(),
        "controller": ctrl.state_dict(),
        "controller_buffers": ctrl.buffers_state(),
        "critic_opt": None if ctrl.critic_opt is None else ctrl.critic_opt.state_dict(),
        "actor_opt": None if ctrl.actor_opt is None else ctrl.actor_opt.state_dict(),
        "basis_opt": None if ctrl.basis_opt is None else ctrl.basis_opt.state_dict(),
        "last": {k: v.clone() for k, v in ctrl.last.items()},
        "recorder": rec.state(),
        "acc": acc.cpu(),
        "max_u": max_u.cpu(),
        "diverged_at": diverged_at.clone(),
        "rng": torch.get_rng_state(),
        "wall_time_s": wall,
    }
    save_torch(run_dir / CHECKPOINT, state)


def restore_checkpoint(ckpt: dict, run: Run, rec: Recorder) -> int:
    ctrl = run.controller
    ctrl.load_state_dict(ckpt["controller"])
    ctrl.load_buffers_state(ckpt["controller_buffers"])
    if ctrl.critic_opt is not None:
        ctrl.critic_opt.load_state_dict(ckpt["critic_opt"])
        ctrl.actor_opt.load_state_dict(ckpt["actor_opt"])
    if ctrl.basis_opt is not None and ckpt["basis_opt"] is not None:
        ctrl.basis_opt.load_state_dict(ckpt["basis_opt"])
    ctrl.last = {k: v.to(ctrl.R.device) for k, v in ckpt["last"].items()}
    run.sim.load_state_dict(ckpt["sim"])
    rec.load(ckpt["recorder"])
    return int(ckpt["step"])
