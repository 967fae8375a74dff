import math
import os
from pathlib import Path

import pytest
import torch
import yaml
from helpers import wmr_controller
from hydra import compose, initialize_config_dir
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from omegaconf import OmegaConf

from ftadp_torch import io
from ftadp_torch.build import build
from ftadp_torch.config import ConfigError, validate
from ftadp_torch.train import _guard

CONF = Path(__file__).resolve().parent.parent / "conf"

with initialize_config_dir(str(CONF), version_base="1.3"):
    BASE = compose("config", overrides=["experiment=paper"])

BAD = {
    "controller.b": st.one_of(st.floats(-10, 0.5), st.floats(1.0001, 10), st.just(math.nan)),
    "controller.eps": st.floats(-100, 0),
    "controller.alpha_c": st.floats(-10, -1e-9),
    "controller.alpha_a": st.floats(-10, -1e-9),
    "controller.eta": st.floats(-10, -1e-9),
    "controller.chi": st.floats(-5, -1e-9),
    "controller.window": st.one_of(st.floats(-1, 0.0009), st.floats(15.001, 100)),
    "controller.delay_estimate": st.floats(-5, -1e-9),
    "controller.kappa": st.floats(-5, 0),
    "controller.l1": st.floats(-100, -1e-9),
    "controller.mode": st.sampled_from(["slide", "batch", ""]),
    "controller.Q": st.floats(-10, -1e-3),
    "controller.R": st.floats(-10, 0),
    "trainer.dt": st.floats(-1, 0),
    "trainer.batch_size": st.integers(-100, 0),
    "trainer.log_every": st.integers(-5, 0),
    "trainer.dtype": st.sampled_from(["float16", "int32", "double"]),
    "trainer.method": st.sampled_from(["rk5", "dopri5", ""]),
    "trainer.device": st.sampled_from(["cuda:9", "tpu", "gpu"]),
    "trainer.t_final": st.floats(-10, 0.0009),
}


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_random_invalid_values_get_a_clear_error(data):
    key = data.draw(st.sampled_from(sorted(BAD)))
    value = data.draw(BAD[key])
    cfg = BASE.copy()
    cfg.trainer.t_final = 0.1
    OmegaConf.update(cfg, key, value, force_add=True)
    if key == "controller.kappa":
        cfg.controller.chi = 0.0
    with pytest.raises(ConfigError) as e:
        validate(cfg)
        build(validate(cfg))
    msg = str(e.value)
    # the exact key, first on the one line
    assert e.value.key == key and msg.startswith(f"config error: {key}=") and "\n" not in msg


# A bad value of a basis, a baseline, the plant or the reference: caught by its
# constructor (or the cost's check), reported under the key the user set.
CONSTRUCTED = {
    "critic_basis.degree": ["critic_basis.degree=0"],
    "critic_basis.min_degree": ["critic_basis.min_degree=3"],
    "critic_basis.per_dim": ["basis@critic_basis=rbf", "critic_basis.per_dim=20"],
    "critic_basis.width": ["basis@critic_basis=rbf", "critic_basis.width=0"],
    "critic_basis.hidden": ["basis@critic_basis=mlp", "critic_basis.hidden=[]"],
    "reference.amplitude": ["reference.amplitude=[0.5,0.5,0.5]"],
    "reference.offset": ["reference.offset=[1.2]"],
    "system.mass": ["system.mass=0"],
    # the tracking experiment's cost reads ${controller.Q} and ${controller.R}
    "controller.Q": ["controller=lqr", "controller.Q=-1"],
    "controller.R": ["controller=lqr", "controller.R=0"],
    "controller.interval": ["controller=nmpc", "controller.interval=-0.05"],
    "controller.critic_init.init": ["controller.critic_init.init=[1.0,2.0]"],  # 36 features
    # a ring the machine cannot hold (10^12 steps of dt), refused before it is allocated
    "system.delay": ["system.delay=1000000000.0"],
    "controller.delay_estimate": ["controller.delay_estimate=1000000000.0"],
    # values that are not numbers, or not the node a key reads (each ran, or crashed at
    # the end of a run, before it was checked)
    "system.slope": ["system.slope=nan"],
    "system.disturbance": ["system.disturbance=bogus"],
    "reference.frequency": ["reference.frequency=nan"],
    "learning": ["learning=bogus"],
    "check": ["check=bogus"],
    "check.optimum": ["check={optimum:[1.0,2.0]}"],  # the critic has 36 features
    "cost": ["cost=bogus"],
    "controller.l1": ["experiment=paper_literal", "controller.l1=nan"],
    "controller.critic_init.low": ["controller.critic_init.low=nan"],
    "controller.probing.t_off": ["controller.probing.t_off=nan"],
    "trainer.settle_deltas": ["trainer.settle_deltas=[0.1,-0.1]"],
    "critic_basis.high": ["basis@critic_basis=rbf", "controller.critic_init.init=uniform",
                          "controller.actor_init.init=uniform", "critic_basis.high=nan"],
    "critic_basis.scale": ["basis@critic_basis=mlp", "controller.critic_init.init=uniform",
                           "controller.actor_init.init=uniform", "critic_basis.scale=nan"],
    "controller.horizon": ["controller=nmpc", "controller.horizon=nan"],
}  # fmt: skip


@pytest.mark.parametrize("key", sorted(CONSTRUCTED))
def test_a_constructor_s_bad_value_names_the_key_the_user_set(key):
    """The key first on the one line, the value the user gave after it."""
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=[*CONSTRUCTED[key], "trainer.t_final=0.1"])
    with pytest.raises(ConfigError) as e:
        build(validate(cfg))
    msg = str(e.value)
    given = CONSTRUCTED[key][-1].split("=", 1)[1]
    value = math.nan if given == "nan" else yaml.safe_load(given)
    assert e.value.key == key and msg.startswith(f"config error: {key}=") and "\n" not in msg
    if key == "check.optimum":  # (an override of the node, the key one of its fields)
        value = value["optimum"]
    same = value == e.value.value or (
        isinstance(value, float) and math.isnan(value) and math.isnan(e.value.value)
    )
    assert same, msg


def test_a_platform_that_does_not_tell_its_memory_builds_without_the_ring_check(monkeypatch):
    """``os.sysconf`` is POSIX's: where it is missing the ring check is skipped, not a
    crash of every run."""
    from ftadp_torch.build import _memory

    monkeypatch.delattr(os, "sysconf")
    assert _memory(torch.device("cpu")) is None
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=["trainer.t_final=0.1"])
    assert build(validate(cfg)).steps == 100


def test_unknown_key_lists_valid_ones():
    cfg = BASE.copy()
    OmegaConf.set_struct(cfg, False)
    cfg.trainer.bogus = 1
    with pytest.raises(ConfigError, match="valid keys: t_final, dt"):
        validate(cfg)


@settings(max_examples=60, deadline=None)
@given(
    y=st.lists(st.floats(-1e12, 1e12, allow_nan=False), min_size=2, max_size=2),
    scale=st.sampled_from([1e-300, 1e-12, 1.0, 1e8]),
)
def test_random_states_give_finite_bounded_inputs(y, scale):
    plant, ctrl = wmr_controller(batch=1, delay_estimate=0.0004)  # shorter than dt
    ctrl.reset(1, 0.0)
    state = torch.tensor([y]) * scale
    for k in range(55):
        u = ctrl(k * 1e-3, state)
        assert torch.isfinite(u).all() and (u.abs() < ctrl.eps).all()
    assert torch.isfinite(ctrl.critic.weight).all() and torch.isfinite(ctrl.actor.weight).all()
    assert torch.isfinite(ctrl.lkf()).all()


def test_divergence_guard_stops_only_the_bad_robot():
    cfg = BASE.copy()
    cfg.trainer.batch_size = 3
    cfg.trainer.t_final = 0.05
    run = build(validate(cfg))
    sim, ctrl = run.sim, run.controller
    for _ in range(5):
        sim.step()
    sim.x[1, 0] = float("nan")
    diverged = torch.full((3,), float("nan"), dtype=torch.float64)
    assert _guard(sim, ctrl, diverged, 1e6, sim.t)
    assert math.isnan(diverged[0]) and diverged[1] == pytest.approx(sim.t)
    frozen = ctrl.critic.weight[1].clone()
    others = ctrl.critic.weight[[0, 2]].clone()
    for _ in range(60):
        sim.step()
    assert torch.equal(ctrl.critic.weight[1], frozen)  # its learning is stopped
    assert torch.isfinite(ctrl.critic.weight[[0, 2]]).all()
    assert not torch.equal(ctrl.critic.weight[[0, 2]], others)  # the others go on
    assert torch.isfinite(sim.x[[0, 2]]).all()


def test_atomic_write_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "metrics.json"
    io.save_json(path, {"a": 1})

    def crash(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", crash)
    with pytest.raises(KeyboardInterrupt):
        io.save_json(path, {"a": 2})
    assert path.read_text().strip().endswith("}") and '"a": 1' in path.read_text()
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]  # no temp file left
    with pytest.raises(ValueError):
        io.save_json(path, {"a": math.nan})  # never a lying file with NaN in it
    assert '"a": 1' in path.read_text()
