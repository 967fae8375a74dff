import math

import numpy as np
import pytest
import torch
from exact import method_of_steps_neg_unit_delay, x_neg_unit_delay

import ftadp_torch as ft
from ftadp_torch.sim import HistoryBuffer, simulate
from ftadp_torch.systems import LinearSystem, WheeledMobileRobot

PIECES = method_of_steps_neg_unit_delay(8)


def test_method_of_steps_reference_matches_spec():
    # SPEC section 8: x = 1 - t on [0, 1], x = 1 - t + (t - 1)^2 / 2 on [1, 2]
    for t in (0.3, 0.9):
        assert x_neg_unit_delay(t, PIECES) == pytest.approx(1 - t, abs=1e-15)
    for t in (1.2, 1.8):
        assert x_neg_unit_delay(t, PIECES) == pytest.approx(1 - t + (t - 1) ** 2 / 2, abs=1e-15)


def neg_delay_error(dt: float, method: str, t_final: float = 8.0) -> float:
    system = LinearSystem([[0.0]], [[0.0]], delay=1.0, A_delay=[[-1.0]])
    traj = simulate(system, t_final, dt, method=method, history=lambda s: torch.ones(1, 1))
    return abs(traj.x[-1, 0, 0].item() - float(x_neg_unit_delay(t_final, PIECES)))


def test_rk4_on_unit_delay_equation_is_accurate():
    assert neg_delay_error(0.01, "rk4") < 1e-9


def observed_order(errors: list[float], dts: list[float]) -> float:
    slope, _ = np.polyfit(np.log(dts), np.log(errors), 1)
    return float(slope)


@pytest.mark.parametrize("method,order", [("rk4", 4), ("euler", 1)])
def test_global_order_on_unit_delay_equation(method, order):
    dts = [0.1, 0.05, 0.025, 0.0125]
    errors = [neg_delay_error(dt, method) for dt in dts]
    p = observed_order(errors, dts)
    assert abs(p - order) < 0.15, (errors, p)


def sine_forced_error(dt: float, tau: float, method: str = "rk4", t_final: float = 6.0) -> float:
    """x' = -x(t - tau) + cos t + sin(t - tau), history sin: the exact solution is sin t."""
    system = LinearSystem([[0.0]], [[1.0]], delay=tau, A_delay=[[-1.0]])
    traj = simulate(
        system,
        t_final,
        dt,
        method=method,
        history=lambda s: torch.full((1, 1), math.sin(s)),
        input=lambda t: torch.full((1, 1), math.cos(t) + math.sin(t - tau)),
    )
    exact = torch.sin(traj.t)
    return (traj.x[:, 0, 0] - exact).abs().max().item()


@pytest.mark.parametrize("tau", [0.37, 0.0137, 0.004])
def test_delay_off_grid_keeps_fourth_order(tau):
    # tau = 0.37 is no multiple of any dt below; 0.0137 and 0.004 are shorter than some steps
    dts = [0.04, 0.02, 0.01, 0.005]
    errors = [sine_forced_error(dt, tau) for dt in dts]
    p = observed_order(errors, dts)
    assert p > 3.8, (errors, p)


def test_delay_off_grid_exponential_solution():
    # x' = -x(t - tau) has the smooth solution e^{lam t}, lam = W(-tau)/tau (Lambert W).
    # The steps keep tau/dt = m + 0.37, so the Hermite error constant (a function of the
    # fraction 0.37) is the same at every dt and the fitted slope is the order itself.
    from scipy.special import lambertw

    tau = 0.3
    lam = float(np.real(lambertw(-tau) / tau))
    system = LinearSystem([[0.0]], [[0.0]], delay=tau, A_delay=[[-1.0]])
    errs, dts = [], []
    for m in (3, 7, 15, 31):
        dt = tau / (m + 0.37)
        traj = simulate(
            system,
            dt * round(4.0 / dt),
            dt,
            history=lambda s: torch.full((1, 1), math.exp(lam * s)),
        )
        errs.append((traj.x[:, 0, 0] - torch.exp(lam * traj.t)).abs().max().item())
        dts.append(dt)
    assert abs(observed_order(errs, dts) - 4) < 0.1, errs
    assert errs[-1] < 1e-10


def test_zero_delay_equals_undelayed_ode():
    A = torch.tensor([[0.0, 1.0], [-2.0, -0.3]])
    Ad = torch.tensor([[0.1, 0.0], [0.4, -0.5]])
    x0 = torch.tensor([[1.0, -0.5]])
    delayed = simulate(
        LinearSystem(A, [[0.0], [1.0]], delay=0.0, A_delay=Ad), 3.0, 0.01, history=x0
    )
    plain = simulate(LinearSystem(A + Ad, [[0.0], [1.0]]), 3.0, 0.01, history=x0)
    assert torch.allclose(delayed.x, plain.x, rtol=0, atol=1e-14)
    exact = torch.linalg.matrix_exp((A + Ad) * 3.0) @ x0[0]
    # RK4 global error ~ C dt^4 with C ~ |A|^5 t / 120: well below 1e-8 here
    assert torch.allclose(plain.x[-1, 0], exact, rtol=0, atol=1e-8)


def test_batch_equals_single_runs():
    torch.manual_seed(1)
    system = WheeledMobileRobot(delay=0.05)
    x0 = torch.rand(64, 2) * 2
    u = torch.randn(64, 2)
    batched = simulate(system, 0.5, 0.01, history=x0, input=lambda t: u * math.cos(t))
    for i in (0, 17, 63):
        single = simulate(
            system,
            0.5,
            0.01,
            history=x0[i : i + 1],
            input=lambda t, i=i: u[i : i + 1] * math.cos(t),
        )
        assert torch.allclose(batched.x[:, i], single.x[:, 0], rtol=1e-13, atol=1e-13)
    assert batched.x.shape == (51, 64, 7) and batched.t.shape == (51,)


class TestHistoryBuffer:
    def test_hermite_is_exact_for_cubics(self):
        dt = 0.1
        poly = lambda t: 1 + 2 * t - t**2 + 0.5 * t**3  # noqa: E731
        dpoly = lambda t: 2 - 2 * t + 1.5 * t**2  # noqa: E731
        buf = HistoryBuffer(3, 1, dt, 8)
        for k in range(6):
            t = k * dt
            buf.push(torch.full((3, 1), poly(t)), torch.full((3, 1), dpoly(t)))
        for s in (0.05, 0.123, 0.377, 0.5, 0.53, 0.58):  # the last two extrapolate
            assert buf(s)[0, 0].item() == pytest.approx(poly(s), abs=1e-13)

    def test_history_before_start_and_capacity(self):
        buf = HistoryBuffer(
            2, 1, 0.1, 4, history=lambda s: torch.full((2, 1), 10 + s), derivatives=False
        )
        assert buf(-0.25)[0, 0].item() == pytest.approx(9.75)
        for k in range(10):
            buf.push(torch.full((2, 1), float(k)))
        assert buf.values.shape == (4, 2, 1)  # memory does not grow with the run
        assert buf(0.85)[1, 0].item() == pytest.approx(8.5)  # linear without derivatives
        with pytest.raises(IndexError, match="older than the buffer"):
            buf(0.2)

    def test_capacity_for_delay(self):
        dt, tau = 0.01, 0.537
        cap = HistoryBuffer.capacity_for(tau, dt)
        buf = HistoryBuffer(1, 1, dt, cap, history=torch.zeros(1))
        for k in range(200):
            buf.push(torch.full((1, 1), k * dt), torch.ones(1, 1))
            t = k * dt
            for c in (0.0, 0.5, 1.0):
                assert buf(t + c * dt - tau).item() == pytest.approx(
                    max(t + c * dt - tau, 0), abs=1e-12
                )


def test_public_api_names():
    assert ft.sim.simulate is simulate
    assert issubclass(ft.systems.WheeledMobileRobot, ft.systems.DelaySystem)
    with pytest.raises(KeyError, match="valid: euler, rk4"):
        ft.sim.get_integrator("rk5")
