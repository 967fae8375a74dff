"""The closed loop on every device this machine has: the CPU always, a CUDA GPU where one
is present.

On a GPU the steps run under ``torch.cuda.set_sync_debug_mode("error")``: a host-device
synchronisation inside a step (a ``.item()``, a data-dependent shape, a blocking copy)
raises, so these tests show that the loops the trainer runs with ``trainer.device=cuda``
(the generic step, the fused step, and with ``backend=compiled`` the compiled
robots-innermost step graph) never wait for the device.  The first call of each loop (the
step counter moved to the device, the compilation) is set-up and runs outside that mode.

Every device's steps equal the generic step on the CPU to rounding.  The tolerance: with
``b = 1`` (no chattering band) and a delay of 50 steps, a perturbation of 1e-13 in the
initial state grows to at most 4.6e-13 over the 600 steps (a factor under 5, measured
with the fused loop at every 100 steps); one step's results differ between two correct
implementations by a few units in the last place of values up to ~10 (a few 1e-15), so
600 steps differ by at most 600 * 1e-14 * 5 = 3e-11: ``1e-10``.
"""

import contextlib

import pytest
import torch
from helpers import assert_same_run, wmr_controller

from ftadp_torch.fused import FusedLoop
from ftadp_torch.sim import Simulator

STEPS = 600
TOL = 1e-10
GPU = torch.cuda.is_available()
NO_GPU = pytest.mark.skipif(not GPU, reason="no CUDA device on this machine")
# the GPU's cases stay in the report where there is none: -ra lists them as skipped
CASES = [("cpu", "fused")] + [
    pytest.param("cuda", loop, marks=NO_GPU, id=f"cuda-{loop}")
    for loop in ("eager", "fused", "compiled")
]


@contextlib.contextmanager
def no_host_sync(device: torch.device):
    """Inside, on a CUDA device, an operation that synchronises with the host raises."""
    if device.type != "cuda":
        yield
        return
    old = torch.cuda.get_sync_debug_mode()
    torch.cuda.set_sync_debug_mode("error")
    try:
        yield
    finally:
        torch.cuda.set_sync_debug_mode(old)


def _sim(device: str) -> Simulator:
    """16 robots (the rows layout's smallest batch), b = 1, a delay of 50 steps."""
    x0 = torch.rand(16, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    plant, ctrl = wmr_controller(batch=16, delay=0.05, b=1.0)
    plant.to(device=device, dtype=torch.float64)
    ctrl.to(device=device, dtype=torch.float64)
    return Simulator(plant, 1e-3, history=(x0 * 0.4).to(device), controller=ctrl)


def _run(device: str, loop: str) -> Simulator:
    sim = _sim(device)
    dev = sim.x.device
    with torch.no_grad():
        if loop == "eager":
            sim.step()  # set-up
            with no_host_sync(dev):
                for _ in range(STEPS - 1):
                    sim.step()
            return sim
        if loop == "compiled":  # the GPU's form of the rows layout: one graph per step
            fused = FusedLoop(sim, compile=True, layout="rows")
        else:
            fused = FusedLoop(sim, layout="batch")
        fused.advance(1)  # set-up (the step counter to the device; the compilation)
        with no_host_sync(dev):
            fused.advance(STEPS - 1)
        if loop == "compiled":
            assert fused.layout == "rows" and not fused._rows_loop
    return sim


@pytest.mark.parametrize(("device", "loop"), CASES)
def test_steps_make_no_host_sync_and_equal_the_cpu(device, loop):
    ref = _run("cpu", "eager")
    sim = _run(device, loop)
    assert sim.n == ref.n == STEPS
    assert sim.x.device.type == sim.controller.actor.weight.device.type == torch.device(device).type
    assert_same_run(sim, ref, TOL)
