r"""How well the critic predicts the cost-to-go of its own policy (``value_error``).

The critic is trained to satisfy the discounted Bellman recursion (43) with the reward
scaled by ``kappa``, so ``L_hat(Gamma) / kappa`` estimates the infinite-horizon discounted
cost-to-go of the policy it is paired with,

.. math:: V(t) = \int_t^\infty e^{-\chi (\tau - t)} r(\tau)\, d\tau .

The check freezes the run's final weights (robot 0's, critic and actor, and a trained
basis), starts ``M`` copies of the plant at ``t = 0`` from initial states drawn about the
run's ``x0`` (``x0 + U(-s, s)`` per state, constant histories), and simulates the frozen
policy on the same plant for a horizon ``H``, accumulating the discounted cost of the
applied input (the left rule of :func:`~ftadp_torch.metrics.add_step_cost`).  The tail
beyond ``H`` is the critic's own ``e^{-chi H} L_hat(Gamma(H)) / kappa`` (stated in the
output as ``tail_fraction``: with ``chi H = 3`` it is 5 % of the value, so a critic
error there enters the Monte Carlo value at a twentieth).  Then

``value_error = |V_hat - V_mc| / |V_mc|`` over the ``M`` samples (Euclidean norms),
``V_hat = L_hat(Gamma(0)) / kappa``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from omegaconf import DictConfig, OmegaConf

from .metrics import add_step_cost
from .sim import n_steps


def frozen_config(cfg: DictConfig, samples: int, horizon: float, spread: float) -> DictConfig:
    """The run's config with ``samples`` robots about its ``x0`` over ``horizon`` seconds,
    learning, probing and replay off (the weights are copied in after building)."""
    c = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    c.trainer.batch_size = int(samples)
    c.trainer.x0_spread = float(spread)
    c.trainer.t_final = float(horizon)
    c.trainer.resume = None
    ctl = c.controller
    ctl.learn_critic = False
    ctl.learn_actor = False
    ctl.probing.amplitude = 0.0
    if "replay" in ctl:
        ctl.replay.size = 0
    return c


def value_check(cfg: DictConfig, controller, build: Callable) -> dict:
    """``value_error`` and its parts (see the module docstring) for a finished run whose
    controller is ``controller``; ``build`` makes a run from a config
    (:func:`ftadp_torch.build.build`).  Returns ``{}`` where the check is off
    (``trainer.value_check.samples = 0``) or the controller does not learn."""
    vc = cfg.trainer.value_check
    if int(vc.samples) == 0 or getattr(controller, "critic", None) is None:
        return {}
    from .fused import FusedLoop

    c = frozen_config(cfg, int(vc.samples), float(vc.horizon), float(vc.spread))
    run = build(c)
    ctrl, sim = run.controller, run.sim
    with torch.no_grad():
        for mine, theirs in ((ctrl.critic, controller.critic), (ctrl.actor, controller.actor)):
            mine.weight.copy_(theirs.weight[:1].expand_as(mine.weight))
            mine.basis.load_state_dict(theirs.basis.state_dict())
    steps = n_steps(float(vc.horizon), float(cfg.trainer.dt))
    if steps < 2:
        return {}
    dt, chi, kappa = sim.dt, float(ctrl.chi), float(ctrl.kappa)
    acc = torch.zeros(2, sim.batch, dtype=sim.x.dtype, device=sim.x.device)
    fused = None if FusedLoop.supports(sim) else FusedLoop(sim)

    def advance(k: int, accumulate: bool) -> None:
        if fused is not None:
            fused.advance(k, acc if accumulate else None, torch.zeros_like(acc[0]))
            return
        for _ in range(k):
            t_n = sim.t
            sim.step()
            if accumulate:
                add_step_cost(acc[1], ctrl.last["r_applied"], t_n, chi, dt)

    with torch.no_grad():
        advance(1, True)
        v0 = ctrl.last["value"].clone()
        advance(steps - 2, True)
        advance(1, False)  # the critic's value at t_{N-1}, where the integral stops
        t_end = (steps - 1) * dt
        tail = math.exp(-chi * t_end) * ctrl.last["value"] / kappa
    v_mc = (acc[1] + tail).double().cpu()
    v_hat = (v0 / kappa).double().cpu()
    finite = bool(torch.isfinite(v_mc).all() and torch.isfinite(v_hat).all())
    err = float((v_hat - v_mc).norm() / v_mc.norm()) if finite else None
    return {
        "value_error": err,
        "value_check": {
            "samples": int(vc.samples),
            "horizon_s": float(vc.horizon),
            "spread": float(vc.spread),
            "critic_value": _finite_or_none(v_hat),
            "monte_carlo_value": _finite_or_none(v_mc),
            "tail_fraction": float((tail.double().cpu() / v_mc).abs().mean()) if finite else None,
            "backend": "fused" if fused is not None else "eager",
        },
    }


def _finite_or_none(v: torch.Tensor) -> list:
    """A list for metrics.json (which holds no NaN or inf): a non-finite entry is None."""
    return [float(x) if math.isfinite(x) else None for x in v.tolist()]
