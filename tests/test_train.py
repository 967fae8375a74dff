"""End-to-end: the real Hydra entry point into temporary directories (:func:`ftadp_train`),
and what it runs in this process (:func:`train_here`) where the subject is the run, not the
command line."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

from ftadp_torch.build import build
from ftadp_torch.config import validate

CONF = Path(__file__).resolve().parent.parent / "conf"
EXE = [sys.executable, "-m", "ftadp_torch.cli"]
PAPER = "experiment=paper"


def _with_defaults(overrides) -> list[str]:
    """The tests' defaults before ``overrides``: no progress bar, the Monte Carlo value
    check off unless the overrides set it (its rollouts take longer than most of these
    runs), and the experiment ``paper`` (Q1 = I, the basis on [z, z_delayed]: the settings
    these tests of the machinery were written for) unless they name one."""
    extra = ["trainer.progress=false"]
    if not any("value_check" in o for o in overrides):
        extra.append("trainer.value_check.samples=0")
    if not any(o.startswith("experiment=") for o in overrides):
        extra.append(PAPER)
    return [*extra, *overrides]


def ftadp_train(run_dir: Path, *overrides: str, check: bool = True, **kw):
    """``ftadp-train`` into ``run_dir`` with the tests' defaults (:func:`_with_defaults`)."""
    cmd = EXE + [f"hydra.run.dir={run_dir}", *_with_defaults(overrides)]
    proc = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


def train_here(run_dir: Path, *overrides: str) -> dict:
    """What :func:`ftadp_train` runs, in this process (no interpreter start, no imports:
    for the tests of what a run does, not of the command line): the config composed with
    the same defaults, :func:`~ftadp_torch.train.train` writing into ``run_dir``; returns
    the metrics.  A bad value raises its :class:`~ftadp_torch.config.ConfigError`."""
    from ftadp_torch.train import train

    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("config", [*_with_defaults(overrides), f"+run_dir={run_dir}"])
    train(cfg)
    return read_metrics(run_dir)


def read_metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def tb_scalars(run_dir: Path) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return acc


def test_short_run_outputs(tmp_path):
    run = tmp_path / "run"
    ftadp_train(
        run,
        "trainer.t_final=0.3",
        "trainer.batch_size=3",
        "trainer.x0_spread=0.1",
        "logger.histograms_every=100",
    )
    m = read_metrics(run)
    for key in (
        "rms_error_tail",
        "max_error_tail",
        "settling_time",
        "control_energy",
        "max_abs_u",
        "eps",
        "kappa",
        "wall_time_s",
        "steps_per_s",
        "robot_steps_per_s",
        "status",
        "critic_weights",
        "actor_weights",
        "per_robot",
    ):
        assert key in m, key
    assert m["status"] == "ok" and m["batch_size"] == 3
    assert set(m["settling_time"]) == {"0.1", "0.05", "0.02", "0.01"}
    assert len(m["critic_weights"]) == 3 and len(m["per_robot"]["rms_error_tail"]) == 3
    assert m["robot_steps_per_s"] == pytest.approx(3 * m["steps_per_s"])
    assert m["rms_error_tail"] == pytest.approx(np.mean(m["per_robot"]["rms_error_tail"]))
    acc = tb_scalars(run)
    tags = acc.Tags()["scalars"]
    for prefix in ("tracking/", "control/", "critic/", "actor/", "lyapunov/"):
        assert any(t.startswith(prefix) for t in tags), (prefix, tags)
    assert "tracking/error_norm_std" in tags  # the spread over robots
    err = acc.Scalars("tracking/error_norm")
    assert [e.step for e in err] == [100, 200, 300]
    assert any(t.startswith("figures/") for t in acc.Tags()["images"])
    assert acc.Tags()["histograms"]
    for name in ("fig3_states", "fig4_errors", "fig5_actor", "fig6_critic", "fig7_path"):
        png = run / "figures" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    traj = np.load(run / "trajectory.npz")
    assert traj["t"].shape == (31,) and traj["err"].shape == (31, 3)
    assert (run / "checkpoint.pt").exists() and (run / ".hydra" / "config.yaml").exists()
    # the redraw command
    for png in (run / "figures").glob("*.png"):
        png.unlink()
    subprocess.run(
        [sys.executable, "-m", "ftadp_torch.plots", str(run)], check=True, capture_output=True
    )
    assert (run / "figures" / "fig7_path.png").exists()


def groups():
    out = []
    for group in ("system", "reference", "basis", "controller", "trainer", "logger", "experiment"):
        for f in sorted((CONF / group).glob("*.yaml")):
            out.append((group, f.stem))
    return out


@pytest.mark.parametrize("group,option", groups())
def test_every_config_composes_and_builds(group, option):
    key = {"basis": "basis@critic_basis"}.get(group, group)
    overrides = [f"{key}={option}"]
    if group != "experiment":  # the default experiment's LQR initial weights need a
        overrides.append(PAPER)  # quadratic basis and an ADP controller
    if group == "system" and option != "wmr":
        overrides += ["reference=constant", "critic_basis.inputs=[z]", "controller.l1=1.0"]
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    cfg.trainer.t_final = 0.1 if cfg.trainer.dt <= 0.001 else 1.0
    vcfg = validate(cfg)
    run = build(vcfg)
    assert run.sim.x.shape[0] == cfg.trainer.batch_size
    assert isinstance(instantiate(cfg.reference)(0.0), torch.Tensor)
    OmegaConf.to_yaml(cfg)


def test_slurm_launcher_config_composes():
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=["hydra/launcher=slurm"], return_hydra_config=True)
    launcher = cfg.hydra.launcher
    assert "submitit" in launcher._target_.lower() and launcher.timeout_min == 60


@pytest.mark.parametrize(
    "override,key",
    [
        ("controller.b=0.3", "controller.b"),
        ("controller.eps=0", "controller.eps"),
        ("trainer.dt=-1", "trainer.dt"),
        ("system.delay=-0.5", "system.delay"),
        ("trainer.device=cuda:7", "trainer.device"),
        ("controller.R=[[1,0.5],[0.5,1]]", "controller.R"),
        ("+controller.bogus=1", "controller"),
        ("trainer.compile_min_steps=-1", "trainer.compile_min_steps"),
        ("trainer.episodes=0", "trainer.episodes"),
        ("trainer.episode_spread=-0.1", "trainer.episode_spread"),
        ("trainer.episode_spread=0.1", "trainer.episode_spread"),  # with one episode
        ("trainer.improve_every=-1", "trainer.improve_every"),
        ("trainer.improve_every=1", "trainer.improve_every"),  # with one episode
        (
            "trainer.improve_every=1 trainer.episodes=2 +basis@actor_basis=rbf",
            "trainer.improve_every",
        ),
        ("trainer.improve_by=greedy", "trainer.improve_by"),
        ("trainer.improve_by=off_policy", "trainer.improve_by"),  # no improve_every
        (
            "trainer.improve_by=off_policy trainer.improve_every=1 trainer.episodes=2",
            "trainer.improve_by",  # record_every 10: no IRL windows
        ),
        (
            "trainer.improve_by=off_policy trainer.improve_every=1 trainer.episodes=2 "
            "trainer.record_every=1 controller.delay_estimate=0.5005",
            "trainer.improve_by",  # t1hat off the dt grid
        ),
        ("trainer.episode_probing=fresh", "trainer.episode_probing"),
        ("trainer.improve_shared=true", "trainer.improve_shared"),  # improve_by critic
        ("trainer.improve_step=0.5", "trainer.improve_step"),  # no improve_every
        (
            "trainer.episodes=3 trainer.improve_every=1 trainer.improve_step=0",
            "trainer.improve_step",  # (0, 1]
        ),
        ("trainer.episode_guard=5", "trainer.episode_guard"),  # improve_by critic
        ("trainer.improve_search=[1.0]", "trainer.improve_search"),  # no improve_every
        (
            "trainer.episodes=2 trainer.improve_every=1 trainer.improve_search=[0.5,1.0]",
            "trainer.improve_search",  # not decreasing
        ),
        (
            "trainer.episodes=2 trainer.improve_every=1 trainer.improve_search=[1.5]",
            "trainer.improve_search",  # (0, 1]
        ),
        (
            "trainer.episodes=2 trainer.improve_every=1 trainer.improve_search=[1.0] "
            "trainer.batch_size=2",
            "trainer.improve_search",  # a policy per robot
        ),
        (
            "trainer.improve_by=off_policy trainer.improve_every=1 trainer.episodes=2 "
            "trainer.record_every=1 trainer.episode_guard=0.5",
            "trainer.episode_guard",  # [1, inf)
        ),
        ("trainer.episode_memory=1", "trainer.episode_memory"),  # no policy iteration
        (
            "trainer.improve_by=off_policy trainer.improve_every=1 trainer.episodes=2 "
            "trainer.record_every=1 trainer.episode_memory=-1",
            "trainer.episode_memory",  # an integer >= 0
        ),
        (
            "experiment=paper trainer.improve_shared=true trainer.improve_by=off_policy "
            "trainer.improve_every=1 trainer.episodes=2 trainer.record_every=1 "
            "trainer.batch_size=2",
            "trainer.improve_shared",  # U(0, 1) initial weights: a policy per robot
        ),
        ("trainer.improve_iterations=2", "trainer.improve_iterations"),  # no iteration
        (
            "trainer.improve_by=off_policy trainer.improve_every=1 trainer.episodes=2 "
            "trainer.record_every=1 trainer.improve_iterations=0",
            "trainer.improve_iterations",  # an integer >= 1
        ),
        (
            "trainer.improve_every=1 trainer.episodes=2 trainer.improve_iterations=2",
            "trainer.improve_iterations",  # the off-policy step's
        ),
        (
            "trainer.improve_by=off_policy trainer.improve_every=1 trainer.episodes=2 "
            "trainer.record_every=1 trainer.improve_iterations=2 trainer.improve_search=[1.0]",
            "trainer.improve_iterations",  # not with the line search
        ),
        (
            "trainer.improve_by=off_policy trainer.improve_every=1 trainer.episodes=2 "
            "trainer.record_every=1 trainer.improve_tol=0.01",
            "trainer.improve_tol",  # only with improve_iterations > 1
        ),
        (
            "trainer.improve_by=off_policy trainer.improve_every=1 trainer.episodes=2 "
            "trainer.record_every=1 trainer.improve_iterations=2 trainer.improve_tol=-1",
            "trainer.improve_tol",  # >= 0
        ),
        (
            "trainer.improve_by=off_policy trainer.improve_every=1 trainer.episodes=2 "
            "trainer.record_every=1 trainer.improve_shrink=1",
            "trainer.improve_shrink",  # true or false
        ),
        (
            "trainer.improve_by=off_policy trainer.improve_every=1 trainer.episodes=2 "
            "trainer.record_every=1 trainer.improve_shrink=true",
            "trainer.improve_shrink",  # one robot: no halves
        ),
        (
            "experiment=policy_iteration_shared trainer.improve_shrink=true "
            "trainer.improve_search=[1.0]",
            "trainer.improve_shrink",  # not with the line search
        ),
        ("trainer.reference_spread=-1.0", "trainer.reference_spread"),  # >= 0
        ("trainer.reference_spread=10.0", "trainer.reference_spread"),  # one robot
        (
            "trainer.reference_spread=10.0 trainer.batch_size=2 reference=constant",
            "trainer.reference_spread",  # a moving reference in closed form
        ),
        (
            "trainer.reference_spread=10.0 trainer.batch_size=2 controller=lqr",
            "trainer.reference_spread",  # the learning controller
        ),
        # checked by the controller's constructor, named by the build
        ("controller.replay.keep=newest", "controller.replay.keep"),
        ("controller.n_lkf=0", "controller.n_lkf"),
        ("controller.window=0.0015", "controller.window"),
        ("controller.ft_value=true controller.replay.size=5", "controller.ft_value"),
        (
            "experiment=paper basis@critic_basis=rbf +critic_basis.z_factor=true",
            "critic_basis.z_factor",
        ),  # an option of the polynomial basis  # fmt: skip
        (
            "experiment=paper basis@critic_basis=rbf +critic_basis.level=true",
            "critic_basis.level",
        ),  # an option of the polynomial basis  # fmt: skip
        ("critic_basis.level=2", "critic_basis.level"),  # true or false
        ("critic_basis.z_factor=yes", "critic_basis.z_factor"),  # true or false
        ("critic_basis.nuisance=3", "critic_basis.nuisance"),  # true or false
        ("critic_basis.nuisance=true", "critic_basis.nuisance"),  # needs the off-policy solve
        (
            "experiment=policy_iteration_shared_cubic_nuisance learning=true",
            "critic_basis.nuisance",
        ),  # the critic law would move the value's zeros  # fmt: skip
        (
            "experiment=policy_iteration_shared_cubic_nuisance critic_basis.z_factor=true",
            "critic_basis.nuisance",
        ),  # z_factor drops those monomials  # fmt: skip
        (
            "experiment=policy_iteration_shared +basis@actor_basis=polynomial "
            "actor_basis.nuisance=true",
            "actor_basis.nuisance",
        ),  # the critic's option  # fmt: skip
        ("trainer.class_optimum.elite=128", "trainer.class_optimum.elite"),
        ("trainer.class_optimum.population=1", "trainer.class_optimum.population"),
        ("trainer.class_optimum.generations=2.5", "trainer.class_optimum.generations"),
        # the loops (on two robots, as trainer.shards needs)
        ("trainer.backend=fused controller.extrapolation.points=4", "trainer.backend"),
        ("trainer.backend=compiled trainer.compile_chunk=3", "trainer.compile_chunk"),
        ("trainer.backend=jit", "trainer.backend"),
        ("trainer.shards=0 trainer.batch_size=2", "trainer.shards"),
        ("trainer.shards=2 trainer.batch_size=2", "trainer.shards"),  # not the compiled loop
        ("trainer.backend=compiled trainer.shards=3 trainer.batch_size=2", "trainer.shards"),
    ],
)
def test_bad_value_is_a_one_line_config_error(tmp_path, override, key):
    """Each bad value stops :func:`~ftadp_torch.train.train` (what ``ftadp-train`` runs)
    with a :class:`~ftadp_torch.config.ConfigError` of one line naming the key, before
    the run writes anything; the command line turns that error into its one line and
    exit 2 (:func:`test_bad_value_is_one_line_exit_2`, a process per case)."""
    from ftadp_torch.config import ConfigError
    from ftadp_torch.train import train

    run = tmp_path / "bad"
    extra = [] if any(o.startswith("experiment=") for o in override.split()) else [PAPER]
    overrides = [*extra, *override.split(), "trainer.t_final=0.1", "trainer.progress=false"]
    overrides += ["trainer.value_check.samples=0", f"+run_dir={run}"]
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    with pytest.raises(ConfigError) as err:
        train(cfg)
    assert "\n" not in str(err.value) and key in str(err.value), str(err.value)
    assert not (run / "metrics.json").exists()


@pytest.mark.parametrize(
    "override,key",
    [
        ("controller.b=0.3", "controller.b"),  # the config's check
        ("+controller.bogus=1", "controller"),  # the schema
        ("controller.n_lkf=0", "controller.n_lkf"),  # the controller's constructor
        ("trainer.class_optimum.elite=128", "trainer.class_optimum.elite"),
    ],
)
def test_bad_value_is_one_line_exit_2(tmp_path, override, key):
    proc = ftadp_train(tmp_path / "bad", *override.split(), "trainer.t_final=0.1", check=False)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and key in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "bad" / "metrics.json").exists()


def test_finite_time_beats_asymptotic(tmp_path):
    out = {}
    for b in ("0.75", "1.0"):
        run = tmp_path / f"b{b}"
        train_here(
            run, f"controller.b={b}", "trainer.t_final=3.0", "logger=none", "trainer.figures=false"
        )
        out[b] = read_metrics(run)
    ft, asym = out["0.75"], out["1.0"]
    assert ft["rms_error_tail"] < 0.2 * asym["rms_error_tail"]
    assert ft["settling_time"]["0.05"] <= asym["settling_time"]["0.05"]
    assert ft["settling_time"]["0.02"] is not None
    assert asym["settling_time"]["0.02"] is None or (
        ft["settling_time"]["0.02"] < asym["settling_time"]["0.02"]
    )
    assert ft["u_below_eps"] and asym["u_below_eps"]


def test_interrupt_and_resume_equal_an_uninterrupted_run(tmp_path):
    args = [
        "trainer.t_final=2.0",
        "trainer.checkpoint_every=100",
        "logger=none",
        "trainer.figures=false",
        "trainer.batch_size=2",
        "trainer.x0_spread=0.2",
    ]
    full = tmp_path / "full"
    ftadp_train(full, *args)
    part = tmp_path / "part"
    cmd = EXE + [f"hydra.run.dir={part}", "trainer.progress=false", *args]
    cmd += [PAPER, "trainer.value_check.samples=0"]  # as ftadp_train has them
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (part / "checkpoint.pt").exists() and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert read_metrics(part)["status"] == "interrupted"
    ftadp_train(tmp_path / "resumed-cfg", *args, f"trainer.resume={part}")
    a, b = read_metrics(full), read_metrics(part)
    assert b["status"] == "ok"
    assert a["critic_weights"] == b["critic_weights"]  # bitwise on the CPU
    assert a["actor_weights"] == b["actor_weights"]
    for key in (
        "rms_error_tail",
        "max_error_tail",
        "settling_time",
        "control_energy",
        "max_abs_u",
        "per_robot",
    ):
        assert a[key] == b[key], key
    ta, tb = np.load(full / "trajectory.npz"), np.load(part / "trajectory.npz")
    assert np.array_equal(ta["x"], tb["x"]) and np.array_equal(ta["err"], tb["err"])


def test_same_seed_same_metrics(tmp_path):
    args = ["trainer.t_final=0.2", "logger=none", "trainer.figures=false"]
    ftadp_train(tmp_path / "a", *args)
    ftadp_train(tmp_path / "b", *args)
    a, b = read_metrics(tmp_path / "a"), read_metrics(tmp_path / "b")
    for m in (a, b):
        for key in ("wall_time_s", "steps_per_s", "robot_steps_per_s", "warmup_s", "ms_per_step"):
            m.pop(key)
    assert a == b


def _errors(w, w_star):
    w, w_star = np.asarray(w, dtype=float), np.asarray(w_star, dtype=float)
    return np.linalg.norm(w - w_star) / np.linalg.norm(w_star), np.abs(w - w_star).max()


@pytest.mark.slow
def test_lqr_check_through_the_command_line(tmp_path):
    """SPEC section 9 on x' = [[0, 1], [-1, -2]] x + [0, 1]' u, Q = I, R = 1, chi = 0,
    kappa = 1: the Riccati solution, by hand, is P11 = sqrt 2, P12 = P22 = sqrt 2 - 1,
    so the weights of [z1^2, z1 z2, z2^2] are [sqrt 2, 2 (sqrt 2 - 1), sqrt 2 - 1].

    The limit: the error is the discretisation's, second order in dt (7.53e-5 at 10 ms,
    2.02e-5 at 5 ms: a ratio of 3.73), of the size of the trapezoid rule's on the reward's
    fastest term over each window: the closed loop's eigenvalues are -1 and -sqrt 2, the
    reward's fastest rate s = 2 sqrt 2 /s, and (s dt)^2 / 12 = 6.7e-5 at dt = 10 ms.
    Twice that, 1.33e-4, holds the measured error and fails a slip of the weight order,
    kappa or the chi/2 shift (each an O(1) change)."""
    run = tmp_path / "lqr"
    ftadp_train(run, "experiment=lqr_check", "logger=none", "trainer.figures=false")
    m = read_metrics(run)
    r2 = math.sqrt(2)
    w_star = [r2, 2 * (r2 - 1), r2 - 1]
    assert m["optimum"]["optimal_weights"] == pytest.approx(w_star, rel=1e-12)
    limit = 2 * (2 * r2 * 0.01) ** 2 / 12
    for name in ("critic", "actor"):
        rel, worst = _errors(m[f"{name}_weights"][0], w_star)
        assert m["optimum"][f"{name}_rel_error"][0] == pytest.approx(rel, rel=1e-9)
        assert m["optimum"][f"{name}_max_abs_error"][0] == pytest.approx(worst, rel=1e-9)
        assert rel < limit, (name, rel, limit)


def test_the_riccati_optimum_has_the_discount_shift_and_kappa():
    """``check.optimum: riccati`` on a scalar plant x' = a x + b u with chi > 0 and the
    derived kappa: the discounted Riccati equation ``2 (a - chi/2) p - b^2 p^2 / r + q =
    0`` has ``p = r (a_s + sqrt(a_s^2 + b^2 q / r)) / b^2``, ``a_s = a - chi/2``; the
    weight of z^2 is ``kappa p`` with ``kappa = 1 - e^{-chi t0}``."""
    from ftadp_torch.run_metrics import known_optimum

    a, b, q, r, chi, t0 = 0.5, 2.0, 3.0, 0.5, 0.4, 10.0
    over = ["experiment=lqr_check", "system.A=[[0.5]]", "system.B=[[2.0]]",
            "trainer.x0=[1.0]", "reference.value=[0.0]", f"controller.Q={q}", f"controller.R={r}",
            f"controller.chi={chi}", "controller.kappa=null", f"controller.t0={t0}"]  # fmt: skip
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = validate(compose("config", over))
    ctrl = build(cfg).controller
    a_s = a - chi / 2
    p = r * (a_s + math.sqrt(a_s * a_s + b * b * q / r)) / (b * b)
    kappa = 1 - math.exp(-chi * t0)
    assert known_optimum(cfg, ctrl) == pytest.approx([kappa * p], rel=1e-12)


@pytest.mark.slow
def test_vamvoudakis2010_through_the_command_line(tmp_path):
    """Vamvoudakis and Lewis (2010): V* = x1^2/2 + x2^2, the weights [0.5, 0, 1]; the
    critic's value at x0 = [1, -1] against V*(x0) = 1.5 (CasADi's J* of the run's own
    cost, eps = 100, over 20 s from x0: 1.50006, so the saturation barely moves it).

    The measured error, 2.6e-3, is a bias of the probing, not of the discretisation
    (2.56e-3 at dt = 10 ms, 2.37e-3 at 5 ms; 2.2e-4 with the probing amplitude 0.3
    instead of 1.5; the same after 300 s, the weights settled to 9e-8): not derived, so
    the limit, 5e-3, is twice it, a guard against a regression (a slip of the weight
    order or of kappa moves the weights by O(1)), not a bound from the maths."""
    run = tmp_path / "vl"
    ftadp_train(run, "experiment=vamvoudakis2010", "logger=none", "trainer.figures=false")
    m = read_metrics(run)
    w_star = [0.5, 0.0, 1.0]
    assert m["optimum"]["optimal_weights"] == w_star
    for name in ("critic", "actor"):
        w = m[f"{name}_weights"][0]
        rel, worst = _errors(w, w_star)
        assert m["optimum"][f"{name}_max_abs_error"][0] == pytest.approx(worst, rel=1e-9)
        assert worst < 5e-3, (name, worst)
    w = m["critic_weights"][0]
    value = w[0] * 1.0 + w[1] * (1.0 * -1.0) + w[2] * 1.0  # phi(x0) = [1, -1, 1]
    assert abs(value - 1.5) / 1.5 < 5e-3


def test_joblib_multirun_and_table(tmp_path):
    sweep = tmp_path / "sweep"
    cmd = EXE + [
        "-m",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        f"hydra.sweep.dir={sweep}",
        "trainer.progress=false",
        "logger=none",
        "trainer.figures=false",
        "trainer.t_final=0.1",
        "trainer.value_check.samples=0",
        PAPER,
        "system.delay=0.0,0.5",
        "trainer.seed=0,1",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert len(list(sweep.rglob("metrics.json"))) == 4
    out = subprocess.run(
        [sys.executable, "-m", "ftadp_torch.sweep", str(sweep)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    lines = [ln for ln in out.splitlines() if ln.startswith("| ")]
    assert lines[0].startswith("| system.delay | jobs | rms_error_tail")
    assert len(lines) == 3 and all("| 2 |" in ln for ln in lines[1:])
    from ftadp_torch.sweep import tabulate

    rows = tabulate(sweep)
    per = [
        json.loads(f.read_text())["rms_error_tail"]
        for f in sorted(sweep.rglob("metrics.json"))
        if "system.delay=0.5" in (f.parent / ".hydra" / "overrides.yaml").read_text()
    ]
    mu = rows[1][2]["rms_error_tail"][0]
    assert mu == pytest.approx(np.mean(per))
    assert (sweep / "summary.csv").exists() and (sweep / "summary.md").exists()


# an unstable scalar plant x' = 5 x + u with |u| < eps = 1: from |x0| > eps/5 = 0.2 no
# input holds it, from |x0| well below it the LQR-initialised policy does; with seed 0
# and x0_spread 0.3 robot 0 starts at 0.282 and robot 1 at 0.125 (learning off)
ONE_OF_TWO = [
    "experiment=lqr_check", "system.A=[[5.0]]", "system.B=[[1.0]]", "reference.value=[0.0]",
    "trainer.x0=[0.0]", "trainer.x0_spread=0.3", "trainer.batch_size=2", "controller.eps=1.0",
    "controller.probing.amplitude=0.0", "controller.replay.size=0", "learning=false",
    "trainer.t_final=4.0", "trainer.log_every=10", "trainer.seed=0", "logger=none",
    "trainer.figures=false", "trainer.backend=eager",  # (asks for a signal at every step)
]  # fmt: skip


def test_one_robot_of_two_blows_up_at_the_default_threshold(tmp_path):
    """A real divergence at the default threshold (1e6): the run is partially_diverged,
    the diverged robot is out of the means, and its diverged_at is where x crosses 1e6:
    with |u| <= 1 held against it, x(t) lies between x0 e^{5t} (u = 0) and
    0.2 + (x0 - 0.2) e^{5t} (u = -1), so the crossing is between ln(1e6/x0)/5 and
    ln((1e6 - 0.2)/(x0 - 0.2))/5, and the guard sees it at the next check (every 0.1 s).
    An interrupted and resumed run that crosses it keeps all of this, bit for bit."""
    full = tmp_path / "full"
    train_here(full, *ONE_OF_TWO)
    m = read_metrics(full)
    assert m["status"] == "partially_diverged" and m["n_diverged"] == 1
    x0 = float(np.load(full / "trajectory.npz")["x"][0, 0, 0])
    assert 0.25 < x0 < 0.3  # robot 0, the one that cannot be held
    lo, hi = math.log(1e6 / x0) / 5, math.log((1e6 - 0.2) / (x0 - 0.2)) / 5
    t_div, ok = m["per_robot"]["diverged_at"]
    assert ok is None and lo <= t_div <= hi + 0.1 + 1e-9, (lo, t_div, hi)
    per = m["per_robot"]
    assert per["rms_error_tail"][0] > 1e6 and per["rms_error_tail"][1] < 1e-5
    for key in ("rms_error_tail", "max_error_tail", "control_energy", "max_abs_u"):
        assert m[key] == per[key][1], key  # the mean of the one robot left
    # the fused loop (auto) sees the same divergence in the same bracket
    train_here(tmp_path / "fused", *ONE_OF_TWO, "trainer.backend=auto")
    f = read_metrics(tmp_path / "fused")
    assert f["backend"] == "fused" and f["status"] == "partially_diverged"
    t_f = f["per_robot"]["diverged_at"][0]
    assert lo <= t_f <= hi + 0.1 + 1e-9 and f["per_robot"]["rms_error_tail"][1] < 1e-5
    # interrupted after the divergence (at t = 3.6 s: the loop asks for a signal at every
    # step of this plant's eager loop), then resumed: the same run
    import ftadp_torch.train as T

    class StopLater:
        reads = 0

        def __call__(self, signum, frame):
            pass

        @property
        def signal(self):
            StopLater.reads += 1
            return signal.SIGINT if StopLater.reads >= 360 else None

    part = tmp_path / "part"
    short = [*ONE_OF_TWO, "trainer.progress=false", "trainer.value_check.samples=0"]
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("config", [*short, f"+run_dir={part}"])
        again = compose("config", [*short, f"+run_dir={part}", f"trainer.resume={part}"])
    real = T._Stop
    T._Stop = StopLater
    try:
        with pytest.raises(SystemExit) as e:
            T.train(cfg)
    finally:
        T._Stop = real
    assert e.value.code == 130
    seen = read_metrics(part)
    assert seen["status"] == "interrupted"
    ckpt = torch.load(part / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 360 and float(ckpt["diverged_at"][0]) == t_div  # it holds it
    b = T.train(again)
    assert b["status"] == "partially_diverged"
    assert b["per_robot"] == m["per_robot"] and b["rms_error_tail"] == m["rms_error_tail"]


def test_all_diverged_exits_nonzero_and_keeps_the_good_checkpoint(tmp_path):
    run = tmp_path / "div"
    proc = ftadp_train(
        run,
        "trainer.t_final=0.3",
        "trainer.divergence_threshold=0.5",
        "trainer.checkpoint_every=50",
        "trainer.batch_size=2",
        "logger=none",
        "trainer.figures=false",
        check=False,
    )
    assert proc.returncode == 3, proc.stderr
    m = read_metrics(run)
    assert m["status"] == "diverged" and m["n_diverged"] == 2
    assert m["per_robot"]["diverged_at"] == [pytest.approx(0.1), pytest.approx(0.1)]
    ckpt = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ckpt["step"] == 50  # the last one written before the divergence


def test_finite_stats_equal_the_per_row_mean_and_std_of_the_finite_entries():
    from ftadp_torch.tblog import finite_stats as _finite_stats

    gen = torch.Generator().manual_seed(3)
    V = torch.randn(6, 9, dtype=torch.float64, generator=gen) * 3 + 1
    V[1, 2], V[1, 5], V[2, 0] = math.nan, math.inf, -math.inf
    V[3] = math.nan  # no finite entry
    V[4, 1:] = math.inf  # one finite entry
    mu, sd = _finite_stats(V)
    for i, row in enumerate(V):
        v = row[torch.isfinite(row)]
        if v.numel() == 0:
            assert math.isnan(mu[i]) and math.isnan(sd[i])
            continue
        # a sum of n terms in any order is within (n - 1) eps sum|terms| of the exact one;
        # two orders (here and torch's) differ by at most twice that; the deviations from
        # the mean carry the mean's error, the sum of their squares its own
        n, eps = v.numel(), torch.finfo(v.dtype).eps
        tol_mu = 2 * n * eps * float(v.abs().mean())
        assert abs(mu[i] - float(v.mean())) <= tol_mu
        want = float(v.std()) if n > 1 else 0.0
        assert abs(sd[i] - want) <= 2 * (tol_mu + n * eps * float(v.abs().max()))
    assert sd[4] == 0.0 and mu[4] == V[4, 0].item()


def test_a_sweep_survives_a_diverged_and_a_refused_job(tmp_path):
    """In ``-m`` a job whose robots all diverge, or whose value is refused, is recorded
    (its metrics.json with the status and the reason) and the others complete; alone,
    the same runs exit with 3 and 2."""
    sweep = tmp_path / "sweep"
    common = SHORT
    cmd = EXE + ["-m", f"hydra.sweep.dir={sweep}", *common,
                 "trainer.divergence_threshold=1e-3,1e6", "controller.b=0.3,0.75"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    status = {}
    for f in sweep.rglob("metrics.json"):
        ov = yaml.safe_load((f.parent / ".hydra" / "overrides.yaml").read_text())
        key = tuple(o for pre in ("trainer.div", "controller.b") for o in ov if o.startswith(pre))
        status[key] = json.loads(f.read_text())
    assert len(status) == 4
    by = status  # (threshold, b) -> metrics
    assert by[("trainer.divergence_threshold=1000000.0", "controller.b=0.75")]["status"] == "ok"
    assert by[("trainer.divergence_threshold=0.001", "controller.b=0.75")]["status"] == "diverged"
    for thr in ("0.001", "1000000.0"):
        m = by[(f"trainer.divergence_threshold={thr}", "controller.b=0.3")]
        assert m["status"] == "refused" and "controller.b" in m["reason"]
    alone = ftadp_train(tmp_path / "d", "trainer.divergence_threshold=1e-3", *common[:-1],
                        check=False)  # fmt: skip
    assert alone.returncode == 3


def _sweep_metrics(sweep: Path) -> dict:
    out = {}
    for f in sweep.rglob("metrics.json"):
        ov = yaml.safe_load((f.parent / ".hydra" / "overrides.yaml").read_text())
        out[tuple(ov)] = json.loads(f.read_text())
    return out


SHORT = ["trainer.progress=false", "logger=none", "trainer.figures=false",
         "trainer.t_final=0.1", "trainer.value_check.samples=0", PAPER]  # fmt: skip


def test_a_sweep_survives_a_failed_job(tmp_path):
    """A job that raises (not a bad value) is recorded as failed with the error and the
    sweep completes the others; alone, it raises (exit 1, the traceback)."""
    sweep = tmp_path / "sweep"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    ref = "reference._target_=ftadp_torch.systems.SinusoidReference,failing.FailingReference"
    cmd = EXE + ["-m", f"hydra.sweep.dir={sweep}", *SHORT, ref]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    jobs = _sweep_metrics(sweep)
    assert len(jobs) == 2
    (failed,) = [m for ov, m in jobs.items() if any("Failing" in o for o in ov)]
    (ok,) = [m for ov, m in jobs.items() if not any("Failing" in o for o in ov)]
    assert failed == {
        "status": "failed",
        "reason": "RuntimeError: the reference failed at t=0.051 s",
    }
    assert ok["status"] == "ok"
    alone = ftadp_train(
        tmp_path / "alone", "reference._target_=failing.FailingReference", *SHORT,
        check=False, env=env,
    )  # fmt: skip
    assert alone.returncode == 1 and "the reference failed" in alone.stderr


def test_threads_are_set_per_job_and_restored(tmp_path, monkeypatch):
    """trainer.num_threads (default 1 below 256 robots) holds during the run only: the
    next job of a sweep in the same process, or the caller, gets its own back, also when
    the run raises."""
    import ftadp_torch.train as T

    seen, real_build = [], T.build

    def spy(cfg):
        seen.append(torch.get_num_threads())
        return real_build(cfg)

    monkeypatch.setattr(T, "build", spy)
    monkeypatch.syspath_prepend(str(Path(__file__).parent))  # failing.FailingReference
    before = torch.get_num_threads()
    fail = ["reference._target_=failing.FailingReference", "+reference.t_fail=0.0"]
    runs = (([], 1, None), (["trainer.num_threads=2"], 2, None), (fail, 1, RuntimeError))
    try:
        for i, (over, threads, raises) in enumerate(runs):
            with initialize_config_dir(str(CONF), version_base="1.3"):
                cfg = compose("config", [*SHORT[1:], f"+run_dir={tmp_path / str(i)}", *over])
            torch.set_num_threads(3)
            if raises is None:
                T.train(cfg)
            else:
                with pytest.raises(raises):
                    T.train(cfg)
            assert seen[-1] == threads  # during the run
            assert torch.get_num_threads() == 3  # after it
    finally:
        torch.set_num_threads(before)


def test_optuna_sweeper_tunes_the_chosen_objective(tmp_path):
    """``hydra/sweeper=tune`` (conf/hydra/sweeper/tune.yaml): three trials of Optuna over
    b, l1 and the rates; each job returns trainer.objective and the study's best is the
    least of the jobs' values of that metric."""
    sweep = tmp_path / "tune"
    tune = ["-m", "hydra/sweeper=tune", "hydra.sweeper.n_trials=3", f"hydra.sweep.dir={sweep}"]
    cmd = EXE + [*tune, *SHORT, "trainer.objective=rms_error_tail"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    jobs = _sweep_metrics(sweep)
    assert len(jobs) == 3
    params = ("controller.b", "controller.l1", "controller.alpha_c", "controller.alpha_a")
    for ov in jobs:  # each trial sets the four tuned keys
        assert sorted(o.split("=")[0] for o in ov if o.startswith(params)) == sorted(params)
    result = yaml.safe_load((sweep / "optimization_results.yaml").read_text())
    values = [m["rms_error_tail"] for m in jobs.values()]
    assert result["best_value"] == pytest.approx(min(values), rel=1e-12)
    assert len(set(values)) == 3  # three different settings, not one run thrice
    assert set(result["best_params"]) == set(params)


def test_a_missing_plugin_is_one_line_naming_the_extra(monkeypatch):
    import importlib.util

    from ftadp_torch import cli

    assert cli.missing_plugin(["hydra/launcher=joblib", "hydra/sweeper=tune"]) is None
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name.startswith("hydra_plugins") else real(name, *a),
    )
    for arg in ("hydra/launcher=joblib", "hydra/launcher=slurm", "hydra/sweeper=tune"):
        msg = cli.missing_plugin(["trainer.seed=1", arg])
        assert msg == f"{arg} needs a Hydra plugin: pip install 'ftadp_torch[sweeps]'"
    assert cli.missing_plugin(["system.delay=0.5"]) is None


def test_tensorboard_hparams_at_the_start_and_the_custom_scalars(tmp_path):
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.plugins.custom_scalar import layout_pb2
    from tensorboard.plugins.hparams import plugin_data_pb2

    run = tmp_path / "run"
    ftadp_train(
        run,
        "trainer.t_final=0.2",
        "trainer.batch_size=2",
        "trainer.figures=false",
        "system.delay=0.25",
        "controller.l1=50.0",
        "+basis@actor_basis=rbf",
    )
    (events,) = run.glob("events.out.tfevents.*")
    order, start, end = [], None, False
    for ev in EventFileLoader(str(events)).Load():
        for v in ev.summary.value:
            order.append(v.tag)
            if v.tag == "_hparams_/session_start_info":
                start = plugin_data_pb2.HParamsPluginData.FromString(
                    v.metadata.plugin_data.content
                ).session_start_info
            end |= v.tag == "_hparams_/session_end_info"
    # written before the first scalar: a killed job is in the HParams view too
    assert order.index("_hparams_/session_start_info") < order.index("tracking/error_norm")
    assert end and "final/cost" in order
    hp = {
        k: (v.number_value if v.HasField("number_value") else v.string_value)
        for k, v in start.hparams.items()
    }
    # every override of the job, by its composed value, and the keys the sweeps vary
    assert hp["system.delay"] == 0.25 and hp["controller.l1"] == 50.0
    assert hp["basis@actor_basis"] == "rbf" and hp["actor_basis._target_"] == "RBFBasis"
    assert hp["experiment"] == "paper" and hp["trainer.batch_size"] == 2
    for key in ("controller.delay_estimate", "system.mass", "system.disturbance"):
        assert key in hp, key
    # the layout: each mean with its band, the band's edges mean -/+ the std
    acc = tb_scalars(run)
    (cfg_ev,) = acc.Tensors("custom_scalars__config__")
    lay = layout_pb2.Layout.FromString(cfg_ev.tensor_proto.string_val[0])
    charts = {c.title: c.margin.series[0] for cat in lay.category for c in cat.chart}
    s = charts["error_norm"]
    assert (s.value, s.lower, s.upper) == (
        "tracking/error_norm",
        "tracking/error_norm_lo",
        "tracking/error_norm_hi",
    )
    mean, std, lo, hi = (
        [e.value for e in acc.Scalars(f"tracking/error_norm{x}")]
        for x in ("", "_std", "_lo", "_hi")
    )
    np.testing.assert_allclose(lo, np.subtract(mean, std), rtol=1e-6)
    np.testing.assert_allclose(hi, np.add(mean, std), rtol=1e-6)


def test_a_float32_run_keeps_u_below_eps_and_follows_the_float64_run(tmp_path):
    """trainer.dtype=float32 end to end (the rest of the suite runs float64): every input
    below eps, and the realised cost within 1e-3 of the float64 run's.  The float32 sum of
    the cost over 1000 steps carries at most N eps32 = 6e-5 of rounding; the two
    trajectories also differ by what the sliding mode makes of rounding (measured: 1.1e-4
    in the cost, 7.6e-6 in the critic's weights)."""
    runs = {}
    for dtype in ("float32", "float64"):
        train_here(tmp_path / dtype, f"trainer.dtype={dtype}", "trainer.t_final=1.0",
                    "trainer.batch_size=2", "trainer.x0_spread=0.2", "logger=none",
                    "trainer.figures=false")  # fmt: skip
        runs[dtype] = read_metrics(tmp_path / dtype)
    a, b = runs["float32"], runs["float64"]
    assert a["status"] == "ok" and a["u_below_eps"] and a["max_abs_u_all"] < a["eps"]
    assert a["cost"] == pytest.approx(b["cost"], rel=1e-3)
    w32, w64 = np.array(a["critic_weights"]), np.array(b["critic_weights"])
    assert np.abs(w32 - w64).max() < 1e-4
    traj = np.load(tmp_path / "float32" / "trajectory.npz")
    assert traj["x"].dtype == np.float32


def test_auto_compiles_where_the_steps_pay_for_it():
    """``backend=auto`` compiles (on a CPU with a compiler) where the run's steps and its
    value check's reach ``trainer.compile_min_steps``: the default run (15000 + 30000
    steps) does, the same run without its value check (15000) does not, and neither does
    a run the fused loop cannot take."""
    from ftadp_torch.toolchain import compiler_missing
    from ftadp_torch.train import _backend, _compile_pays

    have = compiler_missing("cpu") is None
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = validate(compose("config"))
    run = build(cfg)
    assert _compile_pays(cfg, run.sim, run.steps) is have
    assert _compile_pays(cfg, run.sim, 30000 - 30000) is have  # the check alone: 30000
    cfg.trainer.value_check.samples = 0
    assert _compile_pays(cfg, run.sim, run.steps) is False
    cfg.trainer.compile_min_steps = 15000
    assert _compile_pays(cfg, run.sim, run.steps) is have
    assert _compile_pays(cfg, run.sim, run.steps - 1) is False
    cfg.controller.replay.size = 5  # the batch layout's compiled chunks
    replay = build(validate(cfg))
    loop, backend = _backend(cfg, replay.sim, replay.steps)
    assert backend == ("compiled" if have else "fused") and loop.layout == "batch"
    cfg.controller.replay.size = 0
    cfg.controller.extrapolation.points = 4  # not for the fused loop: eager, whatever the steps
    ex = build(validate(cfg))
    assert _backend(cfg, ex.sim, ex.steps) == (None, "eager")


def test_figure_image_is_the_saved_drawing(tmp_path):
    """The pixels TensorBoard gets are those of the saved PNG's drawing (not drawn again),
    equal to a new drawing at the same resolution; a figure never drawn is drawn."""
    import numpy as np

    from ftadp_torch.plots import figure_image, subplots

    def figure():
        fig, ax = subplots(figsize=(3, 2))
        ax.plot([0, 1, 2], [0, 1, 4], label="x")
        ax.legend()
        return fig

    fig = figure()
    fig.savefig(tmp_path / "a.png", dpi=110)
    img = figure_image(fig)
    assert img.shape == (220, 330, 3) and img.dtype == np.uint8
    other = figure()
    other.set_dpi(110)
    other.canvas.draw()
    assert np.array_equal(img, np.asarray(other.canvas.buffer_rgba())[..., :3])
    fresh = figure_image(figure())  # never drawn: drawn at the figure's dpi (100)
    assert fresh.shape == (200, 300, 3) and fresh.std() > 0


def test_episodes_restart_the_run_and_carry_the_weights(tmp_path):
    """``trainer.episodes=3`` (0.3 s each, the fused loop): the first episode costs what a
    run of one costs to the last digit (the same start); with learning off the three cost
    the same (the restart puts the run where a new one starts); with learning on the
    second costs what the loop itself gives when restarted with the first episode's
    weights (``FusedLoop.restart``, built here), not the first's; the curve is in
    metrics.json and TensorBoard (``episode/cost``); the outputs are the last episode's.
    What cannot run episodes says so before the run: a loop the fused step refuses, a
    resume, periodic checkpoints."""
    from ftadp_torch.config import ConfigError
    from ftadp_torch.fused import FusedLoop

    short = ["trainer.t_final=0.3", "trainer.backend=fused", "trainer.figures=false"]
    one = train_here(tmp_path / "one", *short)
    three = train_here(tmp_path / "three", *short, "trainer.episodes=3")
    off = train_here(tmp_path / "off", *short, "trainer.episodes=3", "learning=false")
    curve = three["episode_cost"]
    assert len(curve) == 3 and curve[0] == one["cost"] and curve[2] == three["cost"]
    assert curve[1] != curve[0]
    assert off["episode_cost"][0] == off["episode_cost"][1] == off["episode_cost"][2]
    steps = tb_scalars(tmp_path / "three").Scalars("episode/cost")
    assert [e.step for e in steps] == [0, 1, 2]
    assert math.isclose(steps[1].value, curve[1], rel_tol=1e-6)  # (stored as float32)
    traj = np.load(tmp_path / "three" / "trajectory.npz")
    assert traj["t"][0] == 0.0 and math.isclose(traj["t"][-1], 0.3)
    # the second episode by hand: the loop, its restart, the same accumulators
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = validate(compose("config", [PAPER, *short]))
    torch.manual_seed(int(cfg.trainer.seed))  # (as the trainer seeds the initial draw)
    run = build(cfg)
    loop = FusedLoop(run.sim)
    acc = torch.zeros(2, 1, dtype=torch.float64)
    max_u = torch.zeros(1, dtype=torch.float64)
    loop.advance(run.steps, acc, max_u)
    assert float(acc[1, 0]) == curve[0]
    loop.restart(torch.zeros(1, 2, dtype=torch.float64))  # the paper's x0: rest
    acc.zero_()
    loop.advance(run.steps, acc, max_u)
    assert math.isclose(float(acc[1, 0]), curve[1], rel_tol=1e-12)
    for extra, key in (
        (["trainer.backend=eager"], "trainer.episodes"),
        (["trainer.checkpoint_every=100"], "trainer.episodes"),
        ([f"trainer.resume={tmp_path / 'one'}"], "trainer.episodes"),
    ):
        with pytest.raises(ConfigError, match=key):
            train_here(tmp_path / "bad", *short, "trainer.episodes=2", *extra)


def test_policy_iterations_curves_are_in_tensorboard(tmp_path):
    """Policy iteration (``experiment=lqr_check``, three episodes of 2 s, two
    improvements, robot 0 starting off x0): each policy's cost (``policy/cost``, steps
    0-2; from x0 itself ``policy/cost_x0``), each policy's tail RMS of ``|z|`` on the same
    runs (``policy/rms_error_tail``, ``policy/rms_error_tail_x0``) and each improvement's
    move (``policy/move``, steps 1-2) in TensorBoard, as in metrics.json; the moves are
    not zero (the critic learned between the improvements); each policy's weights in
    ``policies.npz``."""
    train_here(
        tmp_path / "pi", "experiment=lqr_check", "trainer.episodes=3", "trainer.improve_every=1",
        "trainer.t_final=2", "controller.learn_actor=false", "controller.replay.size=0",
        "trainer.figures=false", "trainer.x0_spread=0.2",
    )  # fmt: skip
    m, tb = read_metrics(tmp_path / "pi"), tb_scalars(tmp_path / "pi")
    assert len(m["policy_cost"]) == len(m["policy_cost_x0"]) == 3 and len(m["policy_move"]) == 2
    assert all(v > 0 for v in m["policy_move"])
    # each policy's weights (policies.npz): the last is the actor's at the end, and the
    # moves between them are policy_move's
    w = np.load(tmp_path / "pi" / "policies.npz")["actor"]
    assert w.shape == (3, len(m["actor_weights"][0]))
    assert list(w[-1]) == m["actor_weights"][0]
    moves = np.linalg.norm(np.diff(w, axis=0), axis=1) / np.linalg.norm(w[:-1], axis=1)
    np.testing.assert_allclose(moves, m["policy_move"], rtol=1e-12)
    assert len(m["policy_rms_error_tail"]) == len(m["policy_rms_error_tail_x0"]) == 3
    tags = [("policy/move", "policy_move", 1)] + [
        (f"policy/{name}", f"policy_{name}", 0)
        for name in ("cost", "cost_x0", "rms_error_tail", "rms_error_tail_x0")
    ]
    for tag, key, first in tags:
        ev = tb.Scalars(tag)
        assert [e.step for e in ev] == list(range(first, first + len(m[key])))
        for e, v in zip(ev, m[key]):
            assert math.isclose(e.value, v, rel_tol=1e-6)  # (stored as float32)


def test_a_diverged_policy_iteration_keeps_its_policies(tmp_path):
    """A policy-iteration run that diverges (a divergence threshold below the start's
    |x0| = 1.41) still writes ``policies.npz``: the policies it had, here the initial
    one (the actor's LQR weights, as in metrics.json), and no moves."""
    with pytest.raises(SystemExit) as stop:  # (what ftadp-train exits with: 3)
        train_here(
            tmp_path / "dv", "experiment=lqr_check", "trainer.episodes=3",
            "trainer.improve_every=1", "trainer.t_final=2", "controller.learn_actor=false",
            "controller.replay.size=0", "trainer.divergence_threshold=0.5",
            "trainer.figures=false",
        )  # fmt: skip
    m = read_metrics(tmp_path / "dv")
    assert m["status"] == "diverged" and stop.value.code == 3, (m["status"], stop.value.code)
    w = np.load(tmp_path / "dv" / "policies.npz")["actor"]
    assert w.shape == (1, len(m["actor_weights"][0])) and list(w[0]) == m["actor_weights"][0]
    assert m["policy_move"] == []


def test_exploring_starts_move_the_middle_episodes_only(tmp_path):
    """``trainer.episode_spread=0.3`` with learning off (the policy fixed, so an episode's
    cost is a function of its start alone): the first and the last episode start at the
    run's x0 and cost what the run without spread costs, to the last digit; the middle
    one starts elsewhere and costs otherwise; the draw is seeded (a second run: the same
    curve)."""
    short = ["trainer.t_final=0.3", "trainer.backend=fused", "trainer.figures=false",
             "logger=none", "learning=false", "trainer.episodes=3"]  # fmt: skip
    plain, spread, again = (
        train_here(tmp_path / d, *short, *extra)["episode_cost"]
        for d, extra in (("plain", []), ("spread", ["trainer.episode_spread=0.3"]),
                         ("again", ["trainer.episode_spread=0.3"]))
    )  # fmt: skip
    assert spread[0] == plain[0] == spread[2] and spread[2] == plain[2]
    assert spread[1] != plain[1]
    assert again == spread


def test_the_z_factor_basis_keeps_the_default_runs_control():
    """``critic_basis.z_factor=true`` on the default run: the paper's Gamma keeps its 15
    quadratic monomials with a factor of ``z`` (of 36), the LQR initial weights are the
    full basis's on them (the others' are zero), and the control, which reads only the
    z-gradient, is the same over 0.3 s (past the first IRL windows, learning off) to
    rounding (the dropped monomials add exact zeros; the bound leaves room for a matrix
    product that sums 15 terms in another order than 36, measured here: equal bits)."""
    from hydra import compose, initialize_config_dir

    from ftadp_torch.build import build
    from ftadp_torch.config import validate

    runs = []
    for extra in ([], ["critic_basis.z_factor=true"]):
        with initialize_config_dir(str(CONF), version_base="1.3"):
            cfg = validate(compose("config", overrides=["learning=false", "logger=none", *extra]))
        runs.append(build(cfg))
    full, zf = (r.controller for r in runs)
    assert full.critic.n_features == 36 and zf.critic.n_features == 15
    pos = [full.critic.basis.monomials.index(c) for c in zf.critic.basis.monomials]
    torch.testing.assert_close(zf.critic.weight, full.critic.weight[:, pos], rtol=0, atol=0)
    dropped = [j for j in range(36) if j not in pos]
    assert torch.count_nonzero(full.actor.weight[:, dropped]) == 0
    with torch.no_grad():
        for _ in range(300):
            u_full, u_zf = runs[0].sim.step(), runs[1].sim.step()
            torch.testing.assert_close(u_zf, u_full, rtol=1e-12, atol=1e-12)


def test_a_trained_basis_trains_through_the_trainer(tmp_path):
    """The trainer runs the generic step in inference mode except where a basis is trained
    (its optimizer needs autograd, :meth:`FTADPController.set_basis_optimizer`): a short
    run with a trainable MLP critic basis ends with the basis moved and Adam's state
    stepped, a step for each of the critic's updates after the first window."""
    run = tmp_path / "mlp"
    basis = ("basis@critic_basis=mlp", "critic_basis.trainable=true")
    m = train_here(run, *basis, "trainer.t_final=0.2", "logger=none", "trainer.figures=false")
    assert m["status"] == "ok" and m["backend"] == "eager", m
    ckpt = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=True)
    steps = [float(s["step"]) for s in ckpt["basis_opt"]["state"].values()]
    assert steps and all(s >= 1 for s in steps), steps
