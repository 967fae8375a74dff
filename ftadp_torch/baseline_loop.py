r"""The closed loop of a simulator and a baseline controller (PI, LQR), advanced ``k`` steps
at a time: the fused path of the baselines.

A step is the baseline's own ``__call__`` at a tensor time (its law, written once in
:mod:`ftadp_torch.baselines`) and the fused step's plant half
(:class:`~ftadp_torch.plant_step.PlantStep`: RK4 or Euler over the plant's ``f``, the delayed
state from the history rings, off-grid delays, disturbances at the stages' own times).
No Python branch on data and no host read inside a step, so ``compile=True`` hands a
chunk of ``chunk`` steps to :func:`torch.compile` as one graph (the rest of a call runs
eagerly; a compiler error falls back to the eager step with a warning).  The trainer's
accumulators and recorder are kept as its eager loop keeps them: the control energy,
the realised cost of (8) with the run's cost weights
(:func:`~ftadp_torch.run_metrics.utility_of`), ``max |u|``, a sample every
``rec.every`` steps.  Equal to the generic loop to rounding
(``tests/test_baseline_loop.py``).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from .baselines import LQRController, PIController
from .graphs import Chunks, loop_mode, signature
from .metrics import add_step_cost, add_step_energy
from .plant_step import PlantStep, plant_refusal
from .run_metrics import CostSpec, utility_of, weights_of
from .samples import Recorder
from .sim import Simulator

#: the baselines whose ``__call__`` runs at a tensor time (exact types)
BASELINES = (PIController, LQRController)


def refusal(sim: Simulator) -> str:
    """``""`` if :class:`BaselineLoop` can run this simulator, else the reason."""
    if type(sim.controller) not in BASELINES:
        return "the controller is not a PIController or LQRController"
    return plant_refusal(sim)


class BaselineLoop:
    """Advance a (simulator, baseline) pair ``k`` steps at a time, in place: after
    :meth:`advance` the simulator and controller are as after ``k`` calls of
    ``sim.step()``.  ``spec``: the run's cost (``None``: no realised cost, as the
    trainer's eager loop)."""

    layout = "batch"
    shards = workers = 1

    def __init__(
        self, sim: Simulator, *, compile: bool = False, chunk: int = 5, spec: CostSpec | None = None
    ) -> None:
        why = refusal(sim)
        if why:
            raise ValueError(f"the fused baseline loop does not support this run: {why}")
        self.sim, self.ctrl, self.spec = sim, sim.controller, spec
        self.plant = PlantStep(sim)
        self.chunks = Chunks(
            self._chunk,
            int(chunk),
            compile=compile,
            key=lambda: signature("baseline", sim.x, sim.buffer.values, sim.buffer.rates),
            what="running the baseline loop eagerly",
        )

    @property
    def compile(self) -> bool:
        """Whether whole chunks run compiled (``False`` after a compiler error)."""
        return self.chunks.compile

    @staticmethod
    def supports(sim: Simulator) -> str:
        return refusal(sim)

    def _step(self, n: Tensor, x, hx, hf, energy, max_u) -> tuple[Tensor, Tensor]:
        """One step at grid index ``n``: the baseline's input at ``t_n`` (its ``last``
        set as its eager call sets it), then the plant over the step."""
        sim, ctrl, dt = self.sim, self.ctrl, self.sim.dt
        t = n.to(x.dtype) * dt + sim.t_start
        u = ctrl(t, x[:, : self.plant.n])
        x_new = self.plant.integrate(n, t, x, u, hx, hf)
        if energy is not None:
            add_step_energy(energy[0], u, dt)
            if self.spec is not None:
                add_step_cost(energy[1], utility_of(ctrl, self.spec), t, self.spec.chi, dt)
            torch.maximum(max_u, u.abs().amax(-1), out=max_u)
        return x_new, u

    def _chunk(self, k: int) -> Callable:
        def run(n, x, hx, hf, energy, max_u):
            u = None
            for i in range(k):
                x, u = self._step(n + i, x, hx, hf, energy, max_u)
            return x, u

        return run

    def advance(
        self,
        k: int,
        energy: Tensor | None = None,
        max_u: Tensor | None = None,
        rec: Recorder | None = None,
    ) -> Tensor:
        """Run ``k >= 1`` steps (``energy [2, B]``: the energy and the realised cost;
        ``rec``: the run's recorder, written at its samples); returns the last input.  In
        the mode of :func:`~ftadp_torch.graphs.loop_mode`."""
        with loop_mode(self.compile):
            return self._advance(k, rec, energy, max_u)

    def _advance(self, k, rec, energy, max_u) -> Tensor:
        sim = self.sim
        k = int(k)
        if k < 1:
            raise ValueError(f"k must be >= 1 steps, got {k}")
        end, u = sim.n + k, sim.u
        while sim.n < end:
            stop = end if rec is None else min(end, (sim.n // rec.every + 1) * rec.every)
            u = self._run(stop - sim.n, energy, max_u)
            if rec is not None and sim.n % rec.every == 0:
                w = weights_of(self.ctrl, sim.x)
                rec.write(sim.n // rec.every, sim.t, sim.x, self.ctrl.reference(sim.t), u, *w,
                          self.plant.n)  # fmt: skip
                rec.k = sim.n // rec.every + 1
        return u

    def _run(self, k: int, energy, max_u) -> Tensor:
        sim = self.sim
        n = torch.tensor(sim.n, device=sim.x.device)
        hx, hf = sim.buffer.values, sim.buffer.rates
        (x, u), _ = self.chunks.run(k, n, sim.x, hx, hf, energy, max_u)
        sim.x, sim.u = x, u
        sim.n += k
        sim.buffer.count += k
        return u
