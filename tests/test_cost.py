import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from ftadp_torch.cost import kappa, resolve_kappa, saturation_cost, window_integral


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(-0.999, 0.999),
    eps=st.floats(0.05, 50.0),
    R=st.floats(0.01, 10.0),
)
def test_saturation_cost_matches_quadrature(x, eps, R):
    u = x * eps
    exact, _ = quad(
        lambda v: 2 * eps * math.atanh(v / eps) * R, 0.0, u, epsabs=1e-13, epsrel=1e-12, limit=200
    )
    got = saturation_cost(torch.tensor([[u]]), eps, R).item()
    assert got >= 0
    assert got == pytest.approx(exact, rel=1e-9, abs=1e-12 * eps * eps * R)


def test_saturation_cost_vector_zero_and_bound():
    eps = 2.0
    R = torch.tensor([1.0, 3.0])
    assert saturation_cost(torch.zeros(4, 2), eps, R).abs().max() == 0
    at_bound = saturation_cost(torch.tensor([[eps, -eps]]), eps, R).item()
    assert at_bound == pytest.approx(eps**2 * 2 * math.log(2) * 4.0, rel=1e-14)
    u = torch.tensor([[0.3, -1.1]])
    parts = [saturation_cost(u[:, i : i + 1], eps, R[i]).item() for i in range(2)]
    assert saturation_cost(u, eps, R).item() == pytest.approx(sum(parts), rel=1e-14)
    assert saturation_cost(u, eps, torch.diag(R)).item() == pytest.approx(sum(parts), rel=1e-14)


def test_saturation_cost_tends_to_quadratic():
    u = torch.tensor([[0.2, -0.5]])
    for eps in (1e2, 1e3):
        # U = u^T R u (1 + O(u^2/eps^2)): the relative gap is below (u/eps)^2
        q = (u * u).sum().item()
        assert abs(saturation_cost(u, eps, 1.0).item() - q) / q < (0.5 / eps) ** 2


def test_saturation_cost_small_inputs_are_accurate():
    # the series branch below |x| = 1e-3 agrees with quadrature relative to the value
    eps = 1.0
    for u in (1e-8, 3e-5, 9.99e-4, 1.001e-3):
        exact, _ = quad(lambda v: 2 * math.atanh(v), 0.0, u, epsabs=0, epsrel=1e-13)
        assert saturation_cost(torch.tensor([[u]]), eps).item() == pytest.approx(exact, rel=1e-10)


def test_kappa():
    assert kappa(0.1, 10.0) == pytest.approx(1 - math.exp(-1.0))
    assert resolve_kappa(0.0, 1.0, 1.0) == 1.0
    with pytest.raises(ValueError, match="give kappa"):
        resolve_kappa(0.0, 1.0, None)


def test_window_integral_exact_for_exponential():
    # int_{t-T}^t e^{-chi (tau - t + T)} e^{a tau} dtau in closed form; trapezoid error
    # is dt^2 T |f''| / 12 at most
    chi, a, t, T, M = 0.3, -0.7, 2.0, 0.5, 500
    dt = T / M
    taus = torch.linspace(t - T, t, M + 1)
    samples = torch.exp(a * taus).unsqueeze(-1)
    got = window_integral(samples, dt, chi).item()
    k = a - chi
    exact = math.exp(-chi * (T - t)) * (math.exp(k * t) - math.exp(k * (t - T))) / k
    bound = dt**2 * T * (k**2) * math.exp(chi * T) * math.exp(a * (t - T)) / 12
    assert abs(got - exact) <= bound
