"""Model-based Bellman-error extrapolation (``controller.extrapolation``): the critic
evaluates its policy on the nominal model at points about the state, without
excitation and without a window, against closed forms on the LQR check's plant."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.linalg import solve_continuous_are, solve_continuous_lyapunov

from ftadp_torch.config import ConfigError

#: the LQR check's plant (conf/system/linear.yaml) and weights (Q1 = I, R = 1)
A = np.array([[0.0, 1.0], [-1.0, -2.0]])
B = np.array([[0.0], [1.0]])
#: eps large enough that the penalty (9) and the policy -eps tanh(.) are u'Ru and the
#: linear feedback to (u / eps)^2 ~ 1e-8 (|u| <= 1 here): the value of a linear policy
#: is then x'Px with P from a Lyapunov equation, which the quadratic basis holds exactly
EPS = "controller.eps=1.0e4"
#: extrapolation alone: no probing, no replay, points about the state on the model
ALONE = ("controller.probing.amplitude=0", "controller.replay.size=0",
         "controller.extrapolation.points=16", "controller.extrapolation.spread=0.5",
         "controller.extrapolation.gain=10.0", EPS)  # fmt: skip


def _weights(P: np.ndarray) -> list[float]:
    """``x'Px`` on the quadratic basis of two states: ``[P11, 2 P12, P22]``."""
    return [P[0, 0], 2 * P[0, 1], P[1, 1]]


def test_extrapolation_alone_evaluates_the_policy_it_is_given(tmp_path):
    """The actor held at its initial policy (the LQR of 10 Q1, ``K = R^-1 B'P_10``):
    with the points' rates the model's, the extrapolated equations hold (to the
    saturation's (u / eps)^2 ~ 1e-8) for the Lyapunov solution ``(A - BK)'P + P(A - BK)
    + Q1 + K'RK = 0`` (chi = 0, kappa = 1), and the critic relaxes to their least-squares
    solution at the gain (10/s) in every direction the points excite: after 3 s,
    ``e^-30`` of its initial distance.  Measured 3.3e-8; 1e-6 leaves the saturation's
    share a factor of 30."""
    from test_learning import _lqr_run

    m = _lqr_run(tmp_path, "pe", *ALONE, "controller.learn_actor=false", "trainer.t_final=3")
    P10 = solve_continuous_are(A, B, 10 * np.eye(2), np.eye(1))
    K = B.T @ P10
    Acl = A - B @ K
    P = solve_continuous_lyapunov(Acl.T, -(np.eye(2) + K.T @ K))
    w = np.array(m["critic_weights"][0])
    want = np.array(_weights(P))
    assert np.linalg.norm(w - want) / np.linalg.norm(want) < 1e-6, (w, want)


def test_extrapolation_alone_learns_the_riccati_value(tmp_path):
    """Critic and actor together, the actor leaking to the critic (the LQR check's
    laws), with neither probing noise nor replay: policy evaluation by the extrapolated
    equations and improvement by (68) settle on the Riccati solution kappa P (kappa = 1).
    The equations are exact but for the saturation's (u / eps)^2 ~ 1e-8, and the flow
    converges exponentially (measured after 10 s: the critic 4.6e-11, the actor 1.9e-8
    from the LQR of 10 Q1, about 0.6 away); 1e-6 is the saturation's share with a factor
    of 100 for the flow.  The same run without the extrapolation learns nothing of the
    kind from x0 = [1, -1] (an eigenvector of the initial closed loop: its windows span
    one direction; measured 8.6, i.e. 864 %)."""
    from test_learning import _lqr_run

    m = _lqr_run(tmp_path, "pi", *ALONE, "trainer.t_final=10")
    assert m["status"] == "ok", m["status"]
    assert m["optimum"]["critic_rel_error"][0] < 1e-6, m["optimum"]
    assert m["optimum"]["actor_rel_error"][0] < 1e-6, m["optimum"]
    assert m["extrapolation_rank"][0] == 3, m.get("extrapolation_rank")
    off = _lqr_run(tmp_path, "off", *ALONE[:2], EPS, "trainer.t_final=10")
    assert off["optimum"]["critic_rel_error"][0] > 0.02, off["optimum"]


def test_extrapolation_and_replay_act_together(tmp_path):
    """With the replay on as well (the LQR check's stack, the actor not waiting for it),
    the critic's law takes both terms: its fixed point is a matrix-weighted mean of the
    two terms' solutions, between the replay's alone (8.4e-4 from kappa * CARE here: its
    windows' equations hold to O(dt^2)) and the extrapolation's alone (4.6e-11).
    Measured 8.3e-6: below a tenth of the replay's, and not the extrapolation's alone
    (1e-9: the replay's term is in the sum)."""
    from test_learning import _lqr_run

    both = ("controller.probing.amplitude=0", "controller.replay.actor_waits=false", *ALONE[2:])
    m = _lqr_run(tmp_path, "both", *both, "trainer.t_final=10")
    assert m["replay_rank"][0] >= 1 and m["extrapolation_rank"][0] == 3, m
    assert 1e-9 < m["optimum"]["critic_rel_error"][0] < 1e-4, m["optimum"]


def test_extrapolation_refuses_bad_values_by_key(tmp_path):
    """A bad value stops the run before it starts with a one-line error naming the key."""
    from test_learning import _lqr_run

    bad = (("points", -1), ("gain", 1.0e6), ("spread", 0.0), ("spread", "inf"), ("spread", "abc"),
           ("rcond", 2.0), ("times", 0), ("horizon", -0.1), ("floor", 0.0),
           ("floor", -1.0), ("floor", "inf"))  # fmt: skip
    for key, value in bad:
        with pytest.raises(ConfigError) as e:
            _lqr_run(tmp_path, "bad", f"controller.extrapolation.{key}={value}",
                     "controller.extrapolation.points=4" if key != "points" else EPS)  # fmt: skip
        msg = str(e.value)
        assert f"controller.extrapolation.{key}" in msg and "\n" not in msg, msg


def test_sampled_mode_refuses_the_extrapolation(tmp_path):
    from test_learning import _lqr_run

    with pytest.raises(ConfigError, match="controller.extrapolation.points"):
        _lqr_run(tmp_path, "s", "controller.mode=sampled", "controller.extrapolation.points=4")


def test_the_delayed_blocks_rate_is_the_history_s_central_difference():
    """On the robot (t1hat = 0.5 s), the delayed block's rate at ``t`` is that of
    psi at ``t - t1hat``: zero before the delay has passed, the central difference of
    the recorded psi after (exact for a psi linear in time, as here: x grows at a
    constant rate and the constant reference)."""
    from helpers import wmr_controller

    from ftadp_torch.systems import ConstantReference

    _, ctrl = wmr_controller(extrapolation_points=4, dt=0.01)
    ctrl.reference = ConstantReference([1.0, 0.5])
    ctrl.reset(1)
    rate = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
    for k in range(80):
        t = 0.01 * k
        ctrl.gamma(t, rate * t)
        if k == 30:
            assert torch.equal(ctrl.delayed_rate(t), torch.zeros(1, 4, dtype=torch.float64))
    got = ctrl.delayed_rate(0.79)
    want = torch.tensor([[0.3, -0.2, 0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-12)


def test_the_blocks_ahead_are_those_gamma_will_have():
    """``rest_at(t + s)`` at time ``t`` (s <= t1hat - dt ahead) is Gamma's reference and
    delayed block as the controller forms them at ``t + s`` (the same records), and their
    rates are the reference's own and the psi history's central difference, exact for a
    measured state quadratic in time (here ``y = a t + c t^2``)."""
    from helpers import wmr_controller

    _, ctrl = wmr_controller(extrapolation_points=4, dt=0.01)
    ctrl.reset(1)
    a = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
    c = torch.tensor([[0.05, 0.4]], dtype=torch.float64)
    y = lambda t: a * t + c * t * t  # noqa: E731
    t0, s, tau = 0.7, 0.2, ctrl.delay_estimate
    for k in range(71):
        ctrl.gamma(0.01 * k, y(0.01 * k))
    ahead, rate = ctrl.rest_at(t0 + s, torch.zeros(1, 8, dtype=torch.float64))
    for k in range(71, 91):
        G, _ = ctrl.gamma(0.01 * k, y(0.01 * k))
    torch.testing.assert_close(ahead, G[:, 2:], rtol=0, atol=1e-12)
    tj = t0 + s - tau
    xd_rate = ctrl.reference.rate(t0 + s).reshape(1, 2)
    psi_rate = torch.cat((a + 2 * c * tj - ctrl.reference.rate(tj).reshape(1, 2),
                          ctrl.reference.rate(tj).reshape(1, 2)), -1)  # fmt: skip
    torch.testing.assert_close(rate[:, :2], xd_rate, rtol=0, atol=1e-12)
    # psi = [y - x_d, x_d]: the central difference is exact for y, O(dt^2) for the sinusoid
    # x_d (its third derivative 0.5 * 0.05^3: 1e-4 * 6e-5 / 6 ~ 1e-9)
    torch.testing.assert_close(rate[:, 2:], psi_rate, rtol=0, atol=1e-8)


def test_following_points_are_the_fixed_points_at_the_error_s_scale():
    """``extrapolation.follow``: the offsets scaled by ``max(|z|, floor)`` at each step,
    per robot.  Two robots, one with ``|z| = 0.5`` (above the floor) and one at
    ``|z| = 2e-4`` (below the floor 1e-3): each robot's equations are those of the fixed
    offsets with the spread times its own scale (0.5, and the floor), to rounding (the
    product ``xi * (s * c)`` against ``(xi * s) * c``: a few ulp of each point, carried
    through the model and the features, well inside 1e-9 relative); and they differ from
    the unscaled ones."""
    from helpers import wmr_controller

    from ftadp_torch.systems import SinusoidReference

    def equations(B_rows, spread, follow):
        _, ctrl = wmr_controller(batch=B_rows, extrapolation_points=6, dt=0.01,
                                 extrapolation_spread=spread, extrapolation_follow=follow,
                                 extrapolation_floor=1e-3)  # fmt: skip
        ctrl.reset(B_rows)
        for k in range(3):
            G, _ = ctrl.gamma(0.01 * k, y[:B_rows])
        return ctrl.extrapolation_equations(0.02, G, ctrl.actor.weight)

    xd = SinusoidReference()(0.02).reshape(1, 2)
    z = torch.tensor([[0.3, -0.4], [1.2e-4, 1.6e-4]], dtype=torch.float64)  # |z| 0.5, 2e-4
    y = xd + z
    omega, target = equations(2, 0.2, True)
    for b, scale in ((0, 0.5), (1, 1e-3)):
        om_b, tg_b = equations(2, 0.2 * scale, False)
        torch.testing.assert_close(omega[:, b], om_b[:, b], rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(target[:, b], tg_b[:, b], rtol=1e-9, atol=1e-12)
    om_fixed, _ = equations(2, 0.2, False)
    assert (omega[:, 0] - om_fixed[:, 0]).abs().max() > 1e-3 * om_fixed[:, 0].abs().max()


def _regressor_error(dt: float) -> float:
    """The extrapolated regressor at the measured point (``delta = 0``, ``s = 0``) against
    the central difference of ``phi_c`` along the closed loop, relative, at t = 0.8 s, on
    the delayed linear plant (t1hat = 0.3 s: the delayed block moves), b = 1, l1 = 0."""
    from ftadp_torch.bases import PolynomialBasis
    from ftadp_torch.controller import FTADPController
    from ftadp_torch.networks import Actor, Critic
    from ftadp_torch.sim import Simulator
    from ftadp_torch.systems import LinearSystem, SinusoidReference

    plant = LinearSystem(A.tolist(), B.tolist(), delay=0.3, A_delay=[[0.0, 0.0], [-0.5, 0.0]])
    basis = PolynomialBasis(8, 2)
    inputs = ("z", "xd", "z_delayed", "xd_delayed")
    critic = Critic(basis, 2, inputs=inputs, seed=0)
    actor = Actor(basis, 2, inputs=inputs, seed=1)
    with torch.no_grad():
        actor.weight.mul_(0.1)
    ctrl = FTADPController(plant, SinusoidReference(frequency=1.0), critic, actor, dt=dt,
                           eps=100.0, b=1.0, l1=0.0, learn_critic=False, learn_actor=False,
                           extrapolation_points=1)  # fmt: skip
    sim = Simulator(plant, dt, history=torch.zeros(1, 2, dtype=torch.float64), controller=ctrl)
    ctrl.ex_delta.zero_()
    k_star = round(0.8 / dt)
    phis, omega = [], None
    for k in range(k_star + 2):
        sim.step()
        G = ctrl.gamma_buf.lag(0)
        phis.append(critic.features(G)[0])
        if k == k_star:
            omega = ctrl.extrapolation_equations(k * dt, G, actor.weight)[0][0, 0]
    fd = (phis[k_star + 1] - phis[k_star - 1]) / (2 * dt) - ctrl.chi * phis[k_star]
    return float((omega - fd).norm() / fd.norm())


def test_the_regressor_at_the_state_is_the_trajectory_s_rate_to_first_order():
    """On the delayed linear plant, tracking a sinusoid with the paper's Gamma, the
    extrapolated regressor at the measured point is ``d phi_c / dt - chi phi_c`` along
    the closed loop: the model's rate of ``z``, the reference's rate and the recorded
    delayed block's.  The central difference it is compared with differs by the input's
    zero-order hold (the state's rate jumps by ``B (u_k - u_{k-1})`` at each grid point,
    and so does the delayed state's): first order in dt, so halving dt halves the error."""
    e1, e2 = _regressor_error(0.01), _regressor_error(0.005)
    assert e2 < 1e-3, (e1, e2)  # measured 1.8e-4 and 8.8e-5
    assert 1.7 < e1 / e2 < 2.3, (e1, e2)


def test_the_frozen_policy_checks_run_without_the_extrapolation():
    """The value check's rollouts and the class search run a frozen policy: their
    configs turn the extrapolation off with the learning (a term of the critic's law), so
    that they run on the fused loop, not on the generic step it forces."""
    from hydra import compose, initialize_config_dir
    from test_train import CONF

    from ftadp_torch.class_optimum import search_config
    from ftadp_torch.config import validate
    from ftadp_torch.value_check import frozen_config

    with initialize_config_dir(str(CONF), version_base="1.3"):
        over = ["logger=none", "controller.extrapolation.points=8"]
        cfg = validate(compose("config", overrides=over))
    assert cfg.controller.extrapolation.points == 8
    for c in (frozen_config(cfg, 4, 1.0, 0.1), search_config(cfg, 4)):
        assert c.controller.extrapolation.points == 0
        assert not c.controller.learn_critic and not c.controller.learn_actor
