"""The fixed-step closed loop of a delay plant and an optional controller."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from ..systems.base import DelaySystem
from .history import History, HistoryBuffer
from .integrators import Integrator, get_integrator


class Controller(Protocol):
    """What :func:`simulate` needs of a controller.

    ``reset`` is called once with the batch size and the start time; ``__call__`` at every
    grid time ``t_n`` with the measured controlled state ``[B, n]`` returns the input
    ``[B, m]``, held constant over the step (zero-order hold, as a digital controller
    does). A learning controller updates its weights inside ``__call__``.
    """

    def reset(self, batch: int, t_start: float) -> None: ...

    def __call__(self, t: float, y: Tensor) -> Tensor: ...


@dataclass
class Trajectory:
    """Samples of a run: ``t`` ``[K]`` (s), ``x`` ``[K, B, N]`` (the integrated state, the
    controlled states first) and ``u`` ``[K, B, m]`` (the input applied from each sample
    time on; at the last sample, the input of the last step, held).  With
    ``record_every = 1`` and ``N`` steps, ``K = N + 1``."""

    t: Tensor
    x: Tensor
    u: Tensor
    names: tuple[str, ...] = ()

    def __getitem__(self, name: str) -> Tensor:
        """The samples ``[K, B]`` of the state called ``name``."""
        try:
            return self.x[..., self.names.index(name)]
        except ValueError:
            raise KeyError(f"no state {name!r}; states: {', '.join(self.names)}") from None


class Simulator:
    r"""Integrates ``x' = f(t, x, x(t - delay), u)`` on the grid ``t_n = t_start + n dt``.

    Parameters
    ----------
    system: the plant, a :class:`~ftadp_torch.systems.DelaySystem`.
    dt: the step in seconds, > 0.
    method: an integrator name (``"rk4"``, ``"euler"``) or instance.
    history: the controlled states for ``s <= t_start``: a callable ``s -> [B, n]`` or a
        ``[B, n]`` tensor (constant history).  Its value at ``t_start`` is the initial
        state.
    controller: called at each ``t_n``; its input is held over the step.
    input: with no controller, an open-loop input ``t -> [B, m]`` evaluated at every stage
        time (so RK4 keeps its order); with neither, ``u = 0``.
    aux0: the initial auxiliary states ``[B, N - n]`` (default: the plant's).
    """

    def __init__(
        self,
        system: DelaySystem,
        dt: float,
        *,
        method: str | Integrator = "rk4",
        history: History,
        controller: Controller | None = None,
        input: Callable[[float], Tensor] | None = None,
        aux0: Tensor | None = None,
        t_start: float = 0.0,
    ) -> None:
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite number > 0 (seconds), got {dt}")
        if controller is not None and input is not None:
            raise ValueError("give either a controller or an open-loop input, not both")
        self.system, self.dt = system, float(dt)
        self.integrator = get_integrator(method)
        self.controller, self.input = controller, input
        self.t_start = float(t_start)
        hist = history if callable(history) else torch.as_tensor(history)
        x0 = hist(self.t_start) if callable(hist) else hist
        if x0.ndim == 1:
            x0 = x0.unsqueeze(0)
        n = system.state_dim
        if x0.ndim != 2 or x0.shape[1] != n:
            raise ValueError(f"history must give [B, {n}] states, got shape {list(x0.shape)}")
        batch = x0.shape[0]
        dtype, device = _dtype_device(system, x0)
        x0 = x0.to(dtype=dtype, device=device)
        if callable(hist):
            user_hist = hist
            hist = lambda s: user_hist(s).to(dtype=dtype, device=device)  # noqa: E731
        else:
            hist = x0
        if input is not None:
            user_input = input
            self.input = lambda t: user_input(t).to(dtype=dtype, device=device)  # noqa: E731
        self.batch = batch
        aux = system.initial_aux(batch, dtype, device) if aux0 is None else aux0
        self.x = torch.cat((x0, aux.to(dtype=dtype, device=device)), dim=-1)
        self.n = 0
        self.delay = float(system.delay)
        self.buffer = HistoryBuffer(
            batch,
            n,
            self.dt,
            HistoryBuffer.capacity_for(self.delay, self.dt),
            hist,
            derivatives=True,
            t_start=self.t_start,
            dtype=dtype,
            device=device,
        )
        self.u = system.zero_input(batch, dtype, device)
        if controller is not None:
            controller.reset(batch, self.t_start)

    @property
    def t(self) -> float:
        return self.t_start + self.n * self.dt

    def _rhs(self, t: float, x: Tensor, c: float) -> Tensor:
        n = self.system.state_dim
        delayed = x[:, :n] if self.delay == 0.0 else self.buffer(t - self.delay)
        u = self.input(t) if self.input is not None else self.u
        return self.system.f(t, x, delayed, u)

    def step(self) -> Tensor:
        """Advance one step; returns the input applied over it ``[B, m]``."""
        t, x = self.t, self.x
        if self.controller is not None:
            self.u = self.controller(t, self.system.output(x))
        elif self.input is not None:
            self.u = self.input(t)
        k1 = self._rhs(t, x, 0.0)
        self.buffer.push(x[:, : self.system.state_dim], k1[:, : self.system.state_dim])
        self.x = self.integrator.step(self._rhs, t, x, self.dt, k1)
        self.n += 1
        return self.u

    def state_dict(self) -> dict:
        return {
            "x": self.x.clone(),
            "n": self.n,
            "u": self.u.clone(),
            "buffer": self.buffer.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.x = state["x"].to(self.x)
        self.u = state["u"].to(self.u)
        self.n = int(state["n"])
        self.buffer.load_state_dict(state["buffer"])


def _dtype_device(system: DelaySystem, x0: Tensor) -> tuple[torch.dtype, torch.device]:
    """The plant's floating dtype and device (its buffers), else the history's."""
    for buf in system.buffers():
        if buf.is_floating_point():
            return buf.dtype, buf.device
    return x0.dtype, x0.device


def n_steps(t_final: float, dt: float) -> int:
    """The number of steps of length dt in [0, t_final]; t_final must be a multiple of dt
    to 1e-9 relative."""
    steps = round(t_final / dt)
    if steps < 1 or abs(steps * dt - t_final) > 1e-9 * max(1.0, abs(t_final)):
        raise ValueError(f"t_final={t_final} must be a positive multiple of dt={dt}")
    return steps


def simulate(
    system: DelaySystem,
    t_final: float,
    dt: float,
    *,
    method: str | Integrator = "rk4",
    history: History | None = None,
    controller: Controller | None = None,
    input: Callable[[float], Tensor] | None = None,
    record_every: int = 1,
) -> Trajectory:
    """Integrate ``system`` over ``[0, t_final]`` with a fixed step ``dt``.

    ``history`` is a callable ``s -> [B, n]`` for ``s <= 0`` or a ``[B, n]`` tensor for a
    constant history (default: zeros, B = 1).  With no controller the input is
    ``input(t)`` or zero.  Returns a :class:`Trajectory` with ``t`` ``[N/record_every + 1]``
    and ``x`` ``[K, B, N]``.
    """
    if history is None:
        history = torch.zeros(1, system.state_dim, dtype=torch.float64)
    if record_every < 1:
        raise ValueError(f"record_every must be >= 1, got {record_every}")
    sim = Simulator(system, dt, method=method, history=history, controller=controller, input=input)
    steps = n_steps(t_final, dt)
    k_total = steps // record_every + 1
    xs = sim.x.new_empty(k_total, *sim.x.shape)
    us = sim.x.new_empty(k_total, sim.batch, system.input_dim)
    ts = torch.empty(k_total, dtype=torch.float64)
    xs[0] = sim.x
    ts[0] = sim.t
    for i in range(steps):
        u = sim.step()
        if i % record_every == 0:
            us[i // record_every] = u
        if (i + 1) % record_every == 0:
            k = (i + 1) // record_every
            xs[k] = sim.x
            ts[k] = sim.t
    k = steps // record_every + 1
    if steps % record_every == 0:  # the last sample: the input is held (no extra learning step)
        us[k - 1] = input(sim.t) if input is not None else sim.u
    return Trajectory(ts[:k], xs[:k], us[:k], tuple(system.state_names))
