"""Repeated episodes of one run (``trainer.episodes``): each episode's cost, and the
restart of the next from the run's initial states (or exploring starts about them)."""

from __future__ import annotations

import torch
from omegaconf import DictConfig

from .run_metrics import weights_of
from .samples import Recorder


def mean_cost(acc, diverged_at) -> float | None:
    """An episode's realised cost (8), the mean over the robots that have not diverged
    (as ``metrics.json``'s ``cost``); ``None`` if none is left."""
    ok = ~torch.isfinite(diverged_at).to(acc.device)
    return float(acc[1][ok].double().mean()) if bool(ok.any()) else None


def next_episode(
    cfg: DictConfig, run, fused, rec: Recorder, acc, max_u, explore: bool, episode: int
) -> None:
    """Start the next episode of ``trainer.episodes``: the run from its initial states
    again (:meth:`FusedLoop.restart <ftadp_torch.fused.FusedLoop.restart>`: the same
    tensors, so the compiled graph goes on), the weights as they are, the accumulators
    and the recorder from zero, the first sample recorded.  ``explore`` (an episode
    before the last): the initial states plus ``U(-s, s)`` per state, ``s =
    trainer.episode_spread`` (exploring starts, drawn from a generator seeded with the
    seed and the episode)."""
    from .build import initial_states

    sim, ctrl, t = run.sim, run.controller, cfg.trainer
    n = run.plant.state_dim
    x0 = initial_states(t, n, sim.batch, float(t.x0_spread))
    s = float(t.episode_spread)
    if explore and s > 0:
        gen = torch.Generator().manual_seed(int(t.seed) * 1_000_003 + episode)
        x0 = x0 + (2 * torch.rand(x0.shape, generator=gen, dtype=x0.dtype) - 1) * s
    fused.restart(x0)
    acc.zero_()
    max_u.zero_()
    rec.k = 0
    rec.record(sim.t, sim.x, ctrl.reference(sim.t), sim.u, *weights_of(ctrl, sim.x), n)
