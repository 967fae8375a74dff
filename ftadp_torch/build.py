"""Build a run from its composed config: the plant, the reference, the bases, the critic
and actor, the laws and the controller (:func:`build`), the initial weights of ``init: lqr``."""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from .bases import Basis
from .config import DTYPES, ConfigError, check_device, is_adp, validate
from .controller import FTADPController, ProbingNoise
from .networks import Actor, Critic
from .sim import Simulator, n_steps
from .sim.history import HistoryBuffer
from .systems.references import spread_times


def plain(node: Any) -> Any:
    return OmegaConf.to_object(node) if OmegaConf.is_config(node) else node


def instantiate_node(node: Any, key: str, **kwargs) -> Any:
    """``hydra.utils.instantiate`` with a constructor's ``ValueError`` turned into a
    :class:`ConfigError` naming the key (the message's first word when it is one)."""
    from hydra.errors import InstantiationException

    try:
        return instantiate(node, **kwargs)
    except InstantiationException as e:
        cause = e.__cause__ if e.__cause__ is not None else e
        raise _named(key, node, cause) from None


def build_basis(
    cfg: DictConfig, n: int, key: str
) -> tuple[Basis, tuple[str, ...], list[bool] | None]:
    """A basis from its config node (``_target_`` + kwargs + ``inputs``: the Gamma blocks),
    its inputs and, with ``nuisance: true`` (the critic's), which of its monomials are the
    nuisance regressors of :class:`~ftadp_torch.networks.Critic` (those without a factor
    of ``z``; else ``None``)."""
    if not OmegaConf.is_dict(cfg):
        raise ConfigError(key, cfg, f"must be a basis config, e.g. +basis@{key}=rbf")
    node = OmegaConf.to_container(cfg, resolve=True)
    inputs = tuple(node.pop("inputs", ("z", "xd", "z_delayed", "xd_delayed")))
    from .networks import GAMMA_BLOCKS

    bad = [b for b in inputs if b not in GAMMA_BLOCKS]
    if bad or "z" not in inputs or len(set(inputs)) != len(inputs):
        raise ConfigError(
            f"{key}.inputs",
            list(inputs),
            f"must be distinct blocks among {', '.join(GAMMA_BLOCKS)}, with z",
        )
    polynomial = str(node.get("_target_", "")).endswith("PolynomialBasis")

    def flag(name: str) -> bool:  # an option of the polynomial basis: true or false
        value = node.pop(name, False)
        if not isinstance(value, bool):
            raise ConfigError(f"{key}.{name}", value, "must be true or false")
        if value and not polynomial:
            raise ConfigError(f"{key}.{name}", True, "is an option of the polynomial basis")
        return value

    extra = {}
    if flag("level"):  # the constant 1 as a first feature
        extra["level"] = True
    from .networks import gamma_columns

    zpos = [gamma_columns(inputs, n).index(c) for c in range(n)]  # where z sits in the inputs
    nuisance = flag("nuisance")  # the monomials without a factor of z: nuisance regressors
    if flag("z_factor"):  # the monomials with a factor of z
        if nuisance:
            raise ConfigError(
                f"{key}.nuisance", True, f"is not with {key}.z_factor (which drops those monomials)"
            )
        extra["required"] = zpos
    if nuisance and key != "critic_basis":
        raise ConfigError(f"{key}.nuisance", True, "is an option of the critic's basis")
    basis = instantiate_node(OmegaConf.create(node), key, in_features=n * len(inputs), **extra)
    mask = [not any(i in zpos for i in c) for c in basis.monomials] if nuisance else None
    return basis, inputs, mask


@dataclass
class Run:
    plant: Any
    controller: Any  # FTADPController or a baseline (see ftadp_torch.baselines)
    sim: Simulator
    steps: int
    x0: torch.Tensor


def base_state(t: DictConfig, n: int) -> torch.Tensor:
    """``trainer.x0`` ``[n]`` (float64; zeros if null): the start the robots spread about
    (``t``: the trainer's config)."""
    if t.x0 is None:
        return torch.zeros(n, dtype=torch.float64)
    return torch.tensor(list(t.x0), dtype=torch.float64)


def initial_states(t: DictConfig, n: int, batch: int, spread: float) -> torch.Tensor:
    """The initial (constant-history) states of ``batch`` robots ``[batch, n]`` (float64):
    :func:`base_state` plus ``U(-spread, spread)`` per state, drawn from a generator
    seeded with ``trainer.seed`` (``t``: the trainer's config)."""
    gen = torch.Generator().manual_seed(int(t.seed))
    base = base_state(t, n)
    return base + (2 * torch.rand(batch, n, generator=gen, dtype=torch.float64) - 1) * spread


def build(cfg: DictConfig) -> Run:
    """Plant, reference, bases, critic, actor, laws and controller from a validated config."""
    t, c = cfg.trainer, cfg.controller
    dtype, device = DTYPES[t.dtype], check_device("trainer.device", t.device)
    plant = instantiate_node(cfg.system, "system")
    nominal_cfg = OmegaConf.merge(cfg.system, c.nominal)
    if "disturbance" in nominal_cfg and "disturbance" not in c.nominal:
        nominal_cfg.disturbance = None  # the controller's model knows no disturbance
    nominal = instantiate_node(nominal_cfg, "controller.nominal")
    reference = instantiate_node(cfg.reference, "reference")
    n, B = plant.state_dim, int(t.batch_size)
    if reference.dim != n:
        raise ConfigError(
            "reference",
            OmegaConf.to_container(cfg.reference),
            f"must have {n} states to match the plant",
        )
    validate(cfg, n, plant.input_dim)  # the shape-dependent checks (Q, R, l1, x0)
    if is_adp(cfg):
        ctrl = _build_adp(cfg, nominal, reference, n, B)
    else:
        node = OmegaConf.to_container(c, resolve=True)
        node.pop("nominal", None)
        ctrl = instantiate_node(
            OmegaConf.create(node), "controller", nominal=nominal, reference=reference, dt=t.dt
        )
    spread = float(t.get("reference_spread", 0.0))
    if spread > 0:  # robot b tracks x_d(t + b spread / B): the reference's course sampled
        reference.shift(spread_times(B, spread))
    _check_rings(plant, ctrl if is_adp(cfg) else None, float(t.dt), B, dtype, device)
    plant.to(device=device, dtype=dtype)
    ctrl.to(device=device, dtype=dtype)
    x0 = initial_states(t, n, B, float(t.x0_spread)).to(device=device, dtype=dtype)
    sim = Simulator(plant, t.dt, method=t.method, history=x0, controller=ctrl)
    return Run(plant, ctrl, sim, n_steps(t.t_final, t.dt), x0)


def _memory(device: torch.device) -> int | None:
    """The device's memory in bytes (the machine's physical memory for the CPU); None
    where the platform does not say (``os.sysconf`` is POSIX's)."""
    if device.type == "cuda":
        return int(torch.cuda.get_device_properties(device).total_memory)
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def _check_rings(plant, ctrl, dt: float, batch: int, dtype, device) -> None:
    """Refuse a delay whose history ring cannot fit in the device's memory, before it is
    allocated: the plant's ring holds ``delay / dt`` steps of each robot's state and its
    rate (``2 n`` values), the learning controller's ``delay_estimate / dt`` steps of its
    Gamma (``4 n``): at least that many bytes, as a :class:`ConfigError` on the key (no
    check where the memory is not known)."""
    item, have, n = torch.finfo(dtype).bits // 8, _memory(device), plant.state_dim
    if have is None:
        return
    rings = [("system.delay", float(plant.delay), 2 * n)]
    if ctrl is not None:
        rings.append(("controller.delay_estimate", float(ctrl.delay_estimate), 4 * n))
    for key, lag, width in rings:
        rows = HistoryBuffer.capacity_for(max(lag, 0.0), dt)
        need = rows * batch * width * item
        if need > have:
            raise ConfigError(
                key, lag,
                f"its history ring needs at least {need / 2**30:.3g} GiB ({rows} steps of "
                f"trainer.dt = {dt} s for {batch} robots), more than the {have / 2**30:.3g} "
                f"GiB of the {device.type} device",
            )  # fmt: skip


def _lqr_weights(
    cfg: DictConfig,
    nominal,
    reference,
    basis: Basis,
    inputs: tuple,
    n: int,
    key: str,
    q_scale: float = 1.0,
) -> list[float]:
    r"""Initial weights that make the ADP's first policy the LQR of its own cost, ``Q1``
    scaled by ``q_scale`` (a stabilising initial policy; with ``q_scale != 1`` one that
    is not the optimum): ``L = kappa z^T P z`` with ``P`` the discounted Riccati
    solution of the nominal model linearised without its delay at ``x_d(0)``
    (``(A - chi/2 I)^T P + P (A - chi/2 I) - P B R^-1 B^T P + Q1 = 0``), so that
    ``u = -eps tanh(R^-1 G^T P z / eps) ~ -R^-1 G^T P z`` for small errors.  Needs a
    polynomial basis with the quadratic monomials (``min_degree <= 2 <= degree``): the
    weights of those are the entries of ``P``, of every other monomial zero (so a
    richer basis starts from the same policy and value)."""
    from scipy.linalg import solve_continuous_are

    from .baselines import linearize
    from .cost import resolve_kappa
    from .systems.base import as_matrix

    c = cfg.controller
    mono = getattr(basis, "monomials", None)
    if mono is None or not any(len(mn) == 2 for mn in mono):
        raise ConfigError(
            f"{key}.init",
            "lqr",
            "needs a polynomial basis with min_degree <= 2 <= degree; for another basis run "
            "experiment=paper (its basis on [z, z_delayed]) or set controller.critic_init.init "
            "and actor_init.init (uniform or zeros)",
        )
    _, A, Bm = linearize(nominal, reference(0.0).detach().to(torch.float64).reshape(-1))
    Q = as_matrix(plain(c.Q), n, n, "Q").numpy() * float(q_scale)
    R = as_matrix(plain(c.R), nominal.input_dim, nominal.input_dim, "R").numpy()
    P = solve_continuous_are(A.numpy() - c.chi / 2 * np.eye(n), Bm.numpy(), Q, R)
    d = n * len(inputs)
    P_full = torch.zeros(d, d, dtype=torch.float64)
    i = inputs.index("z") * n
    P_full[i : i + n, i : i + n] = torch.from_numpy(P)
    kappa = resolve_kappa(float(c.chi), float(c.t0), c.kappa)
    return (kappa * basis.matrix_to_weights(P_full)).tolist()


def _build_adp(cfg: DictConfig, nominal, reference, n: int, B: int) -> FTADPController:
    """Bases, critic, actor, laws and the :class:`FTADPController` of an ADP config."""
    t, c = cfg.trainer, cfg.controller
    critic_basis, c_inputs, nuisance = build_basis(cfg.critic_basis, n, "critic_basis")
    if cfg.get("actor_basis") is None:
        actor_basis, a_inputs = critic_basis, c_inputs
    else:
        actor_basis, a_inputs, _ = build_basis(cfg.actor_basis, n, "actor_basis")
    lqr: dict = {}  # one Riccati solution per (basis, inputs, scale): shared ones solve once

    def init_of(node, basis: Basis, inputs: tuple, key: str):
        if node.init != "lqr":
            return plain(node.init)
        k = (id(basis), inputs, float(node.q_scale))
        if k not in lqr:
            lqr[k] = _lqr_weights(cfg, nominal, reference, basis, inputs, n, key, node.q_scale)
        return lqr[k]

    def network(cls, basis, inputs, init, seed, key):
        with constructor_errors(key, init, {"init_high": "high"}):  # (e.g. init's length)
            return cls(
                basis,
                n,
                inputs=inputs,
                batch_size=B,
                init=init_of(init, basis, inputs, key),
                init_low=init.low,
                init_high=init.high,
                seed=seed,
            )

    critic, actor = (
        network(cls, basis, inputs, init, seed, key)
        for cls, basis, inputs, init, seed, key in (
            (Critic, critic_basis, c_inputs, c.critic_init, t.seed, "controller.critic_init"),
            (
                Actor,
                actor_basis,
                a_inputs,
                c.actor_init,
                t.seed + 1_000_003,
                "controller.actor_init",
            ),
        )
    )
    check = cfg.get("check")
    if check is not None and check.optimum != "riccati":  # (the critic's weights, listed)
        if len(check.optimum) != critic.n_features:
            raise ConfigError(
                "check.optimum", plain(check.optimum),
                f"must have {critic.n_features} values (the critic's features)",
            )  # fmt: skip
    if nuisance is not None:
        critic.set_nuisance(nuisance)
    probing = None
    if c.probing.amplitude > 0:
        probing = ProbingNoise(
            amplitude=c.probing.amplitude,
            frequencies=list(c.probing.frequencies),
            t_off=c.probing.t_off,
            decay=c.probing.decay,
            seed=c.probing.seed + t.seed,
        )
    with constructor_errors("controller", c, CONTROLLER_KEYS):
        ctrl = _controller(cfg, nominal, reference, critic, actor, probing)
    if critic_basis.trainable:
        ctrl.set_basis_optimizer(
            torch.optim.Adam(
                [p for p in critic_basis.parameters() if p.requires_grad], lr=c.basis_lr
            )
        )
    return ctrl


#: the controller's constructor parameters whose config key is not their name
CONTROLLER_KEYS = {f"replay_{k}": f"replay.{k}" for k in ("size", "every", "keep", "solver",
                                                          "gain", "rcond")}  # fmt: skip
_EXTRAPOLATION = ("points", "spread", "gain", "rcond", "times", "horizon", "follow", "floor")
CONTROLLER_KEYS.update({f"extrapolation_{k}": f"extrapolation.{k}" for k in _EXTRAPOLATION})


@contextlib.contextmanager
def constructor_errors(prefix: str, node, keys: dict | None = None):
    """A constructor's ``ValueError`` as a :class:`ConfigError` naming the key: the
    message's first word is the parameter (``keys`` maps a parameter to its config key
    where they differ), its value read from ``node``.  The constructors validate their
    own arguments; ``config.py`` checks across fields."""
    try:
        yield
    except ValueError as e:
        raise _named(prefix, node, e, keys) from None


def _named(prefix: str, node, error: BaseException, keys: dict | None = None) -> ConfigError:
    """``error`` (a constructor's) as a :class:`ConfigError`: the key is ``prefix`` and
    the message's first word where that names a field of ``node`` (``keys`` maps a
    parameter to its config key where they differ), the value read from ``node``."""
    msg = str(error).splitlines()[0] if str(error) else repr(error)
    first = msg.split(" ", 1)[0]
    key = (keys or {}).get(first, first)
    found = OmegaConf.select(node, key, default=None) if OmegaConf.is_config(node) else None
    has = hasattr(node, "keys") and (key in node.keys() or found is not None)
    if not has:
        return ConfigError(prefix, None, msg)
    return ConfigError(f"{prefix}.{key}", plain(found), msg)


def _controller(cfg, nominal, reference, critic, actor, probing) -> FTADPController:
    t, c = cfg.trainer, cfg.controller
    return FTADPController(
        nominal,
        reference,
        critic,
        actor,
        dt=t.dt,
        eps=c.eps,
        Q=plain(c.Q),
        Q_delay=plain(c.Q_delay),
        R=plain(c.R),
        chi=c.chi,
        t0=c.t0,
        kappa=c.kappa,
        b=c.b,
        l1=plain(c.l1),
        window=c.window,
        delay_estimate=c.delay_estimate,
        alpha_c=c.alpha_c,
        alpha_a=c.alpha_a,
        eta=c.eta,
        mode=c.mode,
        probing=probing,
        n_lkf=c.n_lkf,
        Q3=c.Q3,
        learn_critic=c.learn_critic,
        learn_actor=c.learn_actor,
        actor_leak_target=c.actor_leak_target,
        probing_correction=c.probing_correction,
        replay_size=c.replay.size,
        replay_every=c.replay.every,
        replay_keep=c.replay.keep,
        replay_solver=c.replay.solver,
        replay_gain=c.replay.gain,
        replay_actor_waits=c.replay.actor_waits,
        replay_rcond=c.replay.rcond,
        ft_value=c.ft_value,
        extrapolation_points=c.extrapolation.points,
        extrapolation_spread=plain(c.extrapolation.spread),
        extrapolation_gain=c.extrapolation.gain,
        extrapolation_rcond=c.extrapolation.rcond,
        extrapolation_seed=c.extrapolation.seed,
        extrapolation_times=c.extrapolation.times,
        extrapolation_horizon=c.extrapolation.horizon,
        extrapolation_follow=c.extrapolation.follow,
        extrapolation_floor=c.extrapolation.floor,
    )
