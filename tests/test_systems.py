import math

import numpy as np
import pytest
import torch

from ftadp_torch.sim import simulate
from ftadp_torch.systems import (
    ConstantReference,
    FunctionReference,
    LinearSystem,
    SinusoidReference,
    VamvoudakisLewis2010,
    WheeledMobileRobot,
)

FRICTIONLESS = dict(
    com_offset=0.0,
    slope=0.0,
    drawbar_resistance=0.0,
    yaw_resistance=0.0,
    rolling_coeff=(0.0, 0.0),
    slip_coeff=(0.0, 0.0),
    ripple_amplitude=(0.0, 0.0),
    D=0.0,
    delay=0.0,
)


@pytest.mark.parametrize("v,omega", [(1.0, 0.0), (0.8, 0.5), (1.5, -0.3)])
def test_kinematics_line_and_circle(v, omega):
    robot = WheeledMobileRobot(**FRICTIONLESS)
    traj = simulate(robot, 4.0, 0.01, history=torch.tensor([[v, omega]]))
    t = traj.t
    phi = omega * t
    if omega == 0.0:
        X, Y = v * t, torch.zeros_like(t)
    else:
        X, Y = v / omega * torch.sin(phi), v / omega * (1 - torch.cos(phi))
    assert torch.allclose(traj["v"][:, 0], torch.full_like(t, v), rtol=0, atol=1e-14)
    assert torch.allclose(traj["phi"][:, 0], phi, rtol=0, atol=1e-12)
    assert torch.allclose(traj["X"][:, 0], X, rtol=0, atol=1e-9)
    assert torch.allclose(traj["Y"][:, 0], Y, rtol=0, atol=1e-9)
    r, d = 0.1, 0.25
    assert torch.allclose(traj["vartheta1"][:, 0], (v - d * omega) * t / r, rtol=0, atol=1e-11)
    assert torch.allclose(traj["vartheta2"][:, 0], (v + d * omega) * t / r, rtol=0, atol=1e-11)


def spec_rhs(p: dict, x: np.ndarray, xdel: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """SPEC section 1 written out: M v' + V v + G = B (tau - T_De) - F_R, plus h = D tanh."""
    m, I, r = p["mass"], p["inertia"], p["wheel_radius"]
    d1, d2, dw = p["d1"], p["d2"], p["com_offset"]
    bw, bwr = p["slip_angle"], p["slip_angle_rate"]
    v, om, X, Y, phi, th1, th2 = x
    M = np.array([[m * math.cos(bw), 0], [0, I]])
    V = np.array([[-m * bwr * math.sin(bw), m * dw * om], [0, 0]])
    G = np.array([m * p["gravity"] * math.sin(p["slope"]) * math.cos(p["slope_direction"]), 0])
    B = np.array([[1, 1], [-d1, d2]]) / r
    F_R = np.array([p["f_DP"], p["tau_R"]])
    FN = m * p["gravity"] * math.cos(p["slope"]) / 2
    T_De = np.array(
        [
            (
                p["RC0"][i]
                + p["k"][i] * p["s"][i]
                + p["A"][i] * math.cos(p["n_L"] * (th1, th2)[i] - p["xi"][i])
            )
            * FN
            for i in range(2)
        ]
    )
    acc = np.linalg.solve(M, B @ (tau - T_De) - F_R - G - V @ np.array([v, om]))
    acc = acc + p["D"] @ np.tanh(xdel)
    return np.array(
        [*acc, v * math.cos(phi), v * math.sin(phi), om, (v - d1 * om) / r, (v + d2 * om) / r]
    )


def test_dynamics_match_spec_equations():
    p = dict(
        mass=23.0,
        inertia=1.7,
        wheel_radius=0.12,
        d1=0.21,
        d2=0.27,
        com_offset=0.07,
        slip_angle=0.1,
        slip_angle_rate=0.3,
        gravity=9.81,
        slope=0.08,
        slope_direction=0.4,
        f_DP=3.0,
        tau_R=0.7,
        RC0=(0.004, 0.006),
        k=(0.02, 0.03),
        s=(0.05, 0.01),
        A=(0.002, 0.001),
        n_L=5.0,
        xi=(0.1, -0.2),
        D=np.array([[-0.3, 0.1], [0.05, -0.2]]),
    )
    robot = WheeledMobileRobot(
        mass=p["mass"],
        inertia=p["inertia"],
        wheel_radius=p["wheel_radius"],
        half_track_left=p["d1"],
        half_track_right=p["d2"],
        com_offset=p["com_offset"],
        slip_angle=p["slip_angle"],
        slip_angle_rate=p["slip_angle_rate"],
        slope=p["slope"],
        slope_direction=p["slope_direction"],
        drawbar_resistance=p["f_DP"],
        yaw_resistance=p["tau_R"],
        rolling_coeff=p["RC0"],
        slip_coeff=p["k"],
        slip=p["s"],
        ripple_amplitude=p["A"],
        ripple_lugs=p["n_L"],
        ripple_phase=p["xi"],
        D=p["D"].tolist(),
        delay=0.3,
    )
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = rng.normal(size=7)
        xdel = rng.normal(size=2)
        tau = rng.normal(size=2) * 3
        got = robot.f(
            0.0, torch.tensor(x)[None], torch.tensor(xdel)[None], torch.tensor(tau)[None]
        )[0].numpy()
        np.testing.assert_allclose(got, spec_rhs(p, x, xdel, tau), rtol=1e-12, atol=1e-12)
    g = robot.input_matrix(0.0, torch.zeros(3, 2))
    M = np.diag([p["mass"] * math.cos(p["slip_angle"]), p["inertia"]])
    B = np.array([[1, 1], [-p["d1"], p["d2"]]]) / p["wheel_radius"]
    np.testing.assert_allclose(g[2].numpy(), np.linalg.solve(M, B), rtol=1e-13)


def test_robot_validates_parameters():
    with pytest.raises(ValueError, match="mass must be > 0"):
        WheeledMobileRobot(mass=-1)
    with pytest.raises(ValueError, match="delay must be"):
        WheeledMobileRobot(delay=-0.1)
    with pytest.raises(ValueError, match="one value per wheel"):
        WheeledMobileRobot(slip=(0.1, 0.2, 0.3))


def test_linear_shapes_checked():
    with pytest.raises(ValueError, match="B must be 2xm"):
        LinearSystem([[0, 1], [0, 0]], [[1, 0, 0]])


def test_vamvoudakis_lewis_optimal_policy_satisfies_hjb():
    """Vamvoudakis and Lewis (2010), written here from the paper, not read from the plant:
    ``x1' = -x1 + x2``, ``x2' = -x1/2 - x2 (1 - g^2)/2 + g u`` with ``g = cos(2 x1) + 2``;
    ``V* = x1^2/2 + x2^2`` and ``u* = -g x2`` zero the HJB residual
    ``x'x + u*^2 + dV*/dx (f + g u*)``.  The plant's drift and input matrix must be these."""
    plant = VamvoudakisLewis2010()
    x = torch.randn(50, 2, dtype=torch.float64) * 2
    x1, x2 = x[:, 0], x[:, 1]
    g = torch.cos(2 * x1) + 2
    f = torch.stack((-x1 + x2, -0.5 * x1 - 0.5 * x2 * (1 - g * g)), dim=-1)
    G = torch.stack((torch.zeros_like(g), g), dim=-1)  # [B, 2]: the input's column
    assert torch.allclose(plant.input_matrix(0.0, x)[:, :, 0], G, rtol=1e-15, atol=0)
    u = torch.randn(50, 1, dtype=torch.float64)
    assert torch.allclose(plant.f(0.0, x, x, u), f + G * u, rtol=1e-14, atol=1e-14)
    u_star = -(g * x2).unsqueeze(-1)
    dx = f + G * u_star
    dV = torch.stack((x1, 2 * x2), dim=-1)
    hjb = (x * x).sum(-1) + u_star[:, 0] ** 2 + (dV * dx).sum(-1)
    # each term is at most ~(4 |x|^2) ~ 1e2 here: rounding leaves a few 1e-14
    assert hjb.abs().max() < 1e-12


def test_references():
    ref = SinusoidReference()
    for t in (0.0, 3.0, 40.0):
        xd = ref(t)[0]
        assert xd[0].item() == pytest.approx(1.2 + 0.5 * math.sin(0.05 * t))
        assert xd[1].item() == pytest.approx(0.5 * math.cos(0.05 * t))
        eps = 1e-6
        fd = (ref(t + eps) - ref(t - eps)) / (2 * eps)
        # central difference: truncation h^2 |x'''| / 6 ~ 2e-17, rounding 1e-16 / h ~ 1e-10
        assert torch.allclose(ref.rate(t), fd, rtol=0, atol=1e-9)
    assert torch.equal(ConstantReference([1.0, 2.0])(5.0), torch.tensor([[1.0, 2.0]]))
    f = FunctionReference(lambda t: [t, t * t], dim=2)
    assert torch.allclose(f.rate(2.0), torch.tensor([[1.0, 4.0]]), atol=1e-6)


@pytest.mark.parametrize("disturbed", [False, True])
def test_wmr_f_in_both_layouts_and_both_forms(monkeypatch, disturbed):
    """(104) four ways: the matrix form on ``[B, 7]`` and on robots-innermost ``[7, B]``
    (``dim=0``), and the per-state form the compiler sees (``torch.compile`` is faked by
    ``is_compiling``), in both layouts.  They are the same sums in another order: with
    terms up to ~50 m/s^2 they agree to a few ulp of 50, 1e-13."""
    from ftadp_torch.systems import SinusoidDisturbance

    gen = torch.Generator().manual_seed(3)
    plant = WheeledMobileRobot(disturbance=SinusoidDisturbance() if disturbed else None)
    x = torch.randn(5, 7, generator=gen, dtype=torch.float64)
    xd = torch.randn(5, 2, generator=gen, dtype=torch.float64)
    u = torch.randn(5, 2, generator=gen, dtype=torch.float64) * 10
    t = torch.tensor(0.37, dtype=torch.float64)
    ref = plant.f(t, x, xd, u)
    rows = plant.f(t, x.T.contiguous(), xd.T.contiguous(), u.T.contiguous(), dim=0)
    torch.testing.assert_close(rows.T, ref, rtol=0, atol=1e-13)
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    torch.testing.assert_close(plant.f(t, x, xd, u), ref, rtol=0, atol=1e-13)
    rows_c = plant.f(t, x.T.contiguous(), xd.T.contiguous(), u.T.contiguous(), dim=0)
    torch.testing.assert_close(rows_c.T, ref, rtol=0, atol=1e-13)
    # the row form itself (what the compiled fused step integrates), eagerly
    rates = plant.f_rows(t, x.unbind(1), xd.unbind(1), u.unbind(1))
    assert len(rates) == 7 and all(q.shape == (5,) for q in rates)
    torch.testing.assert_close(torch.stack(rates, dim=1), ref, rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="dim"):
        plant.f(t, x, xd, u, dim=1)


def test_small_matmul_both_layouts_and_forms(monkeypatch):
    from ftadp_torch.systems.base import small_matmul

    gen = torch.Generator().manual_seed(4)
    a = torch.randn(6, 3, generator=gen, dtype=torch.float64)
    b = torch.randn(3, 2, generator=gen, dtype=torch.float64)
    ref = a @ b
    for compiling in (False, True):
        monkeypatch.setattr(torch.compiler, "is_compiling", lambda c=compiling: c)
        torch.testing.assert_close(small_matmul(a, b), ref, rtol=0, atol=1e-14)
        torch.testing.assert_close(small_matmul(a.T, b, dim=0).T, ref, rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match="dim"):
        small_matmul(a, b, dim=1)


def test_the_robot_constants_do_not_depend_on_the_default_dtype():
    """The slope's gravity and normal load in double precision whatever the default dtype
    (a 0-d tensor for ``sin(slope)`` took the default, float32 in a plain process: a
    2e-12 difference in the state after one step, 2.5e-10 of a 0.3 s run's cost)."""
    old = torch.get_default_dtype()
    built = {}
    try:
        for dt in (torch.float32, torch.float64):
            torch.set_default_dtype(dt)
            built[dt] = dict(WheeledMobileRobot(slope=0.1, slope_direction=0.3).named_buffers())
    finally:
        torch.set_default_dtype(old)
    a, b = built[torch.float32], built[torch.float64]
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key


@pytest.mark.parametrize("delayed", [False, True])
def test_linear_f_is_its_equation_in_both_forms_and_follows_its_matrices(monkeypatch, delayed):
    """``A x + A_d x_del + B u`` written here row by row, against the plant's eager matrix
    form and its per-row form under :func:`torch.compile` (faked by ``is_compiling``); the
    same sums of three to five terms of size ~3 in another order: to 1e-14.  The forms
    of the matrices that ``f`` reads follow a move to float32 (to float32's rounding of
    the same sums, 1e-5 here) and a loaded state (new matrices in place), in both forms;
    and a plant made in inference mode (its buffers inference tensors) evaluates too."""
    gen = torch.Generator().manual_seed(5)
    A, B = [[0.0, 1.0], [-2.0, -0.3]], [[0.5, 0.0], [1.0, -1.0]]
    Ad = [[0.2, 0.0], [0.4, -0.1]] if delayed else None
    plant = LinearSystem(A, B, delay=0.1 if delayed else 0.0, A_delay=Ad)
    x, xd, u = (torch.randn(6, 2, generator=gen, dtype=torch.float64) for _ in range(3))

    def by_hand(A, B, Ad):
        rows = []
        for i in range(2):
            acc = sum(A[i][j] * x[:, j] + B[i][j] * u[:, j] for j in range(2))
            if Ad is not None:
                acc = acc + sum(Ad[i][j] * xd[:, j] for j in range(2))
            rows.append(acc)
        return torch.stack(rows, -1)

    want = by_hand(A, B, Ad)
    torch.testing.assert_close(plant.f(0.0, x, xd, u), want, rtol=0, atol=1e-14)
    with monkeypatch.context() as m:
        m.setattr(torch.compiler, "is_compiling", lambda: True)
        torch.testing.assert_close(plant.f(0.0, x, xd, u), want, rtol=0, atol=1e-14)
    plant32 = LinearSystem(A, B, delay=plant.delay, A_delay=Ad)
    plant32.f(0.0, x, xd, u)  # evaluated in float64 first, then moved
    got32 = plant32.to(torch.float32).f(0.0, x.float(), xd.float(), u.float())
    assert got32.dtype == torch.float32
    torch.testing.assert_close(got32.double(), want, rtol=0, atol=1e-5)
    A2 = [[1.0, 0.0], [0.5, 2.0]]
    state = plant.state_dict()
    state["A"] = torch.tensor(A2, dtype=torch.float64)
    plant.load_state_dict(state)
    want2 = by_hand(A2, B, Ad)
    torch.testing.assert_close(plant.f(0.0, x, xd, u), want2, rtol=0, atol=1e-14)
    with monkeypatch.context() as m:
        m.setattr(torch.compiler, "is_compiling", lambda: True)
        torch.testing.assert_close(plant.f(0.0, x, xd, u), want2, rtol=0, atol=1e-14)
    with torch.inference_mode():
        made = LinearSystem(A, B, delay=plant.delay, A_delay=Ad)
        torch.testing.assert_close(made.f(0.0, x, xd, u), want, rtol=0, atol=1e-14)


def test_a_loaded_robot_state_folds_its_constants_again():
    """The robot's ``f`` reads constants folded from its buffers: a state loaded from
    another robot (another delayed coupling ``D``, ripple phases and rolling resistance,
    all buffers) gives that robot's ``f`` exactly (the same folded sums)."""
    gen = torch.Generator().manual_seed(6)
    a = WheeledMobileRobot()
    b = WheeledMobileRobot(
        D=[[-0.5, 0.2], [0.1, -0.4]], ripple_phase=(0.3, -0.7), rolling_coeff=(0.01, 0.02)
    )
    x = torch.randn(4, 7, generator=gen, dtype=torch.float64)
    xd = torch.randn(4, 2, generator=gen, dtype=torch.float64)
    u = torch.randn(4, 2, generator=gen, dtype=torch.float64)
    assert not torch.equal(a.f(0.0, x, xd, u), b.f(0.0, x, xd, u))
    a.load_state_dict(b.state_dict())
    assert torch.equal(a.f(0.0, x, xd, u), b.f(0.0, x, xd, u))
    rows = a.f_rows(0.0, x.unbind(1), xd.unbind(1), u.unbind(1))
    assert torch.equal(
        torch.stack(rows, 1), torch.stack(b.f_rows(0.0, x.unbind(1), xd.unbind(1), u.unbind(1)), 1)
    )


def test_every_plant_folds_its_derived_forms_after_a_move_and_a_load():
    """The rule of :class:`DelaySystem`: a plant's ``_fold`` runs again after a cast and
    after ``load_state_dict``, so a form derived from a buffer (here its numbers as a
    Python list, what a plant's row form reads) is always the buffer's.  A plant of its
    own, defining nothing but ``_fold``, gets the rule from the base class."""
    from ftadp_torch.systems.base import DelaySystem

    class Scaled(DelaySystem):
        def __init__(self, k):
            super().__init__(state_dim=1, input_dim=1)
            self.register_buffer("k", torch.tensor([k], dtype=torch.float64))
            self._fold()

        def _fold(self):
            self.k_number = self.k.item()
            self.k_dtype = self.k.dtype

    a, b = Scaled(2.0), Scaled(-3.5)
    assert (a.k_number, a.k_dtype) == (2.0, torch.float64)
    a.load_state_dict(b.state_dict())
    assert a.k_number == -3.5
    a.float()
    assert a.k_dtype == torch.float32 and a.k_number == -3.5
    a.load_state_dict({"k": torch.tensor([0.25])})
    assert a.k_number == 0.25
