"""Structured configs and the validation that runs before any work is done.

Every check raises :class:`ConfigError` with the key, the value and what is allowed;
``ftadp-train`` prints it as one line and exits with status 2.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .schemas import (
    BACKENDS,
    CONTROLLER_SCHEMAS,
    DTYPES,
    EPISODE_GUARD,
    OBJECTIVES,
    ControllerConfig,
    CostConfig,
    LoggerConfig,
    TrainerConfig,
)


class ConfigError(ValueError):
    """A bad configuration value: ``key``, ``value`` and what is allowed."""

    def __init__(self, key: str, value: Any, allowed: str):
        self.key, self.value, self.allowed = key, value, allowed
        super().__init__(f"config error: {key}={value!r}: {allowed}")


def is_adp(cfg: DictConfig) -> bool:
    """Whether the config's controller is the learning one (:class:`FTADPController`)."""
    return cfg.controller.get("_target_", ControllerConfig._target_) == ControllerConfig._target_


def _merge(schema: type, node: Any, key: str) -> DictConfig:
    try:
        return OmegaConf.merge(OmegaConf.structured(schema), node)
    except OmegaConfBaseException as e:
        bad = getattr(e, "full_key", None) or key
        valid = ", ".join(f.name for f in schema.__dataclass_fields__.values())
        msg = str(e).splitlines()[0]
        raise ConfigError(
            f"{key}.{bad}" if not str(bad).startswith(key) else bad,
            getattr(e, "value", None),
            f"{msg}; valid keys: {valid}",
        ) from None


# the keys an experiment sets for the learning controller's start, which a baseline
# swapped in on the command line leaves (experiment=tracking's LQR initial weights)
_LEARNING_START = ("critic_init", "actor_init")


def _command_line_keys() -> set[str]:
    """The keys of the run's command-line overrides (``a.b=v``, ``+a.b=v``, ``~a.b``),
    or none outside a Hydra run."""
    try:
        from hydra.core.hydra_config import HydraConfig

        task = HydraConfig.get().overrides.task
    except (ImportError, ValueError):
        return set()
    return {o.split("=", 1)[0].lstrip("+~") for o in task}


def _baseline_node(node: DictConfig, schema: type, target: str) -> DictConfig:
    """A baseline's controller node without the learning controller's initial weights.

    An experiment sets the learning controller's start (``critic_init``, ``actor_init``)
    and a baseline swapped in on the command line (``ftadp-train controller=lqr``) takes
    from the experiment what it has (``eps``, ``Q``, ``R``, ``nominal``): those two keys
    it leaves, named in one line of the log. Given on the command line, or any other key
    the baseline does not have, they stay a one-line :class:`ConfigError`."""
    given = _command_line_keys()
    dropped = [
        k
        for k in _LEARNING_START
        if k in node
        and k not in schema.__dataclass_fields__
        and not any(g == f"controller.{k}" or g.startswith(f"controller.{k}.") for g in given)
    ]
    if not dropped:
        return node
    logging.getLogger("ftadp_torch").info(
        "%s has no %s (the learning controller's initial weights): not used",
        target.rsplit(".", 1)[-1],
        ", ".join(dropped),
    )
    out = node.copy()
    OmegaConf.set_struct(out, False)
    for k in dropped:
        del out[k]
    return out


def _num(
    key: str,
    value: Any,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
) -> float:
    if not _finite(value):
        raise ConfigError(key, value, "must be a finite number")
    ok = True
    if lo is not None:
        ok &= value > lo if lo_open else value >= lo
    if hi is not None:
        ok &= value < hi if hi_open else value <= hi
    if not ok:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        rng = f"{left}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}{right}"
        raise ConfigError(key, value, f"must be in {rng}")
    return float(value)


def _finite(value: Any) -> bool:
    """Whether ``value`` is a finite number (not a bool)."""
    return not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)


def _positive(value: Any) -> bool:
    """Whether ``value`` is a finite number > 0 (not a bool)."""
    return _finite(value) and value > 0


def _source(node: DictConfig, name: str) -> str:
    """The key a bad value of ``cost.<name>`` is reported under: the key it interpolates
    where it is one ``${a.b}`` or ``${oc.select:a.b,default}`` (the tracking experiment's
    ``cost.Q: ${controller.Q}``: the value the user set is ``controller.Q``), else
    ``cost.<name>``."""
    if name in node and OmegaConf.is_interpolation(node, name):
        # ${a.b}, or ${oc.select:a.b,default}
        m = re.fullmatch(
            r"\$\{(?:oc\.select:)?([A-Za-z_][\w.]*)(?:,[^}]*)?\}",
            str(node._get_node(name)._value()),
        )
        if m:
            return m.group(1)
    return f"cost.{name}"


def _matrix(key: str, value: Any, n: int, kind: str) -> torch.Tensor:
    """A scalar, a diagonal list or an n x n nested list; kind in {"pd_diag", "psd"}."""
    from .systems.base import as_matrix

    try:
        M = as_matrix(
            OmegaConf.to_object(value) if OmegaConf.is_config(value) else value, n, n, key
        )
    except (ValueError, TypeError, RuntimeError):
        raise ConfigError(
            key, value, f"must be a scalar, {n} diagonal values or a {n}x{n} matrix"
        ) from None
    if not torch.isfinite(M).all():
        raise ConfigError(key, value, "must be finite")
    if kind == "pd_diag":
        if not torch.equal(M, torch.diag(torch.diagonal(M))) or bool(
            (torch.diagonal(M) <= 0).any()
        ):
            raise ConfigError(
                key,
                value,
                "must be positive definite and diagonal (the saturation cost (9) is per input)",
            )
    else:
        if not torch.allclose(M, M.T) or float(torch.linalg.eigvalsh(M).min()) < -1e-12:
            raise ConfigError(key, value, "must be symmetric positive semidefinite")
    return M


def validate(
    cfg: DictConfig,
    state_dim: int | None = None,
    input_dim: int | None = None,
) -> DictConfig:
    """Check every ranged value of a composed config; returns the config with the
    controller, trainer and logger nodes merged onto their schemas."""
    learning = cfg.get("learning", True)
    if not isinstance(learning, bool):  # (read by the controller's learn_* interpolations)
        raise ConfigError("learning", learning, "must be true or false")
    check = cfg.get("check")
    if check is not None and not (OmegaConf.is_dict(check) and "optimum" in check):
        raise ConfigError(
            "check",
            OmegaConf.to_object(check) if OmegaConf.is_config(check) else check,
            "must be null or {optimum: riccati | [weights]}",
        )
    if check is not None and check.optimum != "riccati":
        known = check.optimum
        if not OmegaConf.is_list(known) or not known:
            raise ConfigError("check.optimum", known, "must be riccati or a list of weights")
        for w in known:
            _num("check.optimum", w)
    trainer = _merge(TrainerConfig, cfg.trainer, "trainer")
    target = cfg.controller.get("_target_", ControllerConfig._target_)
    if target not in CONTROLLER_SCHEMAS:
        raise ConfigError(
            "controller._target_", target, f"must be one of {', '.join(CONTROLLER_SCHEMAS)}"
        )
    node = cfg.controller
    if target != ControllerConfig._target_:
        node = _baseline_node(node, CONTROLLER_SCHEMAS[target], target)
    controller = _merge(CONTROLLER_SCHEMAS[target], node, "controller")
    logger = _merge(LoggerConfig, cfg.get("logger", {}), "logger")
    t = trainer
    dt = _num("trainer.dt", t.dt, 0, None, lo_open=True)
    t_final = _num("trainer.t_final", t.t_final, dt, None)
    steps = round(t_final / dt)
    if abs(steps * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise ConfigError("trainer.t_final", t.t_final, f"must be a multiple of trainer.dt={dt}")
    if t.batch_size < 1:
        raise ConfigError("trainer.batch_size", t.batch_size, "must be an integer >= 1")
    for key in ("log_every", "record_every"):
        if t[key] < 1:
            raise ConfigError(f"trainer.{key}", t[key], "must be an integer >= 1")
    if t.checkpoint_every < 0:
        raise ConfigError(
            "trainer.checkpoint_every", t.checkpoint_every, "must be >= 0 (0 = at the end)"
        )
    if t.dtype not in DTYPES:
        raise ConfigError("trainer.dtype", t.dtype, f"must be one of {', '.join(DTYPES)}")
    from .sim.integrators import INTEGRATORS

    if t.method not in INTEGRATORS:
        raise ConfigError("trainer.method", t.method, f"must be one of {', '.join(INTEGRATORS)}")
    check_device("trainer.device", t.device)
    if t.backend not in BACKENDS:
        raise ConfigError("trainer.backend", t.backend, f"must be one of {', '.join(BACKENDS)}")
    if t.objective not in OBJECTIVES:
        raise ConfigError(
            "trainer.objective", t.objective, f"must be one of {', '.join(OBJECTIVES)}"
        )
    if (
        isinstance(t.compile_min_steps, bool)
        or not isinstance(t.compile_min_steps, int)
        or (t.compile_min_steps < 0)
    ):
        raise ConfigError(
            "trainer.compile_min_steps", t.compile_min_steps, "must be an integer >= 0 (steps)"
        )
    if t.compile_chunk < 1:
        raise ConfigError("trainer.compile_chunk", t.compile_chunk, "must be an integer >= 1")
    events = math.gcd(t.record_every, t.log_every, t.checkpoint_every or t.record_every)
    if t.backend == "compiled" and events % t.compile_chunk:
        raise ConfigError(
            "trainer.compile_chunk",
            t.compile_chunk,
            f"must divide record_every, log_every and checkpoint_every (their gcd is {events})",
        )
    shards = t.get("shards")
    if shards is not None:
        if shards < 1:
            raise ConfigError("trainer.shards", shards, "must be an integer >= 1 or null (auto)")
        if shards > 1 and (t.backend != "compiled" or not str(t.device).startswith("cpu")):
            raise ConfigError(
                "trainer.shards", shards, "> 1 needs trainer.backend=compiled on the cpu device"
            )
        if t.batch_size % shards:
            raise ConfigError(
                "trainer.shards", shards, f"must divide trainer.batch_size={t.batch_size}"
            )
    _num("trainer.x0_spread", t.x0_spread, 0)
    if isinstance(t.episodes, bool) or not isinstance(t.episodes, int) or t.episodes < 1:
        raise ConfigError("trainer.episodes", t.episodes, "must be an integer >= 1")
    if t.episodes > 1 and t.resume is not None:
        raise ConfigError("trainer.episodes", t.episodes, "> 1 cannot resume (trainer.resume)")
    if t.episodes > 1 and t.checkpoint_every:
        raise ConfigError(
            "trainer.episodes", t.episodes, "> 1 needs trainer.checkpoint_every=0 (at the end)"
        )
    _num("trainer.episode_spread", t.episode_spread, 0)
    if t.episode_spread > 0 and t.episodes < 3:
        raise ConfigError(
            "trainer.episode_spread",
            t.episode_spread,
            "> 0 needs trainer.episodes >= 3 (the first and the last start at x0)",
        )
    spread = t.get("reference_spread", 0.0)
    _num("trainer.reference_spread", spread, 0)
    if spread > 0:
        why = ""
        if t.batch_size < 2:
            why = "> 0 spreads the batch's robots over the reference: needs trainer.batch_size >= 2"
        elif not is_adp(cfg):
            why = "> 0 needs the learning controller (ftadp)"
        elif not str(cfg.reference.get("_target_", "")).endswith("SinusoidReference"):
            why = "> 0 needs a moving reference in closed form (reference=sinusoid)"
        if why:
            raise ConfigError("trainer.reference_spread", spread, why)
    k = t.improve_every
    if isinstance(k, bool) or not isinstance(k, int) or k < 0:
        raise ConfigError("trainer.improve_every", k, "must be an integer >= 0 (episodes)")
    if k and k >= t.episodes:
        raise ConfigError(
            "trainer.improve_every", k, f"must be < trainer.episodes={t.episodes} (or 0: off)"
        )
    if k and not is_adp(cfg):
        raise ConfigError("trainer.improve_every", k, "needs the learning controller (ftadp)")
    if t.get("episode_probing", "same") not in ("same", "redraw"):
        raise ConfigError("trainer.episode_probing", t.episode_probing, "must be same or redraw")
    step = t.get("improve_step", 1.0)
    _num("trainer.improve_step", step, 0, 1, lo_open=True)
    if step != 1.0 and not k:
        raise ConfigError("trainer.improve_step", step, "needs trainer.improve_every > 0")
    by = t.get("improve_by", "critic")
    if by not in ("critic", "off_policy"):
        raise ConfigError("trainer.improve_by", by, "must be critic or off_policy")
    search = t.get("improve_search")
    if search is not None:
        fr = list(search) if OmegaConf.is_list(search) or isinstance(search, list) else None
        if not fr:
            raise ConfigError("trainer.improve_search", search, "must be a non-empty list or null")
        for s in fr:
            _num("trainer.improve_search", s, 0, 1, lo_open=True)
        if any(b >= a for a, b in zip(fr, fr[1:])):
            raise ConfigError("trainer.improve_search", fr, "must be decreasing (largest first)")
        if not k:
            raise ConfigError("trainer.improve_search", fr, "needs trainer.improve_every > 0")
        if step != 1.0:
            raise ConfigError("trainer.improve_search", fr, "is not with trainer.improve_step")
        if t.batch_size > 1 and not t.get("improve_shared", False):
            raise ConfigError(
                "trainer.improve_search",
                fr,
                "needs one policy for the run: trainer.batch_size=1 or trainer.improve_shared",
            )
    guard = t.get("episode_guard", EPISODE_GUARD)
    if guard is not None:
        _num("trainer.episode_guard", guard, 1)
        if guard != EPISODE_GUARD and by != "off_policy":
            raise ConfigError("trainer.episode_guard", guard, "needs trainer.improve_by=off_policy")
    memory = t.get("episode_memory", 0)
    if isinstance(memory, bool) or not isinstance(memory, int) or memory < 0:
        raise ConfigError("trainer.episode_memory", memory, "must be an integer >= 0 (episodes)")
    if memory and (by != "off_policy" or not k):
        raise ConfigError(
            "trainer.episode_memory",
            memory,
            "needs trainer.improve_by=off_policy and trainer.improve_every > 0",
        )
    iters = t.get("improve_iterations", 1)
    if isinstance(iters, bool) or not isinstance(iters, int) or iters < 1:
        raise ConfigError("trainer.improve_iterations", iters, "must be an integer >= 1 (steps)")
    if iters > 1 and (by != "off_policy" or not k):
        raise ConfigError(
            "trainer.improve_iterations",
            iters,
            "needs trainer.improve_by=off_policy and trainer.improve_every > 0",
        )
    if iters > 1 and search is not None:
        raise ConfigError("trainer.improve_iterations", iters, "is not with trainer.improve_search")
    tol = t.get("improve_tol", 0.0)
    _num("trainer.improve_tol", tol, 0)
    if tol > 0 and iters == 1:
        raise ConfigError("trainer.improve_tol", tol, "needs trainer.improve_iterations > 1")
    shrink = t.get("improve_shrink", False)
    if not isinstance(shrink, bool):
        raise ConfigError("trainer.improve_shrink", shrink, "must be true or false")
    if shrink:
        if by != "off_policy" or not k or not t.get("improve_shared", False) or t.batch_size < 2:
            raise ConfigError(
                "trainer.improve_shrink",
                shrink,
                "needs trainer.improve_by=off_policy, trainer.improve_every > 0, "
                "trainer.improve_shared and trainer.batch_size >= 2 (two halves to compare)",
            )
        if search is not None or iters > 1:
            raise ConfigError(
                "trainer.improve_shrink",
                shrink,
                "is not with trainer.improve_search or trainer.improve_iterations > 1",
            )
    if k and by == "critic" and cfg.get("actor_basis") is not None:
        raise ConfigError(
            "trainer.improve_every",
            k,
            "needs the actor on the critic's basis (actor_basis=null) with "
            "trainer.improve_by=critic (off_policy has the actor's weights of its own)",
        )
    if t.get("improve_shared", False):
        if by != "off_policy":
            raise ConfigError("trainer.improve_shared", True, "needs trainer.improve_by=off_policy")
        for key in ("critic_init", "actor_init"):
            node = cfg.controller.get(key)
            if t.batch_size > 1 and node is not None and node.get("init") == "uniform":
                raise ConfigError(
                    "trainer.improve_shared",
                    True,
                    f"needs one initial policy for the batch: controller.{key}.init is "
                    "uniform (a draw per robot); use lqr, zeros or a list",
                )
    if by == "off_policy":
        if not k:
            raise ConfigError("trainer.improve_by", by, "needs trainer.improve_every > 0")
        if t.record_every != 1:
            raise ConfigError(
                "trainer.improve_by", by, "needs trainer.record_every=1 (the IRL windows)"
            )
        c = cfg.controller
        t1 = c.get("delay_estimate")
        if t1 is None:
            t1 = c.get("nominal", {}).get("delay", cfg.system.get("delay", 0.0)) or 0.0
        if abs(t1 / t.dt - round(t1 / t.dt)) > 1e-9:
            raise ConfigError(
                "trainer.improve_by",
                by,
                f"needs the delay estimate on the grid: t1hat = {t1} s is not a multiple "
                f"of trainer.dt = {t.dt} s",
            )
        if cfg.logger.robots_logged < t.batch_size:
            raise ConfigError(
                "trainer.improve_by",
                by,
                f"needs every robot recorded: logger.robots_logged >= {t.batch_size}",
            )
    nuisance = (cfg.get("critic_basis") or {}).get("nuisance", False)
    if nuisance is True and (by != "off_policy" or cfg.controller.get("learn_critic", False)):
        raise ConfigError(
            "critic_basis.nuisance",
            True,
            "needs trainer.improve_by=off_policy and controller.learn_critic=false "
            "(the nuisance weights are the off-policy solve's; the critic law would move "
            "the value's zeros)",
        )
    _num("trainer.tail_fraction", t.tail_fraction, 0, 1, lo_open=True)
    if not all(_positive(d) for d in t.settle_deltas):  # (settling_time's bands, units of |z|)
        raise ConfigError("trainer.settle_deltas", list(t.settle_deltas), "each must be > 0")
    _num("trainer.divergence_threshold", t.divergence_threshold, 0, None, lo_open=True)
    vc = t.value_check
    if vc.samples < 0:
        raise ConfigError("trainer.value_check.samples", vc.samples, "must be an integer >= 0")
    _num("trainer.value_check.horizon", vc.horizon, dt, None)
    _num("trainer.value_check.spread", vc.spread, 0)
    _num("trainer.optimum.h", t.optimum.h, dt, None)
    hold = _num("trainer.optimum.hold", t.optimum.hold, 0, t.t_final, hi_open=True)
    if hold > 0:
        h = float(t.optimum.h)
        if abs(hold / h - round(hold / h)) > 1e-9 * max(1.0, hold / h):
            raise ConfigError(
                "trainer.optimum.hold", hold, f"must be a whole number of trainer.optimum.h = {h} s"
            )
        if t.episodes != 1:
            raise ConfigError(
                "trainer.optimum.hold", hold,
                f"needs trainer.episodes = 1 (the run up to it is one episode), got {t.episodes}",
            )  # fmt: skip
        window = cfg.controller.get("window") if is_adp(cfg) else None
        if window is not None and hold < window:
            raise ConfigError(
                "trainer.optimum.hold", hold, f"must be >= controller.window = {window} s"
            )
        if abs(t.record_every * dt - h) > 1e-12 * h:
            raise ConfigError(
                "trainer.optimum.hold", hold,
                "needs the trajectory sampled on the optimum's grid: trainer.record_every * "
                f"trainer.dt = {t.record_every * dt} s, trainer.optimum.h = {h} s",
            )  # fmt: skip
    if t.optimum.enabled and not t.optimum.starts:
        raise ConfigError("trainer.optimum.starts", [], "must list at least one guess gain")
    co = t.class_optimum
    check_class_optimum(co.population, co.elite, co.generations, co.scale)
    if state_dim is not None and t.x0 is not None and len(t.x0) != state_dim:
        raise ConfigError(
            "trainer.x0", list(t.x0), f"must have {state_dim} values (the plant's state)"
        )

    c = controller
    _num("controller.eps", c.eps, 0, None, lo_open=True)
    if target == ControllerConfig._target_:  # (a baseline's fields: its constructor)
        _validate_adp(c, dt, t_final, state_dim, input_dim)
    cost = None
    if cfg.get("cost") is not None and not OmegaConf.is_dict(cfg.cost):
        raise ConfigError("cost", cfg.cost, "must be null or a node {Q, R, chi, Q_delay}")
    if cfg.get("cost") is not None:
        try:  # (resolved here: an interpolation such as ${controller.Q} reads the root)
            node = OmegaConf.to_container(cfg.cost, resolve=True)
        except OmegaConfBaseException as e:
            raise ConfigError("cost", None, str(e).splitlines()[0]) from None
        cost = _merge(CostConfig, node, "cost")
        _num(_source(cfg.cost, "chi"), cost.chi, 0)
        for name, kind in (("Q", "psd"), ("Q_delay", "psd"), ("R", "pd_diag")):
            if isinstance(cost[name], (int, float)):  # a scalar's check needs no size: here,
                _matrix(_source(cfg.cost, name), cost[name], 1, kind)  # before it is resolved
        if state_dim is not None:
            _matrix(_source(cfg.cost, "Q"), cost.Q, state_dim, "psd")
            q2 = _matrix(_source(cfg.cost, "Q_delay"), cost.Q_delay, state_dim, "psd")
            if target != ControllerConfig._target_ and bool(q2.any()):
                raise ConfigError(
                    "cost.Q_delay",
                    OmegaConf.to_object(cost.Q_delay)
                    if OmegaConf.is_config(cost.Q_delay)
                    else cost.Q_delay,
                    "must be 0 for a baseline (it is measured without the delayed term)",
                )
        if input_dim is not None:
            _matrix(_source(cfg.cost, "R"), cost.R, input_dim, "pd_diag")
        if target == ControllerConfig._target_:
            mine = (c.Q, c.R, c.chi, c.Q_delay)
            theirs = (cost.Q, cost.R, cost.chi, cost.Q_delay)
            plain = [OmegaConf.to_object(v) if OmegaConf.is_config(v) else v for v in mine]
            wanted = [OmegaConf.to_object(v) if OmegaConf.is_config(v) else v for v in theirs]
            if plain != wanted:
                raise ConfigError(
                    "cost",
                    OmegaConf.to_container(cost),
                    "the learning controller is measured by its own cost: give its "
                    "controller.Q, R, chi, Q_delay the same values, or cost=null",
                )
    if logger.histograms_every < 0 or logger.robots_logged < 0:
        raise ConfigError("logger", OmegaConf.to_container(logger), "counts must be >= 0")
    out = cfg.copy()
    OmegaConf.set_struct(out, False)
    out.trainer, out.controller, out.logger = trainer, controller, logger
    if cost is not None:
        out.cost = cost
    return out


def _validate_adp(
    c: DictConfig, dt: float, t_final: float, state_dim: int | None, input_dim: int | None
) -> None:
    # (the controller's own fields are checked by its constructor, FTADPController, and
    # named by build.constructor_errors; here: what crosses fields or guards the build)
    _num("controller.chi", c.chi, 0)
    _num("controller.t0", c.t0, 0)
    if c.kappa is not None:
        _num("controller.kappa", c.kappa, 0, None, lo_open=True)
    elif c.chi * c.t0 == 0:
        raise ConfigError(
            "controller.kappa", None, "must be given (> 0, usually 1) when chi * t0 = 0"
        )
    _num("controller.window", c.window, dt, t_final)  # (a multiple of dt: the constructor)
    _num("controller.basis_lr", c.basis_lr, 0)
    _num("controller.probing.amplitude", c.probing.amplitude, 0)
    t_off = c.probing.t_off
    if not (isinstance(t_off, int | float) and t_off >= 0):  # (inf: on for the whole run)
        raise ConfigError("controller.probing.t_off", t_off, "must be >= 0 s (inf: never off)")
    if c.probing.decay is not None:
        _num("controller.probing.decay", c.probing.decay, 0, None, lo_open=True)
    if not all(_finite(f) for f in c.probing.frequencies):
        raise ConfigError(
            "controller.probing.frequencies", list(c.probing.frequencies),
            "each must be a finite number (rad/s)",
        )  # fmt: skip
    if state_dim is not None:  # (the LQR initial weights read them before the constructor)
        _matrix("controller.Q", c.Q, state_dim, "psd")
        _matrix("controller.Q_delay", c.Q_delay, state_dim, "psd")
    if input_dim is not None:
        _matrix("controller.R", c.R, input_dim, "pd_diag")
    for key in ("critic_init", "actor_init"):
        node = c[key]
        if isinstance(node.init, str) and node.init not in ("uniform", "zeros", "lqr"):
            raise ConfigError(
                f"controller.{key}.init", node.init, "must be 'uniform', 'zeros', 'lqr' or a list"
            )
        _num(f"controller.{key}.q_scale", node.q_scale, 0, None, lo_open=True)
        _num(f"controller.{key}.low", node.low)
        _num(f"controller.{key}.high", node.high)
        if node.high < node.low:
            raise ConfigError(f"controller.{key}.high", node.high, f"must be >= low={node.low}")


def check_class_optimum(population, elite, generations, scale) -> None:
    """The class search's settings (``trainer.class_optimum``; :func:`~ftadp_torch.
    class_optimum.search` checks its arguments here too): integers ``population >= 2``,
    ``1 <= elite < population``, ``generations >= 1``, and ``scale > 0``."""
    key = "trainer.class_optimum."
    for name, v, lo in (("population", population, 2), ("generations", generations, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ConfigError(key + name, v, f"must be an integer >= {lo}")
    if isinstance(elite, bool) or not isinstance(elite, int) or not 1 <= elite < population:
        raise ConfigError(key + "elite", elite, f"must be an integer in [1, {population - 1}]")
    _num(key + "scale", scale, 0, None, lo_open=True)


def check_device(key: str, name: str) -> torch.device:
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError):
        raise ConfigError(key, name, "must be a torch device such as 'cpu' or 'cuda'") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(key, name, "CUDA is not available on this machine; use 'cpu'")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(key, name, f"only {torch.cuda.device_count()} CUDA device(s)")
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(key, name, "must be 'cpu' or 'cuda[:k]'")
    return dev


def int_at_least(lo: int):
    """An argparse ``type`` for the command lines' counts: an int ``>= lo``; anything else
    is refused in one line that names the option and the range."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an int >= {lo}, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be an int >= {lo}, got {v}")
        return v

    return parse
