"""The metrics of ``ftadp_torch.metrics`` on hand-made sequences with known answers."""

import math

import pytest
import torch

from ftadp_torch import metrics as M

T = torch.arange(11, dtype=torch.float64) * 0.1  # 0, 0.1, ..., 1.0 s


def _err(*values):
    return torch.tensor(values, dtype=torch.float64)


@pytest.mark.parametrize(
    "err,expected",
    [
        # never leaves the band: settled from the first sample
        (_err(*[0.05] * 11), 0.0),
        # never settles: still above at the last sample
        (_err(*[0.5] * 11), math.nan),
        # leaves, comes back at sample 3, stays: the first sample after the last violation
        (_err(0.5, 0.3, 0.2, 0.05, 0.04, 0.03, 0.02, 0.01, 0.01, 0.01, 0.01), 0.3),
        # re-entry: in at sample 2, out again at sample 6, back in at 7 for good
        (_err(0.5, 0.2, 0.05, 0.04, 0.03, 0.02, 0.2, 0.01, 0.01, 0.01, 0.01), 0.7),
        # exactly on the band's edge counts as within (|z| <= delta)
        (_err(0.5, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1), 0.1),
        # a NaN tail (a diverged robot) never settles, whatever came before
        (
            _err(0.5, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, math.nan, math.nan, math.nan),
            math.nan,
        ),
        # a NaN in the middle is a violation: settled only after it
        (_err(0.05, 0.05, 0.05, 0.05, math.nan, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05), 0.5),
    ],
)
def test_settling_time_on_hand_made_errors(err, expected):
    ts = float(M.settling_time(T, err, 0.1))
    if math.isnan(expected):
        assert math.isnan(ts)
    else:
        assert ts == pytest.approx(expected, abs=1e-12)


def test_settling_time_is_batched_per_robot():
    a = _err(0.5, 0.3, 0.2, 0.05, 0.04, 0.03, 0.02, 0.01, 0.01, 0.01, 0.01)
    b = _err(*[0.5] * 10, math.nan)
    c = _err(*[0.01] * 11)
    ts = M.settling_time(T, torch.stack((a, b, c), dim=1), 0.1)
    assert ts.shape == (3,)
    assert ts[0] == pytest.approx(0.3) and math.isnan(ts[1]) and ts[2] == 0.0


def test_control_energy_of_a_constant_input_is_u_squared_T():
    # u = (3, -4) held for 1 s: |u|^2 T = 25, for each robot; the left rule is exact
    u = torch.tensor([3.0, -4.0], dtype=torch.float64).expand(11, 2, 2)
    assert torch.allclose(M.control_energy(T, u), torch.full((2,), 25.0), rtol=1e-14)
    # the running form over the same steps gives the same sum
    acc = torch.zeros(2, dtype=torch.float64)
    for k in range(10):
        M.add_step_energy(acc, u[k], 0.1)
    assert torch.allclose(acc, M.control_energy(T, u), rtol=1e-14)


def test_control_energy_is_the_left_rule():
    # u(t) = t on [0, 1]: the left rule sums 0.1 * (0^2 + ... + 0.9^2) = 0.285 (not 1/3),
    # the value of an input held over each step
    u = T.reshape(11, 1, 1)
    assert float(M.control_energy(T, u)) == pytest.approx(0.285, rel=1e-13)
    # robots innermost: the inputs along dim 0
    acc = torch.zeros(1, dtype=torch.float64)
    for k in range(10):
        M.add_step_energy(acc, u[k].T, 0.1, dim=0)
    assert float(acc) == pytest.approx(0.285, rel=1e-13)


def test_saturation_fraction_counts_samples_with_any_input_near_the_bound():
    eps = 10.0
    u = torch.zeros(4, 2, 2, dtype=torch.float64)
    u[1, 0, 0] = 9.6  # robot 0: one of four samples above 0.95 eps (one input is enough)
    u[2, 0, 1] = -9.4  # below 0.95 eps in magnitude: not counted
    u[:, 1, 1] = -9.99  # robot 1: every sample
    assert M.saturation_fraction(u, eps).tolist() == [0.25, 1.0]
    assert M.saturation_fraction(u, eps, level=0.9).tolist() == [0.5, 1.0]


def test_tail_metrics_take_the_last_fraction():
    err = torch.tensor([[10.0], [10.0], [3.0], [4.0]], dtype=torch.float64)
    assert float(M.tail_rms(err, 0.5)) == pytest.approx(math.sqrt((9 + 16) / 2))
    assert float(M.tail_max(err, 0.5)) == 4.0
    assert float(M.tail_max(err, 1.0)) == 10.0


def test_step_cost_accumulates_the_discounted_left_rule():
    # r = 2 held, chi = 0.5: sum_n dt e^{-chi t_n} r -> (2/chi)(1 - e^{-chi T}) as dt -> 0;
    # at dt the left rule is the geometric sum dt r (1 - q^N) / (1 - q), q = e^{-chi dt}
    acc = torch.zeros(1, dtype=torch.float64)
    dt, N, chi = 0.01, 200, 0.5
    for n in range(N):
        M.add_step_cost(acc, torch.tensor([2.0], dtype=torch.float64), n * dt, chi, dt)
    q = math.exp(-chi * dt)
    assert float(acc) == pytest.approx(dt * 2.0 * (1 - q**N) / (1 - q), rel=1e-13)


def test_gap_and_drift():
    a = torch.tensor([[3.0, 4.0]], dtype=torch.float64)
    b = torch.tensor([[0.0, 4.0]], dtype=torch.float64)
    assert float(M.relative_gap(a, b)) == pytest.approx(3.0 / 4.0)
    w = torch.zeros(10, 1, 2, dtype=torch.float64)
    w[:, 0, 0] = 1.0
    w[9:, 0, 1] = 1.0  # moves after sample 8 (the last fifth starts there), ends at |w| = sqrt 2
    assert float(M.drift(w)) == pytest.approx(1 / math.sqrt(2))
