"""``ft_value=True``: the finite-time term's value is part of the critic's value, so the
control (62) is greedy for the value the critic evaluates (FTADPController, item 4)."""

import numpy as np
import pytest
import torch
from helpers import LQR_A, LQR_B, linear_controller, window_residual
from scipy.linalg import solve_continuous_are

from ftadp_torch.control import finite_time_value, sig
from ftadp_torch.controller import ProbingNoise


@pytest.mark.parametrize("b", [0.6, 0.75, 1.0])
def test_finite_time_value_is_the_potential_of_the_finite_time_term(b):
    """``grad_z V_ft = l1 sig(z)^{2b-1}`` (autograd against the term itself), ``V_ft =
    sum_i l1_i |z_i|^{2b} / (2b)`` in closed form, and the robots-innermost form equals
    the batch form."""
    p = 2 * b - 1
    l1 = torch.tensor([3.0, 0.5])
    z = (torch.randn(7, 2) * 2).requires_grad_(True)
    V = finite_time_value(z, sig(z, p) * l1, p)
    (g,) = torch.autograd.grad(V.sum(), z)
    torch.testing.assert_close(g, sig(z.detach(), p) * l1, rtol=1e-13, atol=0)
    closed = (l1 * z.detach().abs() ** (2 * b)).sum(-1) / (2 * b)
    torch.testing.assert_close(V.detach(), closed, rtol=1e-13, atol=0)
    zt = z.detach().T.contiguous()
    rows = finite_time_value(zt, sig(zt, p) * l1.reshape(-1, 1), p, robots=-1)
    torch.testing.assert_close(rows, V.detach(), rtol=1e-15, atol=0)
    zero = torch.zeros(1, 2)
    assert float(finite_time_value(zero, sig(zero, p) * l1, p)) == 0.0


A, BM = np.array(LQR_A), np.array(LQR_B)
L1 = 0.6


def _linear(dt: float, ft_value: bool, **kw):
    """The LQR check's plant and controller with the finite-time term at b = 1 (``l1 z``),
    learning off."""
    return linear_controller(dt, alpha_c=0.0, alpha_a=0.0, l1=L1, ft_value=ft_value, **kw)


def _relative_residual(dt: float, ft_value: bool) -> float:
    """``sum |z_B| / sum (window reward)`` with both weights at the CARE solution less the
    finite-time value ``l1 |z|^2 / 2``: then ``grad_z (L_w + V_ft) = 2 P z`` and the
    control is the LQR law, whose value is ``z^T P z``."""
    plant, ctrl = _linear(dt, ft_value)
    P = solve_continuous_are(A, BM, np.eye(2), np.eye(1))
    w = torch.tensor([P[0, 0] - L1 / 2, 2 * P[0, 1], P[1, 1] - L1 / 2])
    ctrl.critic.weight.data[:] = w
    ctrl.actor.weight.data[:] = w
    # from off the line x_1 = -x_2 (an eigenvector of A on which the LQR input is zero)
    ratio = window_residual(plant, ctrl, dt, [[1.0, 0.5]], 8.0)
    # the critic's value is w^T phi + l1 |z|^2 / 2 = z^T P z where ft_value holds
    z = ctrl.last["z"]  # the last step's error, before its plant step
    want = (z @ torch.tensor(P) * z).sum(-1)
    return ratio, float((ctrl.last["value"] - want).abs() / want.abs())


def test_the_residual_vanishes_at_the_riccati_value_less_the_finite_time_value():
    """With ``ft_value`` the IRL residual (63) of ``L_w = z^T P z - l1 |z|^2 / 2`` (P the
    CARE solution) vanishes up to the discretisation's error, first order in dt (the
    input is held over each step: halving dt halves it; its size, about ``lambda dt / 2``
    with the closed loop's rates ``lambda`` of 1-2 /s, bounds it by 1e-2 at dt = 0.01;
    measured 6.5e-4), and
    ``L_hat`` is ``z^T P z``. Without it
    the same weights leave the residual of the missing ``l1 |z|^2 / 2``, a fraction of the reward
    itself (``l1 / 2`` against P's entries of 0.4-1.1)."""
    coarse, v_coarse = _relative_residual(0.01, True)
    fine, _ = _relative_residual(0.005, True)
    assert coarse < 1e-2, coarse
    assert 0.4 < fine / coarse < 0.6, (coarse, fine)
    assert v_coarse < 1e-12, v_coarse  # the value the critic reports
    paper, v_paper = _relative_residual(0.01, False)
    assert paper > 0.2, paper
    assert v_paper > 0.2, v_paper


def test_ft_value_names_what_it_does_not_implement():
    with pytest.raises(ValueError, match=r"ft_value \(true\) is not implemented with replay"):
        _linear(0.01, True, replay_size=10)
    noise = ProbingNoise(amplitude=1.0, seed=0)
    with pytest.raises(ValueError, match="probing correction"):
        _linear(0.01, True, probing=noise)
    _linear(0.01, True, probing=noise, probing_correction=False)  # without: allowed
