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
error there enters the Monte Carlo value at a twentieth; a negative one counts as 0, see
:func:`_report`).  Then

``value_error = |V_hat - V_mc| / |V_mc|`` over the ``M`` samples (Euclidean norms),
``V_hat = L_hat(Gamma(0)) / kappa``.

Where the run stepped on the compiled loop without probing noise (and with one reference
for its robots, not ``trainer.reference_spread``), the check runs on
that loop itself (:meth:`~ftadp_torch.fused.FusedLoop.restart` from each batch of initial
states, every weight set to robot 0's and the learning masked off, a scratch recorder of
the run's shapes): the graph the run compiled, no second compilation, the same
equations; the run's tensors are the check's afterwards (the run has been saved and
measured before).  Elsewhere, and where the run's graph holds probing noise (a rollout
on it would charge the frozen policy with the noise's cost), it builds a run of ``M``
robots with learning and probing off and steps it on the fused loop's eager step (or
the generic one).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from omegaconf import DictConfig, OmegaConf

from .metrics import add_step_cost
from .samples import Recorder
from .schemas import one_policy
from .sim import n_steps


def frozen_config(cfg: DictConfig, samples: int, horizon: float, spread: float) -> DictConfig:
    """The run's config with ``samples`` robots about its ``x0`` over ``horizon`` seconds,
    one episode, learning, probing, replay, extrapolation and policy iteration off (the
    weights are copied in after building)."""
    c = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    c.trainer.batch_size = int(samples)
    c.trainer.x0_spread = float(spread)
    c.trainer.t_final = float(horizon)
    c.trainer.resume = None
    one_policy(c)
    ctl = c.controller
    ctl.learn_critic = False
    ctl.learn_actor = False
    ctl.probing.amplitude = 0.0
    if "replay" in ctl:
        ctl.replay.size = 0
    if "extrapolation" in ctl:
        ctl.extrapolation.points = 0
    return c


def value_check(
    cfg: DictConfig, controller, build: Callable, loop=None, rec: Recorder | None = None
) -> dict:
    """``value_error`` and its parts (see the module docstring) for a finished run whose
    controller is ``controller``; ``build`` makes a run from a config
    (:func:`ftadp_torch.build.build`); ``loop`` and ``rec``: the run's
    :class:`~ftadp_torch.fused.FusedLoop` and recorder, if it had them (a compiled loop is
    reused).  Returns ``{}`` where the check is off (``trainer.value_check.samples = 0``)
    or the controller does not learn."""
    vc = cfg.trainer.value_check
    if int(vc.samples) == 0 or getattr(controller, "critic", None) is None:
        return {}
    steps = n_steps(float(vc.horizon), float(cfg.trainer.dt))
    if steps < 2:
        return {}
    own = loop is not None and loop.compile and loop.ctrl is controller
    if own and not _probed(loop) and controller.reference.robots == 1:
        return _report(vc, *_on_the_run_loop(cfg, loop, rec, steps), "compiled")
    from .fused import FusedLoop

    c = frozen_config(cfg, int(vc.samples), float(vc.horizon), float(vc.spread))
    run = build(c)
    ctrl, sim = run.controller, run.sim
    with torch.no_grad():
        for mine, theirs in ((ctrl.critic, controller.critic), (ctrl.actor, controller.actor)):
            mine.weight.copy_(theirs.weight[:1].expand_as(mine.weight))
            mine.basis.load_state_dict(theirs.basis.state_dict())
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
    return _report(vc, v_hat, v_mc, tail.double().cpu(), "fused" if fused is not None else "eager")


def _probed(loop) -> bool:
    """Whether the run's compiled step adds probing noise: its graph holds the noise, so
    rollouts on it would charge the frozen policy with the noise's cost (the check
    then builds a run of its own, with the noise off)."""
    return getattr(loop.step, "probing", None) is not None


def _on_the_run_loop(cfg: DictConfig, loop, rec: Recorder | None, steps: int) -> tuple:
    """``(V_hat, V_mc, tail)`` of the ``M`` samples (``[M]`` each, float64) on the run's
    own compiled loop (see the module docstring): ``ceil(M / B)`` restarts of its ``B``
    robots, the last one's spare robots on copies of the last sample."""
    from .build import initial_states

    vc, ctrl, sim = cfg.trainer.value_check, loop.ctrl, loop.sim
    M, B, x = int(vc.samples), sim.batch, sim.x
    x0s = initial_states(cfg.trainer, ctrl.n, M, float(vc.spread))
    dt, chi, kappa = sim.dt, float(ctrl.chi), float(ctrl.kappa)
    acc = torch.zeros(2, B, dtype=x.dtype, device=x.device)
    max_u = torch.zeros(B, dtype=x.dtype, device=x.device)
    scratch = None if rec is None else rec.scratch_like()
    t_end = (steps - 1) * dt
    # the run's constant history is its initial state, which the run's readers after the
    # check (the optimum J*, from x0) still read: restarts overwrite it, so it goes back
    history = loop.hist0.clone()
    try:
        return _restarts(loop, x0s, steps, scratch, acc, max_u, chi, kappa, t_end)
    finally:
        with torch.no_grad():
            loop.hist0.copy_(history)
            loop.hist0_rows.copy_(history.T)


def _restarts(loop, x0s, steps, scratch, acc, max_u, chi, kappa, t_end) -> tuple:
    """The check's samples on ``loop``, ``B`` at a time (see :func:`_on_the_run_loop`)."""
    ctrl, M, B = loop.ctrl, x0s.shape[0], loop.sim.batch
    with torch.no_grad():
        for w in (ctrl.critic.weight, ctrl.actor.weight):
            w.copy_(w[:1].expand_as(w).clone())
        ctrl.diverged_mask = torch.zeros(B, dtype=torch.bool, device=acc.device)
        out: list[list[torch.Tensor]] = [[], [], []]
        for i in range(0, M, B):
            part = x0s[i : i + B]
            part = torch.cat((part, part[-1:].expand(B - part.shape[0], -1)))
            loop.restart(part)
            acc.zero_()
            # the same calls as the run's (accumulators and recorder given: one graph)
            loop.advance(1, acc, max_u, scratch)
            v0 = ctrl.last["value"].clone()
            loop.advance(steps - 2, acc, max_u, scratch)
            cost = acc[1].clone()  # the integral stops at t_{N-1}
            loop.advance(1, acc, max_u, scratch)
            tail = math.exp(-chi * t_end) * ctrl.last["value"] / kappa
            take = min(B, M - i)
            for o, v in zip(out, (v0 / kappa, cost + tail, tail)):
                o.append(v[:take].double().cpu())
    v_hat, v_mc, tail = (torch.cat(o) for o in out)
    return v_hat, v_mc, tail


def _report(vc, v_hat: torch.Tensor, v_mc: torch.Tensor, tail: torch.Tensor, backend: str) -> dict:
    """The check's figures from ``V_hat``, ``V_mc`` (the integral to ``H`` plus the critic's
    tail) and the tail, ``[M]`` each.  A cost-to-go is ``>= 0`` (the reward of (8)-(9) is),
    so a negative tail (an indefinite critic, e.g. a quartic one, at a state far off) is
    no estimate of it: such a tail counts as 0, which is nearer to any value ``>= 0``, and
    ``negative_tails`` says how many there were."""
    negative = tail < 0
    v_mc = torch.where(negative, v_mc - tail, v_mc)
    tail = tail.clamp_min(0.0)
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
            "tail_fraction": float((tail / v_mc).abs().mean()) if finite else None,
            "negative_tails": int(negative.sum()),
            "backend": backend,
        },
    }


def _finite_or_none(v: torch.Tensor) -> list:
    """A list for metrics.json (which holds no NaN or inf): a non-finite entry is None."""
    return [float(x) if math.isfinite(x) else None for x in v.tolist()]
