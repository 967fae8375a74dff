"""The measures of learning and the yardstick: the realised cost, the actor-critic gap, the
drift, the Monte Carlo value check, experience replay, and the numerical optimum J*."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.linalg import solve_continuous_are

from ftadp_torch import metrics as M
from ftadp_torch.optim import critic_irl_rate, critic_replay_rate
from ftadp_torch.systems import ConstantReference, LinearSystem

casadi = pytest.importorskip("casadi", reason="the optimum needs the extra [opt] (CasADi)")


def test_step_cost_is_the_left_rule_of_the_discounted_integral():
    # constant r: sum_n dt e^{-chi n dt} r = r dt (1 - q^N) / (1 - q), q = e^{-chi dt}
    r, chi, dt, N = 3.0, 0.7, 0.01, 250
    acc = torch.zeros(2, dtype=torch.float64)
    for n in range(N):
        M.add_step_cost(acc, torch.full((2,), r, dtype=torch.float64), n * dt, chi, dt)
    q = math.exp(-chi * dt)
    exact = r * dt * (1 - q**N) / (1 - q)
    assert torch.allclose(acc, torch.full((2,), exact, dtype=torch.float64), rtol=1e-13)
    # the tensor form of the time (the fused loop's) gives the same numbers
    acc2 = torch.zeros(2, dtype=torch.float64)
    for n in range(N):
        t = torch.tensor(n * dt, dtype=torch.float64)
        M.add_step_cost(acc2, torch.full((2,), r, dtype=torch.float64), t, chi, dt)
    assert torch.allclose(acc, acc2, rtol=1e-14)


def test_gap_and_drift_on_hand_made_weights():
    w_c = torch.tensor([[3.0, 4.0]], dtype=torch.float64)  # norm 5
    w_a = torch.tensor([[3.0, 4.0 + 0.5]], dtype=torch.float64)
    assert float(M.relative_gap(w_a, w_c)) == pytest.approx(0.1, rel=1e-14)
    # weights [K=10, B=1, l=2]: still for the first 8 samples, then a step of 1 in w1
    w = torch.zeros(10, 1, 2, dtype=torch.float64)
    w[..., 0] = 2.0
    w[9, 0, 1] = 1.0
    # the last fifth starts at sample 8: |w_9 - w_8| / |w_9| = 1 / sqrt(5)
    assert float(M.drift(w, 0.2)) == pytest.approx(1 / math.sqrt(5), rel=1e-14)
    w[:] = w[0]
    assert float(M.drift(w, 0.2)) == 0.0


def test_replay_rate_is_the_law_summed_over_the_stack():
    g = torch.Generator().manual_seed(0)
    P, B, l = 5, 3, 4
    dphi = torch.randn(P, B, l, generator=g, dtype=torch.float64)
    target = torch.randn(P, B, generator=g, dtype=torch.float64)
    w = torch.randn(B, l, generator=g, dtype=torch.float64)
    dphi[3:] = 0.0  # empty slots
    target[3:] = 0.0
    terms = (critic_irl_rate(dphi[j], target[j] + (w * dphi[j]).sum(-1), 0.7) for j in range(3))
    want = sum(terms) / P
    got = critic_replay_rate(dphi, target, w, 0.7)
    assert torch.allclose(got, want, rtol=1e-14, atol=1e-15)


def test_replay_least_squares_is_the_least_squares_solution():
    from ftadp_torch.optim import critic_replay_ls_rate, replay_least_squares

    g = torch.Generator().manual_seed(1)
    P, l = 12, 4
    dphi = torch.randn(P, 2, l, generator=g, dtype=torch.float64)
    target = torch.randn(P, 2, generator=g, dtype=torch.float64)
    dphi[:, 1, 3] = 0.0  # robot 1's stack never excites the last feature
    A, c, rank = replay_least_squares(dphi, target, rcond=1e-12)
    assert rank.tolist() == [4, 3]
    # robot 0: the rate vanishes exactly at lstsq's solution of Phi w = -kappa I
    w0 = torch.linalg.lstsq(dphi[:, 0], -target[:, 0:1]).solution[:, 0]
    w = torch.stack((w0, torch.zeros(l, dtype=torch.float64)))
    w[1, :3] = torch.linalg.lstsq(dphi[:, 1, :3], -target[:, 1:2]).solution[:, 0]
    w[1, 3] = 7.0  # an unexcited direction: left where it is
    rate = critic_replay_ls_rate(A, c, w, 10.0)
    torch.testing.assert_close(rate, torch.zeros_like(rate), atol=1e-12, rtol=0)
    # away from it, the rate is -gain (w - w_LS) in the excited directions
    rate = critic_replay_ls_rate(A, c, w + 1.0, 10.0)
    torch.testing.assert_close(rate[0], torch.full((l,), -10.0, dtype=torch.float64))
    torch.testing.assert_close(rate[1], torch.tensor([-10.0, -10.0, -10.0, 0.0],
                                                     dtype=torch.float64))  # fmt: skip


@pytest.mark.parametrize("chi", [0.0, 0.5])
def test_optimum_of_a_linear_plant_is_the_riccati_value(chi):
    """A long horizon, a large eps (U(u) -> u'Ru): J* of the multiple-shooting problem is
    the discounted LQR value x0' P x0, P from the Riccati equation of A - chi/2 I."""
    from ftadp_torch.optimum import solve

    A = np.array([[0.0, 1.0], [-1.0, -2.0]])
    B = np.array([[0.0], [1.0]])
    Q, R = np.diag([2.0, 1.0]), np.array([[0.5]])
    plant = LinearSystem(A.tolist(), B.tolist())
    x0 = np.array([1.0, -1.0])
    sol = solve(
        plant, ConstantReference([0.0, 0.0]), x0=x0, horizon=20.0, eps=1000.0,
        Q1=Q, R=R, chi=chi, h=0.02,
    )  # fmt: skip
    P = solve_continuous_are(A - chi / 2 * np.eye(2), B, Q, R)
    # the horizon leaves e^{-2 * 20 * (decay rate ~0.9)} of the value, the piecewise-
    # constant input costs O(h^2) relative, the U(u) - u'Ru excess (u/eps)^2 / 6 < 1e-6:
    # 1e-4 is well above all three and far below any slip of chi, R or the weight order
    assert sol.success
    assert sol.cost == pytest.approx(float(x0 @ P @ x0), rel=1e-4)


def test_optimum_refuses_a_delay_off_its_grid():
    from ftadp_torch.optimum import solve

    plant = LinearSystem([[0.0, 1.0], [-1.0, -2.0]], [[0.0], [1.0]], delay=0.015)
    with pytest.raises(ValueError, match="whole number"):
        solve(plant, ConstantReference([0.0, 0.0]), x0=[1.0, 0.0], horizon=1.0, eps=10.0,
              Q1=np.eye(2), R=np.eye(1), h=0.01)  # fmt: skip


def test_the_optimum_from_a_later_state_and_past_is_the_tail_of_the_whole_one():
    """The principle of optimality on the discretised problem, which holds exactly: the
    robot with a 50 ms delay (five intervals, so the past enters through ``history``)
    and a reference that moves, solved over 0.6 s; then from its own node at 0.2 s, with
    ``t0`` and the five nodes before it.  The whole optimum's cost over the first 20
    intervals (the same stage function) plus the tail's ``J*`` is the whole ``J*``, and
    the tail's input is the whole one's, to the solver's tolerance (1e-9 on the KKT
    conditions; 1e-7 allows its scaling).  Without the history the past is ``x0`` held
    (1.6e-3 off), without ``t0`` the reference and the discount start again (2.2e-2)."""
    from ftadp_torch.optimum import solve, stage_function
    from ftadp_torch.systems import SinusoidReference, WheeledMobileRobot

    plant = WheeledMobileRobot(delay=0.05, D=[[-2.0, 0.0], [0.0, -2.0]])
    ref = SinusoidReference(offset=[1.2, 0.0], amplitude=[0.5, 0.5], frequency=0.05,
                            phase=[0.0, math.pi / 2])  # fmt: skip
    h, D, k1, n = 0.01, 5, 20, 2
    kw = dict(eps=10.0, Q1=np.diag([100.0, 100.0]), R=np.eye(2), chi=0.5, h=h)
    whole = solve(plant, ref, x0=[0.0, 0.0], horizon=0.6, **kw)
    assert whole.success
    F = stage_function(plant.to(torch.float64), Q1=kw["Q1"], R=kw["R"], eps=10.0, chi=0.5, h=h)
    x = whole.x

    def xd(s):
        return ref(float(s)).double().reshape(n).numpy()

    prefix = 0.0
    for k in range(k1):
        d0, d1 = x[max(k - D, 0), :n], x[max(k + 1 - D, 0), :n]
        out = F(x[k], whole.u[k], k * h, d0, (d0 + d1) / 2, d1,
                xd(k * h), xd(k * h + h / 2), xd(k * h + h), *[np.zeros(n)] * 3)  # fmt: skip
        prefix += float(out[1])
    tail = solve(plant, ref, x0=x[k1], horizon=0.6 - k1 * h, t0=k1 * h,
                 history=x[k1 - D : k1, :n], **kw)  # fmt: skip
    assert tail.success
    assert prefix + tail.cost == pytest.approx(whole.cost, rel=1e-7)
    np.testing.assert_allclose(tail.u, whole.u[k1:], atol=1e-5)
    np.testing.assert_allclose(tail.t, whole.t[k1:], rtol=1e-12)
    with pytest.raises(ValueError, match="history must be"):
        solve(plant, ref, x0=x[k1], horizon=0.1, t0=k1 * h, history=x[:2, :n], **kw)
    with pytest.raises(ValueError, match="x0 must have 2"):
        solve(plant, ref, x0=[0.0, 0.0, 0.0], horizon=0.1, **kw)


LQR_RUN = [
    "experiment=lqr_check", "controller.replay.size=0", "controller.probing.amplitude=0",
    "trainer.x0=[1.0,0.5]", "trainer.record_every=2", "trainer.optimum.h=0.02",
    "trainer.optimum.starts=[5.0]", "logger=none",
]  # fmt: skip


def _held(tmp_path, name, *overrides):
    from hydra import compose, initialize_config_dir
    from test_train import CONF, _with_defaults

    from ftadp_torch.config import validate
    from ftadp_torch.run_metrics import held_optimum

    run = tmp_path / name
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("config", [*_with_defaults([*LQR_RUN, *overrides]), f"+run_dir={run}"])
    cfg = validate(cfg)
    out, sol = held_optimum(cfg, run)
    traj = np.load(run / "trajectory.npz")
    return cfg, out, sol, traj["x"][:, 0, :]


def test_the_held_optimum_is_the_run_so_far_and_the_optimum_from_there(tmp_path):
    """``trainer.optimum.hold = t_h``: the run itself up to ``t_h`` (its cost the run's
    own: the same loop, to rounding), then ``J*`` from the state and past it reached.

    On ``lqr_check``'s undelayed linear plant (chi = 0, eps = 100, 20 s left) that tail
    is the Riccati value ``x(t_h)' P x(t_h)`` to the 1e-4 of the test above (h = 20 ms
    here: O(h^2) relative, 4e-4 at most, which the decay of ``x`` keeps below 1e-4 of
    the value).  With a delayed term (100 ms, five intervals) and ``t_h`` = 60 ms, the
    past is the run's three recorded nodes after ``x0`` held twice: the tail is
    :func:`~ftadp_torch.optimum.solve` with that past, and not with ``x0`` held."""
    from test_train import train_here

    from ftadp_torch.optimum import solve
    from ftadp_torch.run_metrics import cost_spec

    cfg, out, sol, x = _held(tmp_path, "held", "trainer.t_final=21.0",
                             "trainer.optimum.hold=1.0")  # fmt: skip
    ran = train_here(tmp_path / "ran", *LQR_RUN, "trainer.t_final=1.0")
    assert out["prefix_cost"] == pytest.approx(ran["cost"], rel=1e-12)
    assert x.shape[0] == 51  # 1 s on the 20 ms grid, both ends
    spec = cost_spec(cfg, 2, 1, 0.0)
    P = solve_continuous_are(np.array([[0.0, 1.0], [-1.0, -2.0]]), np.array([[0.0], [1.0]]),
                             np.asarray(spec.Q1), np.asarray(spec.R))  # fmt: skip
    assert out["tail_optimal_cost"] == pytest.approx(float(x[-1] @ P @ x[-1]), rel=1e-4)
    assert out["held_optimal_cost"] == out["prefix_cost"] + out["tail_optimal_cost"]
    assert sol.t[0] == pytest.approx(1.0) and sol.t[-1] == pytest.approx(21.0)

    delayed = ["system.delay=0.1", "system.A_delay=[[0.0,0.0],[-2.0,0.0]]", "trainer.t_final=2.0",
               "trainer.optimum.hold=0.06", "controller.window=0.06"]  # fmt: skip
    cfg, out, sol, x = _held(tmp_path, "delayed", *delayed)
    plant = LinearSystem([[0.0, 1.0], [-1.0, -2.0]], [[0.0], [1.0]], delay=0.1,
                         A_delay=[[0.0, 0.0], [-2.0, 0.0]])  # fmt: skip
    kw = dict(horizon=1.94, t0=0.06, eps=spec.eps, Q1=spec.Q1, R=spec.R, chi=0.0, h=0.02,
              guess_gain=5.0)  # fmt: skip
    past = np.concatenate((x[:1], x[:1], x[:3]), 0)
    want = solve(plant, ConstantReference([0.0, 0.0]), x0=x[3], history=past, **kw)
    assert out["tail_optimal_cost"] == pytest.approx(want.cost, rel=1e-9)
    held_x0 = solve(plant, ConstantReference([0.0, 0.0]), x0=x[3], **kw)
    assert abs(held_x0.cost - want.cost) > 1e-4 * want.cost  # the past matters here


def test_ftadp_optimum_writes_j_star_and_the_held_optimum(tmp_path):
    """The command line's two paths on ``lqr_check``'s plant (21 s, h = 20 ms): ``J*``
    from ``x0`` is the Riccati value ``x0' P x0`` (to the 1e-4 of the test above), and
    with ``trainer.optimum.hold`` the run's cost so far plus the optimum from where it
    is, above ``J*`` (the run's policy, the LQR of 10 Q1, is not the optimum: 3.81
    against 1.93), with the run's own outputs beside it; a bad hold exits 2 with one
    line naming the key."""
    import json
    import subprocess
    import sys

    main = "from ftadp_torch.cli import optimum_main; optimum_main()"
    base = [sys.executable, "-c", main, "trainer.progress=false", *LQR_RUN, "trainer.t_final=21.0"]

    def optimum(name, *extra):
        proc = subprocess.run([*base, f"hydra.run.dir={tmp_path / name}", *extra],
                              capture_output=True, text=True)  # fmt: skip
        return proc, tmp_path / name / "optimum.json"

    proc, path = optimum("whole")
    assert proc.returncode == 0, proc.stderr
    whole = json.loads(path.read_text())
    x0 = np.array([1.0, 0.5])
    P = solve_continuous_are(np.array([[0.0, 1.0], [-1.0, -2.0]]), np.array([[0.0], [1.0]]),
                             np.eye(2), np.eye(1))  # fmt: skip
    assert whole["optimal_cost"] == pytest.approx(float(x0 @ P @ x0), rel=1e-4)
    proc, path = optimum("held", "trainer.optimum.hold=1.0")
    assert proc.returncode == 0, proc.stderr
    held = json.loads(path.read_text())
    assert held["held_optimal_cost"] == held["prefix_cost"] + held["tail_optimal_cost"]
    assert held["held_optimal_cost"] > whole["optimal_cost"]
    assert (tmp_path / "held" / "trajectory.npz").exists()  # the run up to t_h, beside it
    proc, path = optimum("bad", "trainer.optimum.hold=0.99")
    assert proc.returncode == 2 and not path.exists()
    assert proc.stderr.strip().splitlines() == [
        "config error: trainer.optimum.hold=0.99: must be a whole number of "
        "trainer.optimum.h = 0.02 s"
    ]


@pytest.mark.parametrize("progress", [True, False])
def test_the_optimum_counts_its_starts_on_a_bar_where_progress_is_on(progress, capsys):
    """``trainer.progress``: the solves of ``trainer.optimum.starts`` on a bar on the
    standard error, with the best cost so far; nothing there without it."""
    from hydra import compose, initialize_config_dir
    from test_train import CONF, _with_defaults

    from ftadp_torch.config import validate
    from ftadp_torch.run_metrics import optimum_of

    over = [*LQR_RUN, "trainer.t_final=2.0", "trainer.optimum.starts=[5.0,0.0]",
            f"trainer.progress={str(progress).lower()}"]  # fmt: skip
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = validate(compose("config", _with_defaults(over)))
    sol = optimum_of(cfg, torch.tensor([1.0, 0.5]))
    err = capsys.readouterr().err
    if progress:
        assert "J* (starts)" in err and "2/2" in err and f"best {sol.cost:.6g}" in err
    else:
        assert err == ""


def test_a_run_that_diverges_before_the_hold_is_no_start_for_the_optimum(tmp_path):
    """Robot 0's run up to ``trainer.optimum.hold`` diverged (here by a threshold below
    its own start, so at once): :class:`RunDiverged`, naming the hold and where the
    run's outputs are, not a config error and not an optimum from a diverged state."""
    from ftadp_torch.run_metrics import RunDiverged

    with pytest.raises(RunDiverged, match=r"diverged before trainer.optimum.hold=0.6 s"):
        _held(tmp_path, "div", "trainer.t_final=2.0", "trainer.optimum.hold=0.6",
              "trainer.divergence_threshold=0.5")  # fmt: skip
    assert json.loads((tmp_path / "div" / "metrics.json").read_text())["status"] == "diverged"


def test_the_held_optimum_refuses_a_hold_off_its_grid():
    from hydra import compose, initialize_config_dir
    from test_train import CONF

    from ftadp_torch.config import ConfigError, validate

    span = r"\[0, 100.0\)"
    bad = {"trainer.optimum.hold=0.53": "whole number", "trainer.optimum.hold=100.0": span,
           "trainer.optimum.hold=-0.02": span, "trainer.optimum.hold=0.2": "controller.window",
           "trainer.record_every=3": "optimum's grid",
           "trainer.episodes=2": "episodes = 1"}  # fmt: skip
    for override, match in bad.items():
        extra = [] if "hold" in override else ["trainer.optimum.hold=0.6"]
        with initialize_config_dir(str(CONF), version_base="1.3"):
            cfg = compose("config", [*LQR_RUN, override, *extra])
        with pytest.raises(ConfigError, match=f"trainer.optimum.hold.*{match}"):
            validate(cfg)


def test_value_error_is_small_where_the_value_is_known(tmp_path):
    """The critic at the Riccati weights (``init: lqr`` with the ADP's own Q1 on the
    undelayed linear plant of ``experiment=lqr_check``), learning off: its value x'Px
    is the cost-to-go of its own (nearly linear, eps = 100) policy, so the Monte Carlo
    check must agree.  What is left is the policy's zero-order hold and the left rule
    of the cost, both O(dt): at dt = 5 ms about dt/2 * r(0)/V(0) ~ 0.3 %, so 1 % (the
    figure asked of the check) holds with room, and a wrong kappa, discount or tail
    would be off by far more."""
    from test_train import read_metrics, train_here

    run = tmp_path / "v"
    train_here(
        run, "experiment=lqr_check", "controller.critic_init.q_scale=1",
        "controller.actor_init.q_scale=1", "learning=false", "controller.probing.amplitude=0",
        "trainer.dt=0.005", "trainer.t_final=0.5", "trainer.value_check.horizon=20",
        "trainer.value_check.spread=1.0", "logger=none",
    )  # fmt: skip
    m = read_metrics(run)
    assert m["value_error"] < 0.01, m["value_check"]
    assert (run / "figures" / "learning.png").read_bytes()[:4] == b"\x89PNG"
    assert m["value_check"]["samples"] == 8 and len(m["value_check"]["monte_carlo_value"]) == 8
    assert m["value_check"]["negative_tails"] == 0


def test_the_learning_figure_draws_policy_iterations_curves():
    """With ``policy_cost`` the learning figure has a third panel: the policies' costs
    (a diverged one left out), ``J*`` as a line, and the moves on a twin log axis at the
    index of the policy each made, with their standard errors where given, and the
    policies' costs from ``trainer.x0`` where given, the last policy's tail RMS in the
    panel's title where measured; without it, the two panels as before."""
    from ftadp_torch.plots import learning_figure

    m = {"value_check": {"monte_carlo_value": [1.0, 2.0], "critic_value": [1.1, 1.9]},
         "value_error": 0.07, "cost": 3.0, "optimal_cost": 1.0}  # fmt: skip
    assert len(learning_figure(m).axes) == 2
    m |= {"policy_cost": [3.0, 2.0, None, 1.5], "policy_move": [0.1, 0.2, 0.05]}
    fig = learning_figure(m)
    assert len(fig.axes) == 4  # value, bars, policy iteration and its twin
    pi, twin = fig.axes[2], fig.axes[3]
    cost, star = pi.get_lines()
    assert list(cost.get_xdata()) == [0, 1, 3] and list(cost.get_ydata()) == [3.0, 2.0, 1.5]
    assert list(star.get_ydata()) == [1.0, 1.0]
    (move,) = twin.get_lines()
    assert list(move.get_xdata()) == [1, 2, 3] and list(move.get_ydata()) == [0.1, 0.2, 0.05]
    # each move's standard error where the run has it (policy_move_noise; None left out)
    m["policy_move_noise"] = [0.03, None, 0.01]
    move, noise = learning_figure(m).axes[3].get_lines()
    assert list(noise.get_xdata()) == [1, 3] and list(noise.get_ydata()) == [0.03, 0.01]
    # each policy's cost from trainer.x0 itself where the run has it (policy_cost_x0)
    m["policy_cost_x0"] = [5.0, None, 4.0, 3.5]
    cost, at_x0, star = learning_figure(m).axes[2].get_lines()
    assert list(at_x0.get_xdata()) == [0, 2, 3] and list(at_x0.get_ydata()) == [5.0, 4.0, 3.5]
    # the last policy's tail RMS in the title: from trainer.x0 where given, else robot 0's
    assert learning_figure(m).axes[2].get_title() == "policy iteration"
    m["policy_rms_error_tail"] = [0.1, None, 0.02, 0.003]
    assert learning_figure(m).axes[2].get_title().endswith("|z|: 0.003)")
    m["policy_rms_error_tail_x0"] = [0.2, None, 0.04, 0.0011]
    assert learning_figure(m).axes[2].get_title().endswith("|z|: 0.0011)")


@pytest.mark.parametrize("robots", [3, 20])
def test_fig3_labels_each_robot_up_to_five(robots):
    """Fig. 3's legend names each robot of a small batch; a batch of 20 (the shared
    policy-iteration experiments) gets one entry for all, so the legend fits and the
    layout is applied (matplotlib's tight-layout warning made an error)."""
    import warnings

    from ftadp_torch.plots import make_figures

    K, n = 40, 2
    t = np.linspace(0.0, 1.0, K)
    traj = {"t": t, "x": np.zeros((K, robots, n + 1)), "xd": np.ones((K, n)),
            "u": np.zeros((K, robots, 2)), "err": np.zeros((K, robots))}  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        figs = make_figures(traj, ["v", "w", "x"], ["m/s", "rad/s", "m"], 10.0)
    labels = [x.get_text() for x in figs["fig3_states"].axes[0].get_legend().get_texts()]
    want = [f"robot {r}" for r in range(robots)] if robots <= 5 else [f"{robots} robots"]
    assert labels == [*want, "v_d"]


def test_a_negative_tail_is_no_estimate_of_the_cost_to_go():
    """The Monte Carlo value is the integral to H plus the critic's tail; a cost-to-go is
    >= 0, so a negative tail (an indefinite critic far off) counts as 0: here the
    second sample's V_mc is its integral 2.0, not 2 - 100, and the error is that of
    V_hat = [2, 3] against [1.5, 2]."""
    from types import SimpleNamespace

    from ftadp_torch.value_check import _report

    vc = SimpleNamespace(samples=2, horizon=30.0, spread=0.2)
    tail = torch.tensor([0.5, -100.0], dtype=torch.float64)
    got = _report(vc, torch.tensor([2.0, 3.0], dtype=torch.float64),
                  torch.tensor([1.0, 2.0], dtype=torch.float64) + tail, tail, "eager")  # fmt: skip
    check = got["value_check"]
    assert check["monte_carlo_value"] == [1.5, 2.0] and check["negative_tails"] == 1
    assert got["value_error"] == pytest.approx(math.hypot(0.5, 1.0) / math.hypot(1.5, 2.0))
    assert check["tail_fraction"] == pytest.approx((0.5 / 1.5 + 0.0) / 2)


def test_a_growing_state_is_not_ok():
    from types import SimpleNamespace

    from ftadp_torch.run_metrics import judge

    t = np.linspace(0, 10, 101)
    grows = np.exp(t)[:, None]  # [K, B=1]
    settles = np.exp(-t)[:, None]
    rec = lambda e: SimpleNamespace(numpy=lambda: {"err": e})  # noqa: E731
    assert judge(None, {}, rec(grows), "ok") == "unstable"
    assert judge(None, {}, rec(settles), "ok") == "ok"
    # large from the first tenth on (no growth within the run), a hundred times the start
    big = np.concatenate(([1.3], 300 + 80 * np.sin(t[1:])))[:, None]
    assert judge(None, {}, rec(big), "ok") == "unstable"
    # an overshoot to three times the initial error that settles is not
    over = (1.3 + 3 * np.sin(t) * np.exp(-t))[:, None]
    assert judge(None, {}, rec(over), "ok") == "ok"
    # an excursion to fifty times the initial error that settles (a policy that drove the
    # robot far off and came back) is a large transient; ten times, or below 1, is not
    # (1.3 at t = 0, its sampled peak a + 1.3 e^-2 at t = 1, back below 0.2 by t = 9)
    away = lambda a: (1.3 * np.exp(-2 * t) + a * t * np.exp(1 - t))[:, None]  # noqa: E731
    assert judge(None, {}, rec(away(65.0)), "ok") == "large_transient"  # peak 50 x 1.3
    assert judge(None, {}, rec(away(10.0)), "ok") == "ok"  # peak 10.18, under 10 x 1.3
    assert judge(None, {}, rec(0.012 * away(65.0)), "ok") == "ok"  # peak 0.78: under the floor
    assert judge(None, {}, rec(away(65.0)), "partially_diverged") == "partially_diverged"
    # bounded, but ending above where it began: 1.3 rising to 4.2 (a policy that lost the
    # reference); the same ending below its start, or below the floor of 1, is ok
    drifts = (1.3 + 2.9 * (1 - np.exp(-t)))[:, None]
    assert judge(None, {}, rec(drifts), "ok") == "not_tracking"
    assert judge(None, {}, rec(drifts[::-1].copy()), "ok") == "ok"
    assert judge(None, {}, rec(0.2 * drifts), "ok") == "ok"
    assert judge(None, {}, rec(drifts), "partially_diverged") == "partially_diverged"
    # a NaN (a diverged robot, out of the means already) is not judged here
    assert judge(None, {}, rec(np.full((101, 1), np.nan)), "ok") == "ok"
    # a SPEC section 9 check whose learned value is indefinite
    bad = {"optimum": {"critic_min_eigenvalue": [0.3, -0.1]}}
    assert judge(None, bad, rec(settles), "ok") == "critic_indefinite"
    good = {"optimum": {"critic_min_eigenvalue": [0.3, 0.1]}}
    assert judge(None, good, rec(settles), "ok") == "ok"


def test_the_fused_loop_refuses_what_it_does_not_implement():
    from helpers import wmr_controller

    from ftadp_torch.controller import FTADPController
    from ftadp_torch.fused import FusedLoop
    from ftadp_torch.sim import Simulator

    def sim_of(**kw):
        plant, ctrl = wmr_controller(**kw)
        return Simulator(plant, 1e-3, history=torch.zeros(1, 2, dtype=torch.float64),
                         controller=ctrl)  # fmt: skip

    assert FusedLoop.supports(sim_of()) == ""
    assert FusedLoop.supports(sim_of(replay_size=5)) == ""  # the batch step's
    assert "replay_size=5" in FusedLoop.rows_supports(sim_of(replay_size=5))
    assert "ex_points=4" in FusedLoop.supports(sim_of(extrapolation_points=4))
    # an option the fast step has not been shown to run is refused by its name
    old = FTADPController.OPTIONS
    try:
        FTADPController.OPTIONS = (*old, "eta")
        assert "'eta' is not implemented" in FusedLoop.supports(sim_of())
    finally:
        FTADPController.OPTIONS = old

    class Other(FTADPController):  # a subclass may change a law
        pass

    s = sim_of()
    s.controller.__class__ = Other
    assert "subclass" in FusedLoop.supports(s)


def _replay_residual(dt: float) -> float:
    """The largest relative residual ``(kappa I_j + w^T Delta_phi_j) / kappa I_j`` of the
    replayed IRL equations of a linear plant driven by a linear policy ``mu = -B^T P_a x``
    plus probing noise (so the applied input is not the actor's), ``w`` the policy's
    exact value from its Lyapunov equation (eps = 1e4: ``U(u) = u^2`` and ``tanh`` linear
    to 1e-8)."""
    from scipy.linalg import solve_continuous_lyapunov

    from ftadp_torch.bases import PolynomialBasis
    from ftadp_torch.controller import FTADPController, ProbingNoise
    from ftadp_torch.networks import Actor, Critic
    from ftadp_torch.sim import Simulator

    A, Bm = np.array([[0.0, 1.0], [-1.0, -2.0]]), np.array([[0.0], [1.0]])
    plant = LinearSystem(A.tolist(), Bm.tolist())
    basis = PolynomialBasis(2, 2)
    Pa = np.array([[1.0, 0.3], [0.3, 0.8]])
    wa = basis.matrix_to_weights(torch.tensor(Pa)).tolist()
    critic = Critic(basis, 2, inputs=("z",), init=[0.0, 0.0, 0.0])
    actor = Actor(basis, 2, inputs=("z",), init=wa)
    ctrl = FTADPController(
        plant, ConstantReference([0.0, 0.0]), critic, actor, dt=dt, eps=1e4, Q=1.0, R=1.0,
        chi=0.0, kappa=1.0, b=1.0, l1=0.0, window=0.5, alpha_c=0.0, alpha_a=0.0,
        learn_actor=False, replay_size=4, replay_every=round(0.1 / dt),
        probing=ProbingNoise(amplitude=1.0, seed=3),
    )  # fmt: skip
    sim = Simulator(plant, dt, history=torch.tensor([[1.0, -1.0]], dtype=torch.float64),
                    controller=ctrl)  # fmt: skip
    with torch.no_grad():
        for _ in range(round(1.5 / dt)):
            sim.step()
    K = Bm.T @ Pa
    P = solve_continuous_lyapunov((A - Bm @ K).T, -(np.eye(2) + K.T @ K))
    w = basis.matrix_to_weights(torch.tensor(P))
    dphi, target = ctrl.replay_equations()
    assert ctrl.rp_count >= 4 and bool((target > 0).all())
    return float(((target + (w * dphi).sum(-1)) / target).abs().max())


def test_replayed_equations_hold_for_the_actors_value_to_second_order():
    """Off-policy replay: the recorded windows' IRL equations, re-evaluated for the
    current actor, hold for that actor's exact value although the data were made with
    another input (the probing noise), with the error of a second-order quadrature
    (the input held over each step as applied): the residual falls four times when dt
    halves.  A quadrature that charged a step with the next step's input would leave an
    O(dt) residual (halving, not quartering)."""
    r1, r2 = _replay_residual(0.01), _replay_residual(0.005)
    assert r1 < 2e-4  # measured 6.6e-5
    assert 3.5 < r1 / r2 < 4.5, (r1, r2)


def test_replay_keeps_the_largest_windows():
    from helpers import wmr_controller

    _, ctrl = wmr_controller(batch=2, replay_size=2, replay_keep="largest")
    ctrl.to(torch.float64)
    ctrl.reset(2)
    l = ctrl.critic.n_features
    M = ctrl.window_steps

    def record(a, b, mark):
        ctrl.gamma_buf.values.fill_(mark)  # a window whose points all read `mark`
        ctrl._record(torch.tensor([[a] * l, [b] * l], dtype=torch.float64), None)

    record(1.0, 3.0, 1.0)
    record(2.0, 1.0, 2.0)
    # full: robot 0 holds |1|, |2|; robot 1 holds |3|, |1|. A window of 1.5 / 0.5:
    record(1.5, 0.5, 3.0)
    marks = ctrl.rp_gamma[:, 0, :, 0]  # [P, B]: which window each slot holds
    assert sorted(marks[:, 0].tolist()) == [2.0, 3.0]  # replaced the smallest
    assert sorted(marks[:, 1].tolist()) == [1.0, 2.0]  # smaller than both: not taken
    assert ctrl.rp_gamma.shape[1] == M + 1
    # a frozen robot records nothing
    record(9.0, 9.0, 4.0)
    ctrl_mask = torch.tensor([False, True])
    ctrl.gamma_buf.values.fill_(5.0)
    ctrl._record(torch.full((2, l), 10.0, dtype=torch.float64), ctrl_mask)
    assert 5.0 not in ctrl.rp_gamma[:, 0, 0, 0].tolist()
    assert 5.0 in ctrl.rp_gamma[:, 0, 1, 0].tolist()


def _linear_family(seed: int = 0):
    """Seeded linear plants: stable and unstable, 2 to 4 states, 1 and 2 inputs, each
    controllable (unstable: the largest real part of an eigenvalue in (0.2, 1.5))."""
    rng = np.random.default_rng(seed)
    out = []
    for n, m, stable in [(2, 1, True), (2, 1, False), (3, 1, True), (3, 2, False),
                         (4, 2, True), (4, 1, False)]:  # fmt: skip
        while True:
            A, B = rng.normal(size=(n, n)), rng.normal(size=(n, m))
            top = np.linalg.eigvals(A).real.max()
            ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])
            if (top < -0.2 if stable else 0.2 < top < 1.5) and np.linalg.matrix_rank(ctrb) == n:
                out.append((A, B, stable))
                break
    return out


def _initial_policys_cost_bound() -> tuple[float, float]:
    """lqr_check's initial policy (the LQR of 10 Q1 on its plant) from x0 = [1, 0]:
    ``(x0' P0 x0, dt r(0))``, its Lyapunov value and the bound on the cost's quadrature
    error: the left rule with the input held over each step is high by about
    ``dt r(0) / 2``, the bound twice that (``dt`` = 0.01 s; ``r(0) = z'Qz + u'Ru`` =
    6.37, the bound 3 % of the value)."""
    from scipy.linalg import solve_continuous_lyapunov

    A, B = np.array([[0.0, 1.0], [-1.0, -2.0]]), np.array([[0.0], [1.0]])
    K0 = B.T @ solve_continuous_are(A, B, 10 * np.eye(2), np.eye(1))
    P0 = solve_continuous_lyapunov((A - B @ K0).T, -(np.eye(2) + K0.T @ K0))
    r0 = 1.0 + float(K0[0, 0]) ** 2
    return float(P0[0, 0]), 0.01 * r0


def _lqr_run(tmp_path, name, *overrides):
    from hydra import compose, initialize_config_dir
    from test_train import CONF

    from ftadp_torch.train import train

    base = ["experiment=lqr_check", "logger=none", "trainer.figures=false",
            "trainer.progress=false", "trainer.value_check.samples=0",
            f"+run_dir={tmp_path / name}"]  # fmt: skip
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=[*base, *overrides])
    return train(cfg)


@pytest.mark.slow
@pytest.mark.parametrize("k", range(6))
def test_lqr_check_learns_the_riccati_value_on_a_family_of_plants(tmp_path, k):
    """One setting (``experiment=lqr_check``: off-policy replay by least squares, the
    actor improving once the stack spans the features, a stabilising initial policy
    that is not the optimum, the LQR of 10 Q1) on each plant of a seeded family: the
    critic ends within 2 % of kappa * CARE (the initial critic is far from it: the Riccati
    solution of 10 Q1)."""
    A, B, _ = _linear_family()[k]
    n = A.shape[0]
    m = _lqr_run(
        tmp_path, f"p{k}", f"system.A={A.tolist()}", f"system.B={B.tolist()}",
        f"trainer.x0={[1.0 if i % 2 == 0 else -1.0 for i in range(n)]}",
        f"reference.value={[0.0] * n}", "trainer.t_final=40",
    )  # fmt: skip
    opt = m["optimum"]
    assert m["status"] == "ok", m["status"]
    assert opt["critic_rel_error"][0] < 0.02, opt
    assert min(opt["critic_min_eigenvalue"]) > 0


@pytest.mark.slow
def test_policy_iteration_reaches_the_riccati_value(tmp_path):
    """``trainer.improve_every=1`` on lqr_check's plant, the actor frozen between the
    improvements (no replay: four episodes of 40 s on the fused loop): each episode the
    critic law (65) evaluates the policy, and the next starts from its greedy policy.
    From the LQR of 10 Q1 this is Kleinman's iteration, whose values are 69 %, 9.6 %,
    0.24 % and 2e-6 off the Riccati solution (matrix norms), so after three
    improvements the critic ends within the 2 % of kappa * CARE of the LQR check; an
    episode of the same length without improvement (the first episode of the iteration,
    which the later ones without improvement would repeat) leaves it at the initial
    policy's value, far off, and the actor where it started.  ``policy_cost``, each
    policy run alone from x0 = [1, 0] (not [1, -1], at which every policy of this
    sequence has the value 1), falls with Kleinman's ``x0' P_k x0``: 1.960, 1.490,
    1.416, 1.414."""
    args = ("controller.learn_actor=false", "controller.replay.size=0",
            "trainer.t_final=40", "trainer.x0=[1.0,0.0]")  # fmt: skip
    pi = _lqr_run(tmp_path, "pi", *args, "trainer.episodes=4", "trainer.improve_every=1")
    fixed = _lqr_run(tmp_path, "fixed", *args, "trainer.episodes=1")
    assert pi["status"] == fixed["status"] == "ok"
    assert pi["optimum"]["critic_rel_error"][0] < 0.02, pi["optimum"]
    assert fixed["optimum"]["critic_rel_error"][0] > 0.5, fixed["optimum"]
    A, B = np.array([[0.0, 1.0], [-1.0, -2.0]]), np.array([[0.0], [1.0]])
    P10, P = (solve_continuous_are(A, B, q * np.eye(2), np.eye(1)) for q in (10, 1))
    w10 = [P10[0, 0], 2 * P10[0, 1], P10[1, 1]]  # the initial weights (x'Px in the basis)
    assert np.allclose(fixed["actor_weights"][0], w10, rtol=1e-9)
    assert "policy_cost" not in fixed
    # the initial policy's value from x0 = [1, 0] (Lyapunov), to the cost's quadrature
    value0, bound = _initial_policys_cost_bound()
    cost = pi["policy_cost"]
    assert len(cost) == 4 and abs(cost[0] - value0) < bound, (cost, value0)
    assert all(b < a for a, b in zip(cost, cost[1:])), cost
    # the last policy, greedy for a critic within 2 % of CARE: its cost is off the optimum
    # by the square of that and the quadrature's dt r*(0) / 2 = 0.4 %
    assert abs(cost[-1] - P[0, 0]) < 0.01 * P[0, 0], (cost, P)  # 1.4142: the optimum
    # the last improvement set the actor to the critic of the second improved policy; the
    # last episode evaluated the third: both near CARE, they agree to the evaluations' 2 %
    assert np.allclose(pi["actor_weights"][0], pi["critic_weights"][0], rtol=0.02)


def test_the_damped_improvement_moves_the_actor_that_fraction_of_the_way():
    """``trainer.improve_step``: the improvement step with ``improve_by=critic`` moves the
    actor's weights ``[B, l]`` from ``w_a`` a fraction of the way to the critic's, in
    place (the tensor the loops read); the full step copies the critic's exactly."""
    from types import SimpleNamespace

    from ftadp_torch.episodes import improve_policy

    gen = torch.Generator().manual_seed(0)
    w_a, w_c = (torch.randn(3, 5, generator=gen, dtype=torch.float64) for _ in range(2))
    net = SimpleNamespace
    ctrl = net(actor=net(weight=w_a.clone()), critic=net(weight=w_c.clone()))
    held = ctrl.actor.weight
    improve_policy(ctrl, 0.25)
    assert ctrl.actor.weight is held
    torch.testing.assert_close(held, w_a + 0.25 * (w_c - w_a), rtol=1e-15, atol=1e-15)
    improve_policy(ctrl, 1.0)
    assert torch.equal(held, w_c)


@pytest.mark.slow
@pytest.mark.compiler
@pytest.mark.parametrize("backend", ["fused", "compiled"])
def test_the_loop_runs_the_improved_policy(tmp_path, backend):
    """After each improvement the run's loop (fused, or compiled: the rows layout reads the
    weights through views) applies the new actor weights: with no probing, no exploring
    starts and the actor frozen, each episode's own cost is the cost of its policy run
    alone from x0 (``policy_cost``, on the class search's evaluator), to rounding; and
    the policies differ (the critic learned between them)."""
    m = _lqr_run(
        tmp_path, backend, f"trainer.backend={backend}", "controller.learn_actor=false",
        "controller.replay.size=0", "controller.probing.amplitude=0", "trainer.episodes=3",
        "trainer.improve_every=1", "trainer.t_final=10", "trainer.x0=[1.0,0.0]",
    )  # fmt: skip
    own, alone = m["episode_cost"], m["policy_cost"]
    assert len(own) == len(alone) == 3
    np.testing.assert_allclose(own, alone, rtol=1e-9)
    assert abs(alone[1] - alone[0]) > 1e-3 * alone[0] and abs(alone[2] - alone[1]) > 0


def test_policy_cost_x0_is_each_policy_run_alone_from_x0(tmp_path):
    """``policy_cost_x0``: where robot 0 starts off ``trainer.x0`` (``x0_spread``), each
    policy's cost from ``trainer.x0`` itself.  On lqr_check's plant (``b = 1``: no
    chattering band, so two correct loops agree to rounding) each entry equals the cost
    of a run of that policy alone from x0 with learning off, to rounding (``rtol``
    1e-9, the loops' batch sizes differ), while ``policy_cost`` (robot 0's start) does
    not; the initial policy's entry is the LQR of 10 Q1's Lyapunov value ``x0' P0 x0``
    to the left rule's ``dt r(0)`` (as in the Riccati policy iteration's test).  Each
    entry of ``policy_rms_error_tail_x0`` is that run's own ``rms_error_tail`` (the same
    samples), to the same rounding, and ``policy_rms_error_tail`` differs from it (robot
    0's start).  Without the spread the ``_x0`` keys are absent (``policy_cost`` and
    ``policy_rms_error_tail`` are from x0 then)."""
    args = ("trainer.backend=fused", "controller.learn_actor=false",
            "controller.replay.size=0", "controller.probing.amplitude=0",
            "trainer.t_final=10", "trainer.x0=[1.0,0.0]")  # fmt: skip
    m = _lqr_run(tmp_path, "pi", *args, "trainer.x0_spread=0.3", "trainer.episodes=3",
                 "trainer.improve_every=1")  # fmt: skip
    plain = _lqr_run(tmp_path, "plain", *args, "trainer.episodes=2", "trainer.improve_every=1")
    assert "policy_cost_x0" not in plain and len(plain["policy_cost"]) == 2
    assert "policy_rms_error_tail_x0" not in plain and len(plain["policy_rms_error_tail"]) == 2
    at_x0, own = m["policy_cost_x0"], m["policy_cost"]
    tail_x0, tail_own = m["policy_rms_error_tail_x0"], m["policy_rms_error_tail"]
    policies = np.load(tmp_path / "pi" / "policies.npz")["actor"]
    assert len(at_x0) == len(own) == len(tail_x0) == len(tail_own) == len(policies) == 3
    for k, w in enumerate(policies):
        init = "[" + ",".join(repr(float(v)) for v in w) + "]"
        alone = _lqr_run(tmp_path, f"alone{k}", *args, "learning=false",
                         f"controller.actor_init.init={init}")  # fmt: skip
        np.testing.assert_allclose(at_x0[k], alone["cost"], rtol=1e-9)
        np.testing.assert_allclose(tail_x0[k], alone["rms_error_tail"], rtol=1e-9)
        assert abs(own[k] - at_x0[k]) > 1e-3 * at_x0[k]  # robot 0 started elsewhere
        assert abs(tail_own[k] - tail_x0[k]) > 1e-3 * tail_x0[k]
    assert abs(at_x0[1] - at_x0[0]) > 1e-3 * at_x0[0]  # the policies differ
    value0, bound = _initial_policys_cost_bound()
    assert abs(at_x0[0] - value0) < bound, (at_x0, value0)


def test_the_policy_evaluators_step_as_their_run_does(tmp_path, monkeypatch):
    """``trainer.backend=auto`` on a run too short to compile (three episodes of 100
    steps, far below ``trainer.compile_min_steps``): the run steps its fused loop
    eagerly, and so do its evaluators, each policy's cost from robot 0's start and from
    ``x0`` and the line search, which the trainer builds with its run's verdict (before,
    ``auto`` compiled every evaluator, a compilation for a few hundred steps)."""
    from ftadp_torch.class_optimum import Population

    made, init = [], Population.__init__

    def spy(self, *a, **kw):
        init(self, *a, **kw)
        made.append((kw.get("compile"), self.loop.compile))

    monkeypatch.setattr(Population, "__init__", spy)
    m = _lqr_run(tmp_path, "auto", "trainer.backend=auto", "controller.learn_actor=false",
                 "controller.replay.size=0", "trainer.t_final=1", "trainer.x0_spread=0.3",
                 "trainer.episodes=3", "trainer.improve_every=1",
                 "trainer.improve_search=[1.0,0.5]")  # fmt: skip
    assert m["backend"] == "fused" and len(m["policy_cost_x0"]) == len(m["policy_cost"]) == 3
    assert made == [(False, False)] * 3  # the line search's, then the two policy_costs


@pytest.mark.slow
def test_replay_learns_the_lqr_check_without_probing(tmp_path):
    """No probing noise: the replayed windows of the transient alone identify the value
    (to 2 %); without replay the same run does not get there.  (The experiment's x0 =
    [1, -1] is an eigenvector of its initial closed loop: its trajectory is a line, its
    windows span one direction; x0 = [1, 0] is not.)"""
    args = ("controller.probing.amplitude=0", "trainer.x0=[1.0,0.0]", "trainer.t_final=40")
    with_replay = _lqr_run(tmp_path, "on", *args)
    without = _lqr_run(tmp_path, "off", *args, "controller.replay.size=0")
    assert with_replay["optimum"]["critic_rel_error"][0] < 0.02, with_replay["optimum"]
    assert without["optimum"]["critic_rel_error"][0] > 0.02, without["optimum"]


def _nmpc_first_input(h: float) -> tuple[float, float]:
    from ftadp_torch.nmpc import NMPCController

    A, B = np.array([[0.0, 1.0], [-1.0, -2.0]]), np.array([[0.0], [1.0]])
    plant = LinearSystem(A.tolist(), B.tolist())
    c = NMPCController(plant, ConstantReference([0.0, 0.0]), dt=h, eps=1000.0, Q=[2.0, 1.0],
                       R=0.5, horizon=10.0, interval=h)  # fmt: skip
    c.reset(1)
    x = torch.tensor([[1.0, -1.0]], dtype=torch.float64)
    u = float(c(0.0, x))
    P = solve_continuous_are(A, B, np.diag([2.0, 1.0]), np.array([[0.5]]))
    return u, float((-(B.T @ P @ x[0].numpy()) / 0.5)[0])


def test_nmpc_on_a_linear_plant_is_the_lqr():
    """A long horizon (10 s, the closed loop's slowest pole ~1/s leaves e^-20), a large
    eps (U(u) -> u'Ru): NMPC's first input is the LQR's -R^-1 B'P x0 but for its
    zero-order hold, an O(h) difference (about h |lambda| / 2 ~ 1 % at h = 10 ms) that
    halves with h."""
    u1, lqr = _nmpc_first_input(0.02)
    u2, _ = _nmpc_first_input(0.01)
    e1, e2 = abs(u1 / lqr - 1), abs(u2 / lqr - 1)
    assert e2 < 0.015, (u2, lqr)  # measured 0.95 %
    assert 1.8 < e1 / e2 < 2.2, (e1, e2)  # first order in h


def test_nmpc_through_ftadp_train(tmp_path):
    from test_train import ftadp_train, read_metrics

    run = tmp_path / "nmpc"
    args = ("controller=nmpc", "trainer.t_final=0.3", "logger=none", "trainer.figures=false",
            "cost={Q:1.0,R:1.0,chi:0.1}")  # fmt: skip
    ftadp_train(run, *args)
    m = read_metrics(run)
    # Q1 = I: holding the speed up costs more than the error (the optimum barely tracks),
    # and in 0.3 s the error grows from 1.30 to 1.39, which the status says
    assert m["status"] == "not_tracking" and m["controller"] == "NMPCController"
    assert m["u_below_eps"] and m["cost"] > 0 and m["ms_per_step"] > 0
    bad = ftadp_train(tmp_path / "bad", *args, "controller.interval=0.0333", check=False)
    lines = bad.stderr.strip().splitlines()
    assert bad.returncode == 2 and len(lines) == 1 and "controller.interval" in lines[0], lines
