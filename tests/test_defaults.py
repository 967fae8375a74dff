"""One source for each default: the YAML configs, the config schemas and the constructors
agree, key by key (where they differ on purpose, the list below says why)."""

import dataclasses
import importlib
import inspect
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from ftadp_torch.schemas import CONTROLLER_SCHEMAS, LoggerConfig, TrainerConfig

CONF = Path(__file__).resolve().parent.parent / "conf"

#: the keys whose YAML value is not the constructor's default, and why
ON_PURPOSE = {
    # the robot's per-state gains (speed, yaw) and its torque bound: the constructor is
    # plant-agnostic (l1 = 1 for any plant; eps has no default, a bound must be chosen)
    "l1": "the robot's gains",
    "eps": "no default in the constructor",
    # the root key `learning` sets both laws (an interpolation in the YAML)
    "learn_critic": "${learning}",
    "learn_actor": "${learning}",
}


def _load(path: Path) -> dict:
    """A config file as Hydra reads it (YAML 1.2 numbers: ``1.0e6`` is a float)."""
    return OmegaConf.to_container(OmegaConf.load(path), resolve=False)


def _schema_defaults(schema) -> dict:
    out = {}
    for f in dataclasses.fields(schema):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def _plain(v):
    return dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v


def _controller_files():
    out = []
    for f in sorted((CONF / "controller").glob("*.yaml")):
        y = _load(f)
        if "_target_" in y:
            out.append(f.stem)
    return out


@pytest.mark.parametrize("name", _controller_files())
def test_controller_yaml_schema_and_constructor_agree(name):
    y = _load(CONF / "controller" / f"{name}.yaml")
    target = y["_target_"]
    module, cls = target.rsplit(".", 1)
    params = inspect.signature(getattr(importlib.import_module(module), cls).__init__).parameters
    schema = _schema_defaults(CONTROLLER_SCHEMAS[target])
    checked = 0
    for key, value in y.items():
        if key.startswith("_") or key in ON_PURPOSE:
            continue
        assert key in schema, f"{name}.yaml: {key} is not in the schema"
        assert _plain(schema[key]) == value, (name, key, schema[key], value)
        if key in params and params[key].default is not inspect.Parameter.empty:
            default = params[key].default
            assert default == value or (isinstance(value, dict) and default is None), (
                name,
                key,
                default,
                value,
            )
            checked += 1
    assert checked >= 1


def test_trainer_and_logger_yaml_equal_their_schemas():
    for path, schema in ((CONF / "trainer" / "default.yaml", TrainerConfig),
                         (CONF / "logger" / "tensorboard.yaml", LoggerConfig)):  # fmt: skip
        y = _load(path)
        d = _schema_defaults(schema)
        for key, value in y.items():
            if key.startswith("_"):
                continue
            assert key in d, f"{path.name}: {key} is not in {schema.__name__}"
            assert _plain(d[key]) == value, (path.name, key, d[key], value)
        missing = set(d) - set(y)
        assert not missing, f"{path.name} lacks {sorted(missing)} of {schema.__name__}"


def test_the_benchmark_reads_its_settings_from_the_configs():
    from ftadp_torch.bench import CFG

    y = _load(CONF / "controller" / "ftadp.yaml")
    assert all(CFG[k] == y[k] for k in CFG if k != "dt")


@pytest.mark.parametrize("name", sorted(p.stem for p in (CONF / "experiment").glob("*.yaml")))
def test_every_experiment_composes_validates_and_builds(name):
    """Each ``experiment=NAME`` composes onto the defaults, passes the config's checks and
    builds its plant and controller (a bad value in an experiment file would otherwise
    show only when it is run, for the long ones after minutes).  With nuisance
    regressors (``critic_basis.nuisance``) the critic's mask is the monomials of degrees
    ``min_degree..degree`` of the ``k`` basis inputs other than ``z`` (``n`` per Gamma
    block read besides ``z``: six for the paper's Gamma on the robot):
    ``sum_d C(k + d - 1, d)`` of them."""
    from math import comb

    from hydra import compose, initialize_config_dir

    from ftadp_torch.build import build
    from ftadp_torch.config import validate

    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = validate(compose("config", [f"experiment={name}"]))
    run = build(cfg)
    assert run.x0.shape == (cfg.trainer.batch_size, run.plant.state_dim)
    critic = getattr(run.controller, "critic", None)
    mask = getattr(critic, "nuisance_mask", None)
    assert (mask is not None) == bool(cfg.critic_basis.get("nuisance", False))
    if mask is not None:
        lo, hi = cfg.critic_basis.min_degree, cfg.critic_basis.degree
        k = run.plant.state_dim * (len(cfg.critic_basis.inputs) - 1)
        assert int(mask.sum()) == sum(comb(k + d - 1, d) for d in range(lo, hi + 1))
