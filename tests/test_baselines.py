"""The PI and LQR baselines against closed forms, and every baseline through the trainer."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from scipy.linalg import expm, solve_continuous_are
from test_train import CONF, ftadp_train, read_metrics, train_here

from ftadp_torch.baselines import LQRController, PIController, linearize
from ftadp_torch.build import build
from ftadp_torch.config import ConfigError, validate
from ftadp_torch.sim import simulate
from ftadp_torch.systems import (
    ConstantReference,
    LinearSystem,
    SinusoidDisturbance,
    SinusoidReference,
    WheeledMobileRobot,
)


def test_linearize_a_linear_delay_system_is_exact():
    A = [[0.0, 1.0], [-2.0, -0.5]]
    Ad = [[0.1, 0.0], [0.3, -0.2]]
    B = [[0.0], [1.5]]
    sys_ = LinearSystem(A, B, delay=0.3, A_delay=Ad)
    x_op = torch.tensor([0.4, -0.7], dtype=torch.float64)
    f0, A_l, B_l = linearize(sys_, x_op)
    A_sum = torch.tensor(A, dtype=torch.float64) + torch.tensor(Ad, dtype=torch.float64)
    torch.testing.assert_close(A_l, A_sum, rtol=0, atol=1e-14)
    torch.testing.assert_close(B_l, torch.tensor(B, dtype=torch.float64), rtol=0, atol=1e-14)
    torch.testing.assert_close(f0, A_sum @ x_op, rtol=0, atol=1e-14)


def test_linearize_the_robot_by_hand():
    """(104) differentiated by hand at (v, omega): the delayed row D sech^2, the
    centripetal term -2 d_w omega / cos(b_w) on the speed row, the input matrix M^-1 B."""
    D = [[-0.2, 0.05], [0.1, -0.3]]
    robot = WheeledMobileRobot(D=D, com_offset=0.05, slip_angle=0.1)
    v, w = 1.1, -0.4
    _, A, B = linearize(robot, torch.tensor([v, w], dtype=torch.float64))
    sech2 = lambda s: 1 / math.cosh(s) ** 2  # noqa: E731
    expected = [
        [D[0][0] * sech2(v), D[0][1] * sech2(w) - 2 * 0.05 * w / math.cos(0.1)],
        [D[1][0] * sech2(v), D[1][1] * sech2(w)],
    ]
    torch.testing.assert_close(A, torch.tensor(expected, dtype=torch.float64), rtol=0, atol=1e-14)
    torch.testing.assert_close(B, robot.Minv_B, rtol=0, atol=1e-14)


@pytest.mark.parametrize("a,b,q,r", [(1.0, 2.0, 3.0, 0.5), (-0.5, 1.0, 10.0, 1.0)])
def test_lqr_gain_is_the_scalar_riccati_solution(a, b, q, r):
    """x' = a x + b u: P = r (a + sqrt(a^2 + b^2 q / r)) / b^2, K = b P / r."""
    ctrl = LQRController(
        LinearSystem([[a]], [[b]]), ConstantReference([0.0]), dt=0.01, eps=1e9, Q=q, R=r
    )
    P = r * (a + math.sqrt(a * a + b * b * q / r)) / (b * b)
    assert ctrl.P.item() == pytest.approx(P, rel=1e-12)
    assert ctrl.K.item() == pytest.approx(b * P / r, rel=1e-12)


def _lqr_error(dt):
    A = np.array([[0.0, 1.0], [-1.0, -0.3]])
    plant = LinearSystem(A.tolist(), np.eye(2).tolist())
    ref = SinusoidReference(offset=(0.2, 0.0), amplitude=(0.5, 0.3), frequency=1.5)
    ctrl = LQRController(plant, ref, dt=dt, eps=1e9, Q=[4.0, 1.0], R=1.0)
    z0 = np.array([0.5, -0.3])
    x0 = torch.tensor(z0, dtype=torch.float64) + ref(0.0)[0]
    traj = simulate(plant, 2.0, dt, history=x0.unsqueeze(0), controller=ctrl)
    z = (traj.x[-1, 0] - ref(2.0)[0]).numpy()
    exact = expm((A - ctrl.K.numpy()) * 2.0) @ z0  # with the feed-forward: z' = (A - BK) z
    return float(np.abs(z - exact).max())


def test_lqr_feedforward_gives_the_design_error_dynamics():
    """On its own (linear, undelayed) model the tracking error of the LQR obeys
    z' = (A - BK) z exactly in continuous time; the zero-order hold of the input makes the
    sampled loop first order in dt, so the error to expm((A - BK) t) z0 halves with dt."""
    e1, e2 = _lqr_error(0.01), _lqr_error(0.005)
    # first order: e = c dt + O(dt^2), so the ratio is 2 + O(dt) (measured 2.003)
    assert e1 / e2 == pytest.approx(2.0, rel=0.01)


def test_lqr_on_the_grid_is_the_exact_zero_order_hold_loop():
    """Sampled, the same loop is exact on the grid: ``x_{k+1} = e^{A dt} x_k +
    A^-1 (e^{A dt} - I) B u_k`` with ``u_k = -K (x_k - x_d(t_k)) + B^-1 (x_d'(t_k) -
    A x_d(t_k))`` held over the step.  The simulator's RK4 on the held input differs by
    its local error ~|A dt|^5 / 120 = 1.7e-12 per step, 3.4e-10 over the 200 steps."""
    dt, steps = 0.01, 200
    A = np.array([[0.0, 1.0], [-1.0, -0.3]])
    plant = LinearSystem(A.tolist(), np.eye(2).tolist())
    ref = SinusoidReference(offset=(0.2, 0.0), amplitude=(0.5, 0.3), frequency=1.5)
    ctrl = LQRController(plant, ref, dt=dt, eps=1e9, Q=[4.0, 1.0], R=1.0)
    x = np.array([0.5, -0.3]) + ref(0.0)[0].numpy()
    traj = simulate(plant, steps * dt, dt, history=torch.tensor(x).unsqueeze(0), controller=ctrl)
    Phi = expm(A * dt)
    Gam = np.linalg.solve(A, Phi - np.eye(2))  # B = I
    K = ctrl.K.numpy()
    for k in range(steps):
        xd, rate = ref(k * dt)[0].numpy(), ref.rate(k * dt)[0].numpy()
        u = -K @ (x - xd) + (rate - A @ xd)
        x = Phi @ x + Gam @ u
    assert np.abs(traj.x[-1, 0].numpy() - x).max() < 1e-9


def _pi_error(dt, a=-0.5, r=1.0, kp=3.0, ki=4.0):
    plant = LinearSystem([[a]], [[2.0]])
    ctrl = PIController(plant, ConstantReference([r]), dt=dt, eps=1e9, kp=kp, ki=ki)
    traj = simulate(plant, 3.0, dt, history=torch.zeros(1, 1, dtype=torch.float64), controller=ctrl)
    # z' = a z + a r - kp z - ki q, q' = z: a linear system in (z, q, 1)
    M = np.array([[a - kp, -ki, a * r], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    exact = (expm(M * 3.0) @ np.array([-r, 0.0, 1.0]))[0]
    return abs(float(traj.x[-1, 0, 0]) - r - exact)


@pytest.mark.parametrize("ki", [4.0, 0.0])
def test_pi_on_the_grid_is_the_exact_sampled_loop(ki):
    """x' = a x + 2 u with ``u_k = (-kp z_k - ki q_k) / 2`` held, ``q_{k+1} = q_k + z_k dt``
    (the left rule): exact on the grid ``x_{k+1} = e^{a dt} x_k + (e^{a dt} - 1)/a 2 u_k``;
    RK4's local error |a dt|^5 / 120 is ~3e-13 per step."""
    a, r, kp, dt, steps = -0.5, 1.0, 3.0, 0.01, 300
    plant = LinearSystem([[a]], [[2.0]])
    ctrl = PIController(plant, ConstantReference([r]), dt=dt, eps=1e9, kp=kp, ki=ki)
    x0 = torch.zeros(1, 1, dtype=torch.float64)
    traj = simulate(plant, steps * dt, dt, history=x0, controller=ctrl)
    x, q, ea = 0.0, 0.0, math.exp(a * dt)
    for _ in range(steps):
        z = x - r
        two_u = -kp * z - ki * q
        x, q = ea * x + (ea - 1) / a * two_u, q + z * dt
    assert abs(float(traj.x[-1, 0, 0]) - x) < 1e-10


def test_pi_matches_its_closed_loop_and_rejects_the_drift():
    e1, e2 = _pi_error(0.01), _pi_error(0.005)
    # first order in dt: the ratio is 2 + O(dt) (measured 2.010)
    assert e1 / e2 == pytest.approx(2.0, rel=0.02)
    # the constant drift a r is rejected: with ki = 0 the error settles at a r / (kp - a)
    # (= -0.143 here), with the integral it goes to zero
    plant = LinearSystem([[-0.5]], [[2.0]])
    for ki, z_inf in ((0.0, -0.5 / 3.5), (4.0, 0.0)):
        ctrl = PIController(plant, ConstantReference([1.0]), dt=0.005, eps=1e9, kp=3.0, ki=ki)
        x = simulate(plant, 30.0, 0.005, history=torch.zeros(1, 1), controller=ctrl).x
        # the equilibria of the sampled loop are the continuous ones; transients ~e^-50
        assert float(x[-1, 0, 0]) - 1.0 == pytest.approx(z_inf, abs=1e-9)


def test_pi_anti_windup_and_state_round_trip():
    plant = LinearSystem([[0.0]], [[1.0]])
    ctrl = PIController(plant, ConstantReference([0.0]), dt=0.1, eps=1.0, kp=1.0, ki=1.0)
    ctrl.reset(2, 0.0)
    y = torch.tensor([[100.0], [0.5]], dtype=torch.float64)
    u = ctrl(0.0, y)
    assert u[0].item() == -1.0  # clipped
    assert u[1].item() == pytest.approx(-0.5)
    torch.testing.assert_close(ctrl.integral, torch.tensor([[0.0], [0.05]], dtype=torch.float64))
    state = ctrl.buffers_state()
    other = PIController(plant, ConstantReference([0.0]), dt=0.1, eps=1.0, kp=1.0, ki=1.0)
    other.reset(2, 0.0)
    other.load_buffers_state(state)
    torch.testing.assert_close(other(0.1, y), ctrl(0.1, y))


def test_bad_baseline_arguments_raise():
    plant, ref = LinearSystem([[0.0]], [[1.0]]), ConstantReference([0.0])
    with pytest.raises(ValueError, match="kp"):
        PIController(plant, ref, dt=0.1, eps=1.0, kp=-1.0)
    with pytest.raises(ValueError, match="operating_point"):
        LQRController(plant, ref, dt=0.1, eps=1.0, operating_point=[1.0, 2.0])
    with pytest.raises(ValueError, match="eps"):
        LQRController(plant, ref, dt=0.1, eps=0.0)


def _compose(*overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        if not any(o.startswith("experiment=") for o in overrides):
            overrides = ("experiment=paper", *overrides)
        return compose("config", overrides=list(overrides))


def test_lqr_initial_weights_give_the_lqr_policy():
    """``init: lqr`` (controller=asymptotic_l1zero): for small errors the ADP's first
    input is the discounted LQR law -R^-1 G^T P z of its own cost (tanh(a) = a (1 + O(a^2)))."""
    cfg = validate(_compose("controller=asymptotic_l1zero"))
    run = build(cfg)
    ctrl = run.controller
    robot = WheeledMobileRobot()
    xd = SinusoidReference()(0.0)
    _, A, B = linearize(robot, xd[0])
    P = solve_continuous_are(A.numpy() - 0.05 * np.eye(2), B.numpy(), np.eye(2), np.eye(2))
    z = torch.tensor([[1e-4, -2e-4]], dtype=torch.float64)
    u = ctrl(0.0, xd + z)
    expected = -(B.numpy().T @ P @ z[0].numpy())
    np.testing.assert_allclose(u[0].numpy(), expected, rtol=1e-6)


def test_lqr_initial_weights_of_a_richer_polynomial_basis():
    """``init: lqr`` on monomials of degree 2 to 4: the Riccati entries on the quadratic
    monomials, zeros on the others, so the first input is the quadratic basis's to the
    last bit; a basis without the quadratic monomials is refused with one line."""
    quad = build(validate(_compose("controller=asymptotic_l1zero")))
    rich = build(validate(_compose("controller=asymptotic_l1zero", "critic_basis.degree=4")))
    basis = rich.controller.critic.basis
    wq, wr = quad.controller.critic.weight[0], rich.controller.critic.weight[0]
    two = [len(mn) == 2 for mn in basis.monomials]
    assert sum(two) == wq.numel() < wr.numel()
    assert torch.equal(wr[torch.tensor(two)], wq) and not wr[~torch.tensor(two)].any()
    xd = SinusoidReference()(0.0)
    y = xd + torch.tensor([[0.3, -0.2]], dtype=torch.float64)
    assert torch.equal(quad.controller(0.0, y), rich.controller(0.0, y))
    with pytest.raises(ConfigError, match="min_degree <= 2 <= degree"):
        build(validate(_compose("controller=asymptotic_l1zero", "critic_basis.degree=3",
                                "critic_basis.min_degree=3")))  # fmt: skip


@pytest.mark.parametrize("name", ["lqr", "pi", "nmpc"])
def test_a_baseline_on_the_default_experiment(name):
    """``ftadp-train controller=lqr`` on the default experiment (tracking): the baseline
    takes eps, Q and R from it and leaves the learning controller's initial weights, and
    it is measured by the learning controller's own cost; a key that neither controller
    has is still a one-line error."""
    from ftadp_torch.run_metrics import cost_spec

    cfg = validate(_compose("experiment=tracking", f"controller={name}"))
    assert "critic_init" not in cfg.controller and "actor_init" not in cfg.controller
    adp = validate(_compose("experiment=tracking"))
    mine, theirs = cost_spec(cfg, 2, 2, 0.1), cost_spec(adp, 2, 2, 0.1)
    assert adp.controller.Q == cfg.controller.Q == 10000.0
    assert torch.equal(mine.Q1, theirs.Q1) and torch.equal(mine.R, theirs.R)
    assert mine.chi == theirs.chi == adp.controller.chi
    assert not mine.Q2.any() and not theirs.Q2.any()
    if name == "lqr":  # designed with the experiment's weights
        same = validate(_compose("experiment=paper", "controller=lqr", "controller.Q=10000"))
        torch.testing.assert_close(build(cfg).controller.K, build(same).controller.K,
                                   rtol=0, atol=0)  # fmt: skip
    with pytest.raises(ConfigError, match="controller.bogus"):
        validate(_compose("experiment=tracking", f"controller={name}", "+controller.bogus=1"))


def test_disturbance_enters_the_plant_not_the_model():
    d = SinusoidDisturbance(amplitude=[0.5, 0.2], frequency=[1.0, 2.0], phase=0.3, bias=0.1)
    robot, bare = WheeledMobileRobot(disturbance=d), WheeledMobileRobot()
    x = torch.tensor([[1.0, 0.2, 0.0, 0.0, 0.1, 0.3, 0.4]], dtype=torch.float64)
    xd, u = x[:, :2] * 0.9, torch.tensor([[0.5, -0.5]], dtype=torch.float64)
    t = 0.7
    diff = robot.f(t, x, xd, u) - bare.f(t, x, xd, u)
    expected = [0.5 * math.sin(0.7 + 0.3) + 0.1, 0.2 * math.sin(1.4 + 0.3) + 0.1]
    torch.testing.assert_close(diff[0, :2], torch.tensor(expected, dtype=torch.float64))
    assert bool((diff[0, 2:] == 0).all())
    run = build(validate(_compose("experiment=robust_disturbance", "trainer.t_final=0.1")))
    assert isinstance(run.plant.disturbance, SinusoidDisturbance)
    assert run.controller.nominal.disturbance is None


BASELINES = ["pi", "lqr", "undelayed", "asymptotic", "asymptotic_l1zero"]


@pytest.mark.parametrize("name", BASELINES)
def test_baseline_through_ftadp_train(tmp_path, name):
    run = tmp_path / name
    tb = ["logger.histograms_every=100"] if name == "pi" else ["logger=none"]
    train_here(run, f"controller={name}", "trainer.t_final=0.2", "trainer.batch_size=2", *tb)
    m = read_metrics(run)
    # under the paper's Q1 = I the LQR-like gain of asymptotic_l1zero (no finite-time term)
    # lets the error grow from 1.30 to 1.34 in 0.2 s: a bounded run that does not track
    assert m["status"] == ("not_tracking" if name == "asymptotic_l1zero" else "ok")
    assert m["max_abs_u_all"] <= 10.0
    assert math.isfinite(m["rms_error_tail"])
    learns = name not in ("pi", "lqr")
    assert ("critic_weights" in m) == learns
    expected = {"pi": "PIController", "lqr": "LQRController"}.get(name, "FTADPController")
    assert m["controller"] == expected
    figs = {p.name for p in (run / "figures").glob("*.png")}
    assert ("fig6_critic.png" in figs) == learns and "fig4_errors.png" in figs
    assert (run / "checkpoint.pt").exists() and (run / "trajectory.npz").exists()
    if name == "pi":
        from test_train import tb_scalars

        tags = tb_scalars(run).Tags()["scalars"]
        assert "tracking/error_norm" in tags and "control/utility" in tags
        assert not any(t.startswith("critic/") for t in tags)
    if name == "undelayed":
        cfg = validate(_compose("controller=undelayed"))
        ctrl = build(cfg).controller
        assert ctrl.delay_estimate == 0.0 and ctrl.critic.inputs == ("z",)


BAD_BASELINE_VALUES = [
    ("controller.kp=-1", "controller.kp"),
    ("controller.ki=[1,2,3]", "controller.ki"),
    ("+controller.b=0.7", "controller.b"),
    ("controller.eps=0", "controller.eps"),
]


@pytest.mark.parametrize("override,key", BAD_BASELINE_VALUES)
def test_bad_baseline_value_is_a_one_line_config_error(tmp_path, override, key):
    """What ``ftadp-train`` runs stops a baseline's bad value with a one-line
    :class:`ConfigError` naming the key, before the run writes anything."""
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")) as err:
        train_here(tmp_path / "r", "controller=pi", override)
    assert "\n" not in str(err.value)
    assert not (tmp_path / "r" / "metrics.json").exists()


@pytest.mark.parametrize("override,key", BAD_BASELINE_VALUES[:1])
def test_bad_baseline_value_is_one_line_exit_2(tmp_path, override, key):
    """The command line turns that error into its one line and exit 2 (one case: the
    others are the same path, :func:`test_bad_baseline_value_is_a_one_line_config_error`)."""
    proc = ftadp_train(tmp_path / "r", "controller=pi", override, check=False)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0], proc.stderr


def test_the_default_run_keeps_its_delayed_weight():
    """The default experiment's cost node follows the learning controller's, its Q2 too,
    so ``controller.Q_delay`` stays a setting of the default run; a baseline is measured
    without the delayed term and refuses one, and a cost that is not the learning
    controller's own is refused as before."""
    cfg = validate(_compose("experiment=tracking", "controller.Q_delay=0.5"))
    assert cfg.cost.Q_delay == cfg.controller.Q_delay == 0.5
    with pytest.raises(ConfigError, match="cost.Q_delay"):
        validate(_compose("experiment=tracking", "controller=lqr", "cost.Q_delay=1.0"), 2, 2)
    with pytest.raises(ConfigError, match="measured by its own cost"):
        validate(_compose("experiment=tracking", "cost.Q_delay=1.0"))


def test_a_baseline_through_the_default_run(tmp_path):
    """``ftadp-train controller=lqr`` on the default experiment runs, says in one line of
    its log what it leaves, and reports the default run's cost; the learning
    controller's initial weights given on the command line to a baseline are an error."""
    run = tmp_path / "lqr"
    proc = ftadp_train(run, "experiment=tracking", "controller=lqr", "trainer.t_final=0.2",
                       "logger=none", "trainer.figures=false")  # fmt: skip
    assert "LQRController has no critic_init, actor_init" in proc.stdout + proc.stderr
    assert math.isfinite(read_metrics(run)["cost"])
    proc = ftadp_train(tmp_path / "bad", "experiment=tracking", "controller=lqr",
                       "controller.critic_init.init=zeros", check=False)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "controller.critic_init" in lines[0], proc.stderr


def test_comparison_on_a_tiny_multirun(tmp_path):
    out = tmp_path / "cmp"
    cmd = [sys.executable, "-m", "ftadp_torch.compare", "--out", str(out)]
    cmd += ["--controllers", "ftadp,pi", "--seeds", "0,1"]
    cmd += ["trainer.t_final=0.2", "logger=none", "trainer.figures=false"]
    cmd += ["trainer.value_check.samples=0"]
    env = {**os.environ, "FTADP_CACHE": str(tmp_path / "cache")}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    md = (out / "comparison.md").read_text()
    rows = [line for line in md.splitlines()[2:] if line.startswith("|")]
    assert [r.split("|")[1].strip() for r in rows] == ["ftadp", "pi"]
    assert (out / "comparison.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the table's mean is the mean over the two seeds' metrics.json
    import yaml

    vals = []
    for f in out.rglob("metrics.json"):
        ov = yaml.safe_load((f.parent / ".hydra" / "overrides.yaml").read_text())
        if "controller=pi" in ov:
            vals.append(json.loads(f.read_text())["rms_error_tail"])
    assert len(vals) == 2
    cell = rows[1].split("|")[3].strip()
    assert cell.startswith(f"{np.mean(vals):.4g} ± ")
    # every job is measured by the same cost and has its seed's J*, computed once per seed
    gaps = {}
    for f in out.rglob("metrics.json"):
        m = json.loads(f.read_text())
        ov = yaml.safe_load((f.parent / ".hydra" / "overrides.yaml").read_text())
        seed = [o for o in ov if o.startswith("trainer.seed=")][0]
        assert m["optimal_cost"] > 0 and m["cost"] >= m["optimal_cost"] * (1 - 1e-3), m
        j_star = m["optimal_cost"]
        assert m["optimality_gap"] == pytest.approx((m["cost"] - j_star) / j_star)
        gaps.setdefault(seed, set()).add(m["optimal_cost"])
    assert all(len(v) == 1 for v in gaps.values()) and len(gaps) == 2
    assert len(list((tmp_path / "cache" / "optimum").glob("*.json"))) == 2
    assert "optimality_gap" in md.splitlines()[0]


def test_lqr_init_needs_a_quadratic_basis():
    from ftadp_torch.config import ConfigError

    cfg = validate(_compose("controller=asymptotic_l1zero", "basis@critic_basis=rbf"))
    with pytest.raises(ConfigError, match=r"controller\.critic_init\.init"):
        build(cfg)


def test_comparison_refuses_bad_jobs(capsys):
    from ftadp_torch.compare import main

    with pytest.raises(SystemExit) as e:  # refused before any job runs
        main(["--jobs", "0", "--out", "/nonexistent/cmp"])
    assert e.value.code == 2 and "--jobs" in capsys.readouterr().err


def test_a_comparison_whose_every_job_was_refused_says_why(tmp_path, capsys):
    """A sweep whose jobs were all refused or failed (their ``metrics.json`` as the
    trainer writes them) has nothing to tabulate: ``ftadp-compare`` and ``ftadp-table``
    exit 2 with each reason once (sorted), not with a missing metric or a table of
    job counts."""
    from ftadp_torch.compare import main

    bad = "config error: controller.eps=-1.0: must be in (0, inf]"
    for i, (status, reason) in enumerate([("refused", bad), ("refused", bad),
                                          ("failed", "RuntimeError: boom")]):  # fmt: skip
        (tmp_path / str(i)).mkdir()
        (tmp_path / str(i) / "metrics.json").write_text(
            json.dumps({"status": status, "reason": reason})
        )
    with pytest.raises(SystemExit) as e:
        main(["--table-only", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert f"every job of the sweep (3) was refused or failed: RuntimeError: boom; {bad}" in err
    assert err.count(bad) == 1
    from ftadp_torch.sweep import main as table  # ftadp-table, the same check

    with pytest.raises(SystemExit) as e:
        table([str(tmp_path)])
    assert e.value.code == 2 and "every job of the sweep (3) was refused" in capsys.readouterr().err


@pytest.mark.parametrize("experiment", ["compare", "compare_tracking"])
def test_comparison_end_to_end(tmp_path, capsys, experiment):
    """``ftadp-compare`` runs its sweep (two controllers, one seed, short runs) and
    writes the table, the CSV and the figure; on the paper's weights and on the default
    run's (where the baseline leaves the learning controller's initial weights)."""
    from ftadp_torch.compare import main

    out = tmp_path / "cmp"
    main(["--out", str(out), "--experiment", experiment, "--controllers", "ftadp,pi",
          "--seeds", "0", "trainer.t_final=0.2", "trainer.value_check.samples=0",
          "trainer.optimum.enabled=false", "logger=none", "trainer.figures=false"])  # fmt: skip
    md = (out / "comparison.md").read_text()
    first = [line.split("|")[1].strip() for line in md.splitlines() if line.startswith("|")]
    assert first[0] == "controller" and sorted(c for c in first[1:] if "-" not in c) == [
        "ftadp",
        "pi",
    ]
    assert (out / "comparison.csv").exists()
    assert (out / "comparison.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    jobs = [json.loads(p.read_text()) for p in out.glob("*/metrics.json")]
    assert len(jobs) == 2 and all(math.isfinite(m["cost"]) for m in jobs)  # one cost for all


@pytest.mark.parametrize(
    "controller", ["ftadp", "asymptotic", "asymptotic_l1zero", "undelayed", "pi", "lqr", "nmpc"]
)
def test_every_controller_is_what_the_trainer_reads(controller):
    """Each controller config builds a controller with every member the trainer reads
    (ftadp_torch.protocols); the learning ones also the members of their measures."""
    from ftadp_torch.protocols import LearningController, TrainedController

    ctrl = build(validate(_compose(f"controller={controller}", "experiment=paper"))).controller
    assert isinstance(ctrl, TrainedController), controller
    learns = ctrl.critic is not None
    assert isinstance(ctrl, LearningController) == learns, controller
