"""The lowest cost of the actor's policy class (:mod:`ftadp_torch.class_optimum`) against
the Riccati optimum, and its starting point against the run's own cost."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from scipy.linalg import solve_continuous_are

from ftadp_torch.class_optimum import search
from ftadp_torch.config import ConfigError, validate

CONF = Path(__file__).resolve().parents[1] / "conf"
A = np.array([[0.0, 1.0], [-1.0, -2.0]])
BM = np.array([[0.0], [1.0]])
# lqr_check's linear plant from x0 = [1, 0.5] (its own x0 = [1, -1] is an eigenvector of A
# on which the LQR's input is zero), 10 s, no probing or replay; the initial weights are
# the LQR of 10 Q1, a stabilising policy that is not the optimum
LINEAR = [
    "experiment=lqr_check",
    "controller.replay.size=0",
    "controller.probing.amplitude=0",
    "trainer.t_final=10",
    "trainer.x0=[1.0,0.5]",
    "trainer.backend=fused",
    "logger=none",
]


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return validate(compose("config", overrides=[*LINEAR, *overrides]))


def _riccati_weights() -> list[float]:
    P = solve_continuous_are(A, BM, np.eye(2), np.eye(1))
    return [float(P[0, 0]), float(2 * P[0, 1]), float(P[1, 1])]


def test_the_class_optimum_of_a_linear_plant_is_the_riccati_policy():
    """With ``l1 = 0`` and ``eps = 100`` the class is linear state feedback, which holds the
    LQR, the optimum over all policies: the search, started from the LQR of 10 Q1 (65 %
    dearer), reaches the realised cost of the Riccati weights. The sampled loop (the
    input held over each step of 0.01 s) has its own best gain, within a percent of the
    continuous one and of a lower cost, by a second-order amount: so the search ends at
    or below the Riccati weights' cost and above it less 1e-4 (measured 3.6e-6)."""
    w = _riccati_weights()
    init = f"{{init: {w}}}"
    ref = search(
        _cfg(f"controller.actor_init={init}", f"controller.critic_init={init}"),
        population=2,
        generations=1,
        elite=1,
    )
    J_P = ref.initial_cost
    res = search(_cfg(), population=32, generations=25, elite=6, seed=0)
    assert res.searched == [1, 2]  # x1^2 is unactuated (B = [0, 1]^T): not searched
    assert res.initial_cost > 1.5 * J_P
    assert J_P * (1 - 1e-4) <= res.cost <= J_P, (res.cost, J_P)
    assert res.history == sorted(res.history, reverse=True)  # the best so far
    np.testing.assert_allclose(res.weights[1:], w[1:], rtol=0.02)
    assert res.weights[0] == pytest.approx(12.3166, rel=1e-4)  # left at its initial value


def test_the_search_starts_at_the_run_cost(tmp_path):
    """The first candidate is the initial weights: its cost is the run's ``cost`` with
    learning off, to rounding (the same loop and accumulator), and the command writes
    ``class_optimum.json``."""
    from test_train import train_here

    run = tmp_path / "run"
    train_here(run, *LINEAR, "learning=false")
    want = json.loads((run / "metrics.json").read_text())["cost"]
    out = tmp_path / "co"
    main = "from ftadp_torch.cli import class_optimum_main; class_optimum_main()"
    cmd = [sys.executable, "-c", main, f"hydra.run.dir={out}", "trainer.progress=false"]
    sizes = ["population=4", "generations=2", "elite=2"]
    cmd += [*LINEAR, *(f"trainer.class_optimum.{s}" for s in sizes)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    got = json.loads((out / "class_optimum.json").read_text())
    assert got["initial_cost"] == pytest.approx(want, rel=1e-12)
    assert got["class_optimum"] <= got["initial_cost"]
    assert len(got["history"]) == 2 and len(got["weights"]) == 3
    # the same search after a run (trainer.class_optimum.enabled): its cost and the gap
    again = tmp_path / "again"
    train_here(again, *LINEAR, "learning=false", "trainer.class_optimum.enabled=true",
                *(f"trainer.class_optimum.{s}" for s in sizes))  # fmt: skip
    m = json.loads((again / "metrics.json").read_text())
    assert m["class_optimum"] == got["class_optimum"]
    assert m["class_gap"] == pytest.approx((want - got["class_optimum"]) / got["class_optimum"])


def test_the_search_names_a_bad_setting():
    with pytest.raises(ConfigError, match="trainer.class_optimum.elite"):
        search(_cfg(), population=4, elite=4)
    with pytest.raises(ConfigError, match="trainer.class_optimum.generations"):
        search(_cfg(), generations=1.5)
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        lqr = validate(compose("config", overrides=["experiment=paper", "controller=lqr"]))
    with pytest.raises(ConfigError, match="FT-ADP"):
        search(lqr)


@pytest.mark.compiler
def test_the_evaluator_compiles_where_the_trainers_rule_says_it_pays():
    """``trainer.backend=auto``: the evaluator compiles its loop where the steps it
    expects to run, its ``calls`` times the run's 1000 (10 s at 10 ms), reach
    ``trainer.compile_min_steps``, as the trainer compiles a run; else it steps eagerly.
    ``fused`` never compiles and ``compiled`` always does; a caller's verdict
    (``compile``, the trainer's for its run) overrides the rule."""
    from ftadp_torch.class_optimum import Population

    auto = _cfg("trainer.backend=auto", "trainer.compile_min_steps=3000")
    assert [Population(auto, 2, calls=k).loop.compile for k in (1, 2, 3, 4)] == [
        False, False, True, True
    ]  # fmt: skip
    assert not Population(_cfg("trainer.compile_min_steps=0"), 2).loop.compile  # fused
    assert Population(_cfg("trainer.backend=compiled"), 2).loop.compile
    assert not Population(auto, 2, calls=4, compile=False).loop.compile
    assert Population(auto, 2, compile=True).loop.compile


def test_the_evaluator_without_a_compiler_refuses_alone_and_falls_back_in_a_run(monkeypatch):
    """Where nothing compiles: ``trainer.backend=compiled`` alone (the class search,
    ``ftadp-segment``) is a config error naming the key and the reason; a run's verdict
    (``compile=True``, the run itself fell back to the eager step) steps eagerly with
    the fused loop's one warning, so a run does not end in an error after its steps."""
    from ftadp_torch import fused, toolchain
    from ftadp_torch.class_optimum import Population

    why = "no C++ compiler for torch.compile (this test's stand-in)"
    monkeypatch.setattr(toolchain, "compiler_missing", lambda device_type="cpu": why)
    monkeypatch.setattr(fused, "compiler_missing", lambda device_type="cpu": why)
    compiled = _cfg("trainer.backend=compiled")
    with pytest.raises(ConfigError, match="trainer.backend.*stand-in"):
        Population(compiled, 2)
    with pytest.warns(RuntimeWarning, match="stand-in"):
        pop = Population(compiled, 2, compile=True)
    assert not pop.loop.compile
    auto = _cfg("trainer.backend=auto", "trainer.compile_min_steps=0")
    assert not Population(auto, 2).loop.compile  # auto: nothing to compile with


@pytest.mark.compiler
def test_the_compiled_search_equals_the_fused_one():
    """The same search on the compiled robots-innermost loop (``trainer.backend=auto``, the
    default on a CPU) and on the eager fused loop: the same candidates (one seed), costs
    equal to rounding, so the same elite and the same result."""
    kw = dict(population=6, generations=3, elite=2, seed=1)
    fused = search(_cfg(), **kw)
    compiled = search(_cfg("trainer.backend=compiled"), **kw)
    assert compiled.searched == fused.searched
    np.testing.assert_allclose(compiled.history, fused.history, rtol=1e-12)
    np.testing.assert_allclose(compiled.weights, fused.weights, rtol=1e-12)
