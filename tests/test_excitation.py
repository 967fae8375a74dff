"""The probing noise and the Lyapunov-Krasovskii term (70) against their closed forms."""

import math

import pytest
import torch

from ftadp_torch.bases import PolynomialBasis
from ftadp_torch.controller import FTADPController, ProbingNoise
from ftadp_torch.networks import Actor, Critic
from ftadp_torch.systems import ConstantReference, LinearSystem

FREQS = (1.0, 3.7, 7.3, 11.1)


def test_probing_noise_is_its_formula():
    """``e(t) = a sum_k sin(w_k t + phi_{b,i,k}) / sqrt(K) e^{-t/decay}``, on before
    t_off, with the phases of each robot drawn from its own seed."""
    p = ProbingNoise(amplitude=2.0, frequencies=FREQS, t_off=5.0, decay=3.0, seed=4)
    p.reset(3, 2)
    assert p.phases.shape == (3, 2, 4)
    w = torch.tensor(FREQS, dtype=torch.float64)
    for t in (0.0, 0.37, 2.5):
        want = 2.0 * torch.sin(p.phases + w * t).sum(-1) / 2.0 * math.exp(-t / 3.0)
        assert torch.allclose(p(t), want, rtol=1e-14, atol=1e-15)
    assert p.active(4.99) and not p.active(5.0)
    # robot i's phases come from seed + 7919 i + 1 alone: a batch is its robots one by one
    for i in range(3):
        gen = torch.Generator().manual_seed(4 + 7919 * i + 1)
        phases = 2 * math.pi * torch.rand(2, 4, generator=gen, dtype=torch.float64)
        assert torch.equal(p.phases[i], phases)
    assert not torch.equal(p.phases[0], p.phases[1])
    with pytest.raises(ValueError, match="amplitude must be >= 0"):
        ProbingNoise(amplitude=-1.0)


def test_probing_noise_has_the_stated_power():
    """Without decay, K sinusoids of distinct frequencies, each of amplitude a/sqrt(K),
    have mean square a^2/2: the K (K - 1) cross terms average out, each to at most
    1 / (T min |w_j - w_k|) of a^2 / K over T, so over T = 2000 s the mean square is
    within 2 (K - 1) / (T min |w_j - w_k|) = 1.1e-3 of a^2/2 (sampled every 0.25 s, at no
    multiple of a period)."""
    p = ProbingNoise(amplitude=1.5, frequencies=FREQS, seed=0)
    p.reset(2, 1)
    t = torch.linspace(0.0, 2000.0, 400_001, dtype=torch.float64)
    e = torch.stack([p(float(s)) for s in t[::50]])  # [T, B, m], every 5 ms
    ms = (e * e).mean(0)
    assert torch.allclose(ms, torch.full_like(ms, 1.5**2 / 2), rtol=2e-3, atol=0)


def _lkf_controller(delay_estimate: float, n_lkf: int, Q3: float, dt: float = 1e-3):
    plant = LinearSystem([[0.0, 1.0], [-1.0, -2.0]], [[0.0], [1.0]])
    basis = PolynomialBasis(2, 2)
    return FTADPController(
        plant,
        ConstantReference([0.3, -0.2]),
        Critic(basis, 2, inputs=("z",)),
        Actor(basis, 2, inputs=("z",)),
        dt=dt,
        eps=10.0,
        delay_estimate=delay_estimate,
        n_lkf=n_lkf,
        Q3=Q3,
        learn_critic=False,
        learn_actor=False,
    )


@pytest.mark.parametrize("power", [1, 2])
def test_lkf_term_is_its_closed_form(power):
    """(70) ``L2 = Q3 sum_{theta=1}^{N} |psi(t - (theta-1) D) - psi(t - theta D)|^2``,
    ``D = t1hat / N``, on ``z(t) = c t^p`` (psi = [z, x_d], x_d constant, so only z
    moves): for p = 1 each difference is ``c D``, ``L2 = Q3 N D^2 |c|^2``; for p = 2 it is
    ``c (2 t D - (2 theta - 1) D^2)``.  D is a whole number of steps, so the look-ups are
    grid values, exact."""
    t1hat, N, Q3, dt = 0.1, 10, 2.0, 1e-3
    ctrl = _lkf_controller(t1hat, N, Q3, dt)
    ctrl.reset(1, 0.0)
    c = torch.tensor([[0.7, -1.3]], dtype=torch.float64)
    xd = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
    steps = 250
    for k in range(steps + 1):
        ctrl(k * dt, xd + c * (k * dt) ** power)
    t, D = steps * dt, t1hat / N
    if power == 1:
        want = Q3 * N * D * D * float((c * c).sum())
    else:
        want = Q3 * sum(
            float((c * c).sum()) * (2 * t * D - (2 * th - 1) * D * D) ** 2 for th in range(1, N + 1)
        )
    assert float(ctrl.lkf()) == pytest.approx(want, rel=1e-10)


def test_lkf_term_is_zero_without_a_delay_estimate():
    ctrl = _lkf_controller(0.0, 10, 1.0)
    ctrl.reset(1, 0.0)
    for k in range(20):
        ctrl(k * 1e-3, torch.randn(1, 2, dtype=torch.float64))
    assert torch.equal(ctrl.lkf(), torch.zeros(1, dtype=torch.float64))
