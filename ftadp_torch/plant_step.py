r"""The simulator's half of the closed-loop step (:class:`PlantStep`): RK4 or Euler over
a plant's own ``f`` with the delayed state looked up in the history rings by the history's
Hermite weights, in the simulator's ``[B, ...]`` layout or robots-innermost (``dim=0``),
for the fused step (:class:`~ftadp_torch.step.Step`), the baselines' loop
(:class:`~ftadp_torch.baseline_loop.BaselineLoop`) and the CPU's compiled loop; with
what it needs to know of a plant (:func:`plant_refusal`) and of a delay on the step grid
(:func:`steps_of`, :func:`lag_of`)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .sim import Simulator
from .sim.history import hermite_weights
from .sim.integrators import RK4, Euler
from .systems import ConstantReference, SinusoidDisturbance, SinusoidReference
from .systems.base import DelaySystem

#: the references and disturbances it evaluates at a tensor time (exact types)
REFERENCES = (SinusoidReference, ConstantReference)
DISTURBANCES = (SinusoidDisturbance,)
INTEGRATORS = (RK4, Euler)


def steps_of(delay: float, dt: float) -> int | None:
    """``delay / dt`` if it is a whole number (to 1e-9 relative), else ``None``."""
    k = round(delay / dt)
    return k if abs(k * dt - delay) <= 1e-9 * max(1.0, delay) else None


def lag_of(pos: float) -> tuple[int, float]:
    """``(k, theta)`` with ``pos = k + theta``, ``0 <= theta < 1``, ``theta`` snapped to a
    whole step within 1e-9 (as the history buffer snaps a look-up)."""
    k = math.floor(pos)
    theta = pos - k
    if theta < 1e-9:
        return k, 0.0
    if theta > 1 - 1e-9:
        return k + 1, 0.0
    return k, theta


def _own_f(plant: DelaySystem) -> bool:
    """Whether the plant's ``f`` is written with the layout-agnostic helpers: it defines
    :meth:`~ftadp_torch.systems.base.DelaySystem.f_rows` (the robot, the linear plants,
    the Vamvoudakis-Lewis plant), so ``f`` is torch ops of ``t`` and the rows."""
    return type(plant).f_rows is not DelaySystem.f_rows


def plant_refusal(sim: Simulator) -> str:
    """``""`` if :class:`PlantStep` can integrate this simulator's plant and evaluate its
    controller's reference at a tensor time, else the reason it cannot."""
    ctrl = sim.controller
    plant = sim.system
    if not _own_f(plant):
        return f"the plant {type(plant).__name__} does not write f with the row helpers (f_rows)"
    dist = getattr(plant, "disturbance", None)
    if dist is not None and type(dist) not in DISTURBANCES:
        return "the disturbance is not a SinusoidDisturbance (evaluated at a tensor time)"
    if type(ctrl.reference) not in REFERENCES:
        return "the reference is not a SinusoidReference or ConstantReference"
    if type(sim.integrator) not in INTEGRATORS:
        return "the integrator is not rk4 or euler"
    if sim.buffer.history is None or callable(sim.buffer.history):
        return "the history is not a constant tensor"
    if 0 < sim.delay < sim.dt * (1 - 1e-9):
        return "the plant's delay is shorter than one step (its look-ups would extrapolate)"
    if sim.t_start != ctrl.t_start:
        return "the controller started at another time"
    return ""


def _axpy(x, h: float, k):
    """``x + h k`` for tensors, or row by row for lists of rows."""
    if isinstance(x, Tensor):
        return x + h * k
    return [a + h * b for a, b in zip(x, k)]


def _row(buf: Tensor, i: Tensor) -> Tensor:
    """``buf[i]`` for a 0-d index tensor, as a tensor op (no host read of ``i``)."""
    return buf.index_select(0, i.reshape(1)).squeeze(0)


class PlantStep:
    """The simulator's half of a step (:meth:`integrate`): RK4 or Euler over the plant's
    ``f`` with the delayed state from the history rings, for any controller; its
    constants made here from ``sim``."""

    def __init__(self, sim: Simulator) -> None:
        self.sim, self.ctrl, self.plant = sim, sim.controller, sim.system
        self.dt, self.t_start = sim.dt, sim.t_start
        self.K = steps_of(sim.delay, sim.dt)  # None off the grid
        self.delay = sim.delay
        #: per stage offset ``c`` (0, 1/2, 1 steps): the look-up's point ``k - n`` and
        #: fraction ``theta`` for the delayed state at ``t_n + c dt - delay``
        self.lags = {c: lag_of(c - sim.delay / sim.dt) for c in (0.0, 0.5, 1.0)}
        #: the ring points the stages read, ``k - n`` (one gather of them all), and per
        #: stage its Hermite terms ``(point, ring, weight)`` (ring 0 the values, 1 the rates)
        stages = (0.0, 0.5, 1.0) if type(sim.integrator) is RK4 else (0.0,)
        self.points = sorted(
            {b + j for b, th in map(self.lags.get, stages) for j in ((0, 1) if th else (0,))}
        )
        self.terms = {c: self._terms(*self.lags[c]) for c in stages}
        #: whether every point lies before ``n`` (a delay of two steps or more): then all
        #: the stages' look-ups are read at once, before the step's own point is pushed
        self.early = max(self.points) < 0
        dev = sim.x.device
        self._offsets = torch.tensor(self.points, dtype=torch.long, device=dev)
        self.n = sim.system.state_dim
        self.rk4 = type(sim.integrator) is RK4
        self.hist0 = sim.buffer.history  # the constant history [B, n]

    def _terms(self, base: int, theta: float) -> list[tuple[int, int, float]]:
        """A stage's look-up as ``(index into points, ring, weight)`` terms: the stored
        point ``base`` where ``theta = 0``, else the cubic Hermite interpolant
        (:func:`~ftadp_torch.sim.history.hermite_weights`) between ``base`` and
        ``base + 1``, values (ring 0) and rates (ring 1)."""
        i = self.points.index(base)
        if theta == 0.0:
            return [(i, 0, 1.0)]
        h00, h10, h01, h11 = hermite_weights(theta, self.dt)
        return [(i, 0, h00), (i, 1, h10), (i + 1, 0, h01), (i + 1, 1, h11)]

    def _delayed(self, n: Tensor, cs: tuple, hx: Tensor, hf: Tensor, hist: Tensor) -> list:
        """The controlled states at the stage times ``t_n + c dt - delay``, ``c`` in
        ``cs``, each ``[B, n]`` (the rings' layout: ``[n, B]`` for the rows step's, with
        ``hist`` the same), as the simulator's
        :class:`~ftadp_torch.sim.history.HistoryBuffer` gives them: before ``t_start`` the
        history; else the cubic Hermite interpolant between the stored points ``k`` and
        ``k + 1`` (values and rates) at the fraction ``theta``, a stored point where
        ``theta = 0``.  A constant delay fixes ``k - n`` and ``theta`` per stage
        (:attr:`lags`), so the look-ups are one gather of the points they read from each
        ring and a few products (:attr:`terms`)."""
        cap = hx.shape[0]
        idx = torch.clamp(n + self._offsets, min=0) % cap
        rings = (hx.index_select(0, idx).unbind(0), hf.index_select(0, idx).unbind(0))
        out = []
        for c in cs:
            (i, r, w), *rest = self.terms[c]
            val = rings[r][i] if w == 1.0 else rings[r][i] * w
            for i, r, w in rest:
                val = val + rings[r][i] * w
            out.append(torch.where(n < -self.lags[c][0], hist, val))
        return out

    def integrate(self, n: Tensor, t: Tensor, x, u, hx, hf, hist=None, dim: int = -1) -> Tensor:
        """RK4 (or Euler) over ``f``, the stages at their own times, the delayed state of
        each from :meth:`_delayed` (without a delay, the stage's own state); the step's
        point and rate pushed into the rings after ``k1``, as the simulator does.
        ``dim=0``: the robots-innermost tensors of the rows step (``x [N, B]``, ``u [m,
        B]``, the rings ``[cap, n, B]``, ``hist [n, B]``), the stages then lists of rows
        ``[B]`` through the plant's ``f_rows`` (a stacked ``[N, B]`` stage would be stored
        and re-read: 5-7 % of a rows step at 256-4096 robots); the constant history is
        ``hist`` (default: the simulator's)."""
        dt, nz, lag = self.dt, self.n, self.delay > 0
        hist = self.hist0 if hist is None else hist
        rows = dim == 0
        if rows:
            fr, ur = self.plant.f_rows, u.unbind(0)
            f = lambda t, x, d, u: fr(t, x, d.unbind(0), ur)  # noqa: E731
            ctl = lambda v: torch.stack(list(v[:nz]))  # noqa: E731
            x = x.unbind(0)
        else:
            f, ctl = self.plant.f, lambda v: v[:, :nz]
        later = (0.5, 1.0) if self.rk4 else ()
        if lag:  # every stage's look-up at once where they all precede the push
            first = (0.0, *later) if self.early else (0.0,)
            d = self._delayed(n, first, hx, hf, hist)
        k1 = f(t, x, d[0] if lag else ctl(x), u)
        idx = (n % hx.shape[0]).reshape(1)
        hx.index_copy_(0, idx, ctl(x).unsqueeze(0))
        hf.index_copy_(0, idx, ctl(k1).unsqueeze(0))
        if not self.rk4:
            out = _axpy(x, dt, k1)
        else:
            h = 0.5 * dt
            if lag and not self.early:
                d = d + self._delayed(n, later, hx, hf, hist)
            x2 = _axpy(x, h, k1)
            k2 = f(t + h, x2, d[1] if lag else ctl(x2), u)
            x3 = _axpy(x, h, k2)
            k3 = f(t + h, x3, d[1] if lag else ctl(x3), u)
            x4 = _axpy(x, dt, k3)
            k4 = f(t + dt, x4, d[2] if lag else ctl(x4), u)
            if rows:
                acc = [(a + b) * 2.0 + c + d for a, b, c, d in zip(k2, k3, k1, k4)]
            else:
                acc = (k2 + k3) * 2.0 + k1 + k4
            out = _axpy(x, dt / 6.0, acc)
        return torch.stack(list(out)) if rows else out  # (the rows' new state [N, B])
