"""The trainer: build a run from its config, run the batched closed loop, log, save.

``ftadp-train [overrides]`` (:mod:`ftadp_torch.cli`) is a thin ``@hydra.main`` over :func:`train`.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from . import metrics as M
from .bases import Basis
from .config import DTYPES, ConfigError, check_device, is_adp, validate
from .controller import FTADPController, ProbingNoise
from .io import save_json, save_npz, save_torch
from .networks import Actor, Critic
from .samples import Recorder
from .sim import Simulator, n_steps
from .tblog import log_step, make_logger, write_hparams_end, write_hparams_start
from .value_check import value_check

CHECKPOINT = "checkpoint.pt"


class Interrupted(Exception):
    pass


# --------------------------------------------------------------------------- building
def _plain(node: Any) -> Any:
    return OmegaConf.to_object(node) if OmegaConf.is_config(node) else node


def _instantiate(node: Any, key: str, **kwargs) -> Any:
    """``hydra.utils.instantiate`` with a constructor's ``ValueError`` turned into a
    :class:`ConfigError` naming the key (the message's first word when it is one)."""
    from hydra.errors import InstantiationException

    try:
        return instantiate(node, **kwargs)
    except InstantiationException as e:
        cause = e.__cause__ if e.__cause__ is not None else e
        msg = str(cause).splitlines()[0] if str(cause) else repr(cause)
        first = msg.split(" ", 1)[0]
        keys = node.keys() if hasattr(node, "keys") else ()
        full = f"{key}.{first}" if first in keys else key
        value = node.get(first) if first in keys else None
        raise ConfigError(full, _plain(value), msg) from None


def build_basis(cfg: DictConfig, n: int, key: str) -> tuple[Basis, tuple[str, ...]]:
    """A basis from its config node (``_target_`` + kwargs + ``inputs``: the Gamma blocks)."""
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
    return _instantiate(OmegaConf.create(node), key, in_features=n * len(inputs)), inputs


@dataclass
class Run:
    plant: Any
    controller: Any  # FTADPController or a baseline (see ftadp_torch.baselines)
    sim: Simulator
    steps: int
    x0: torch.Tensor


def build(cfg: DictConfig) -> Run:
    """Plant, reference, bases, critic, actor, laws and controller from a validated config."""
    t, c = cfg.trainer, cfg.controller
    dtype, device = DTYPES[t.dtype], check_device("trainer.device", t.device)
    plant = _instantiate(cfg.system, "system")
    nominal_cfg = OmegaConf.merge(cfg.system, c.nominal)
    if "disturbance" in nominal_cfg and "disturbance" not in c.nominal:
        nominal_cfg.disturbance = None  # the controller's model knows no disturbance
    nominal = _instantiate(nominal_cfg, "controller.nominal")
    reference = _instantiate(cfg.reference, "reference")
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
        ctrl = _instantiate(
            OmegaConf.create(node), "controller", nominal=nominal, reference=reference, dt=t.dt
        )
    plant.to(device=device, dtype=dtype)
    ctrl.to(device=device, dtype=dtype)
    gen = torch.Generator().manual_seed(int(t.seed))
    base = (
        torch.zeros(n, dtype=torch.float64)
        if t.x0 is None
        else torch.tensor(list(t.x0), dtype=torch.float64)
    )
    spread = (2 * torch.rand(B, n, generator=gen, dtype=torch.float64) - 1) * t.x0_spread
    x0 = (base + spread).to(device=device, dtype=dtype)
    sim = Simulator(plant, t.dt, method=t.method, history=x0, controller=ctrl)
    return Run(plant, ctrl, sim, n_steps(t.t_final, t.dt), x0)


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
    quadratic polynomial basis (the features are the entries of ``P``)."""
    from scipy.linalg import solve_continuous_are

    from .baselines import linearize
    from .cost import resolve_kappa
    from .systems.base import as_matrix

    c = cfg.controller
    mono = getattr(basis, "monomials", None)
    if mono is None or any(len(mn) != 2 for mn in mono):
        raise ConfigError(f"{key}.init", "lqr", "needs a polynomial basis of degree 2 only")
    _, A, Bm = linearize(nominal, reference(0.0).detach().to(torch.float64).reshape(-1))
    Q = as_matrix(_plain(c.Q), n, n, "Q").numpy() * float(q_scale)
    R = as_matrix(_plain(c.R), nominal.input_dim, nominal.input_dim, "R").numpy()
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
    critic_basis, c_inputs = build_basis(cfg.critic_basis, n, "critic_basis")
    if cfg.get("actor_basis") is None:
        actor_basis, a_inputs = critic_basis, c_inputs
    else:
        actor_basis, a_inputs = build_basis(cfg.actor_basis, n, "actor_basis")
    lqr: dict = {}  # one Riccati solution per (basis, inputs, scale): shared ones solve once

    def init_of(node, basis: Basis, inputs: tuple, key: str):
        if node.init != "lqr":
            return _plain(node.init)
        k = (id(basis), inputs, float(node.q_scale))
        if k not in lqr:
            lqr[k] = _lqr_weights(cfg, nominal, reference, basis, inputs, n, key, node.q_scale)
        return lqr[k]

    critic, actor = (
        cls(
            basis,
            n,
            inputs=inputs,
            batch_size=B,
            init=init_of(init, basis, inputs, key),
            init_low=init.low,
            init_high=init.high,
            seed=seed,
        )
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
    probing = None
    if c.probing.amplitude > 0:
        probing = ProbingNoise(
            amplitude=c.probing.amplitude,
            frequencies=list(c.probing.frequencies),
            t_off=c.probing.t_off,
            decay=c.probing.decay,
            seed=c.probing.seed + t.seed,
        )
    ctrl = FTADPController(
        nominal,
        reference,
        critic,
        actor,
        dt=t.dt,
        eps=c.eps,
        Q=_plain(c.Q),
        Q_delay=_plain(c.Q_delay),
        R=_plain(c.R),
        chi=c.chi,
        t0=c.t0,
        kappa=c.kappa,
        b=c.b,
        l1=_plain(c.l1),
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
    )
    if critic_basis.trainable:
        ctrl.set_basis_optimizer(
            torch.optim.Adam(
                [p for p in critic_basis.parameters() if p.requires_grad], lr=c.basis_lr
            )
        )
    return ctrl


# --------------------------------------------------------------------------- the loop
class _Stop:
    def __init__(self) -> None:
        self.signal: int | None = None

    def __call__(self, signum, frame) -> None:
        self.signal = signum


def run_dir_of(cfg: DictConfig) -> Path:
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except Exception:
        return Path(cfg.get("run_dir") or ".").resolve()


def train(cfg: DictConfig) -> dict:
    """Run one experiment from a composed config; returns the metrics (also written to
    ``metrics.json`` in the run directory).  The torch thread count it sets for the run
    (``trainer.num_threads``) is restored when it returns or raises, so the jobs of a
    sweep in one process each get their own."""
    threads = torch.get_num_threads()
    try:
        return _train(cfg)
    finally:
        torch.set_num_threads(threads)


def _train(cfg: DictConfig) -> dict:
    cfg = validate(cfg)
    run_dir = run_dir_of(cfg)
    resume = cfg.trainer.resume
    ckpt = None
    if resume:
        ckpt_path = Path(resume) / CHECKPOINT
        if not ckpt_path.exists():
            raise ConfigError("trainer.resume", resume, f"no {CHECKPOINT} in that directory")
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        saved = OmegaConf.create(ckpt["config"])
        _check_resumable(saved, cfg)
        run_dir = Path(resume).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(int(cfg.trainer.seed))
    threads = cfg.trainer.num_threads
    if threads is None and cfg.trainer.batch_size < 256:
        threads = 1  # tiny tensors: threading only adds overhead (and fights parallel jobs)
    if threads:
        torch.set_num_threads(int(threads))
    run = build(cfg)
    t_cfg, ctrl, sim = cfg.trainer, run.controller, run.sim
    plant = run.plant
    n, m, N, B = plant.state_dim, plant.input_dim, plant.integrated_dim, t_cfg.batch_size
    R = min(B, max(1, int(cfg.logger.robots_logged)))
    dtype, device = sim.x.dtype, sim.x.device
    rec = Recorder(
        t_cfg.record_every,
        run.steps // t_cfg.record_every + 1,
        B,
        R,
        N,
        n,
        m,
        *(w.shape[1] for w in _weights(ctrl, sim.x)),
        dtype,
        device,
    )
    # accumulators: row 0 the control energy, row 1 the realised discounted cost of (8)
    acc = torch.zeros(2, B, dtype=dtype, device=device)
    energy = acc[0]
    spec = cost_spec(cfg, n, m, plant.delay)
    max_u = torch.zeros(B, dtype=dtype, device=device)
    diverged_at = torch.full((B,), float("nan"), dtype=torch.float64)
    start, wall_before = 0, 0.0
    if ckpt is not None:
        start = _restore(ckpt, run, rec)
        acc.copy_(ckpt["acc"])
        max_u.copy_(ckpt["max_u"])
        diverged_at = ckpt["diverged_at"].clone()
        wall_before = float(ckpt["wall_time_s"])
        torch.set_rng_state(ckpt["rng"])
        if bool(torch.isfinite(diverged_at).any()):
            ctrl.diverged_mask = ~torch.isfinite(diverged_at).to(device)
    else:
        rec.record(sim.t, sim.x, ctrl.reference(sim.t), sim.u, *_weights(ctrl, sim.x), n)
    fused, backend = _backend(cfg, sim)  # (a config error here: before the run starts)
    logger = make_logger(cfg, run_dir, start)
    if logger is not None and start == 0:
        write_hparams_start(logger, cfg)
        logger.add_text("config", "```yaml\n" + OmegaConf.to_yaml(cfg) + "```", 0)

    stop = _Stop()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    status = "ok"
    from tqdm import tqdm

    bar = tqdm(
        total=run.steps,
        initial=start,
        unit="step",
        disable=not t_cfg.progress,
        dynamic_ncols=True,
        mininterval=0.5,
        file=sys.stderr,
    )
    dt, log_every, rec_every = t_cfg.dt, t_cfg.log_every, t_cfg.record_every
    ck_every = t_cfg.checkpoint_every
    loop_t0, loop_steps = None, 0
    thr = float(t_cfg.divergence_threshold)
    # the fused loop runs whole intervals between the loop's events (logs, checkpoints),
    # writing the records as it goes (compile_chunk divides gcd(rec, log, checkpoint))
    chunk = math.gcd(log_every, ck_every or log_every)
    compile_s = 0.0
    try:
        step = start
        while step < run.steps:
            if fused is None:
                t_n = sim.t
                u = sim.step()
                M.add_step_energy(energy, u, dt)
                if spec is not None:
                    M.add_step_cost(acc[1], _utility_of(ctrl, spec), t_n, spec.chi, dt)
                torch.maximum(max_u, u.abs().amax(-1), out=max_u)
                k = step + 1
            else:
                c = min(chunk - step % chunk, run.steps - step)
                t_c = time.perf_counter()
                u = fused.advance(c, acc, max_u, rec)
                if loop_t0 is None:
                    compile_s = time.perf_counter() - t_c
                k = step + c
            if loop_t0 is None:
                loop_t0 = time.perf_counter()  # the first step/chunk (warm-up) is not timed
            else:
                loop_steps += k - step
            step = k
            if fused is None and k % rec_every == 0:
                rec.record(sim.t, sim.x, ctrl.reference(sim.t), u, *_weights(ctrl, sim.x), n)
            if k % log_every == 0 or k == run.steps:
                newly = _guard(sim, ctrl, diverged_at, thr, sim.t)
                if newly and bool(torch.isfinite(diverged_at).all()):
                    status = "diverged"
                    break
                err = log_step(logger, cfg, ctrl, sim, k, B, _weights(ctrl, sim.x))
                bar.set_postfix_str(f"|z|={err:.2e}", refresh=False)
                bar.update(k - bar.n)
            if ck_every and k % ck_every == 0 and k < run.steps:
                _save_checkpoint(
                    run_dir,
                    cfg,
                    run,
                    rec,
                    k,
                    acc,
                    max_u,
                    diverged_at,
                    wall_before + _elapsed(loop_t0),
                )
            if stop.signal is not None:
                raise Interrupted
    except Interrupted:
        status = "interrupted"
    finally:
        bar.close()
        for s, h in old.items():
            signal.signal(s, h)
    k_done = sim.n
    loop_wall = _elapsed(loop_t0)
    if status != "diverged":
        _save_checkpoint(
            run_dir, cfg, run, rec, k_done, acc, max_u, diverged_at, wall_before + loop_wall
        )
    if bool(torch.isfinite(diverged_at).any()) and status == "ok":
        status = "partially_diverged"
    metrics = compute_metrics(
        cfg,
        run,
        rec,
        acc,
        max_u,
        diverged_at,
        status,
        wall_before + loop_wall,
        loop_steps / loop_wall if loop_wall else 0.0,
    )
    traj = rec.numpy()
    save_npz(
        run_dir / "trajectory.npz",
        **traj,
        state_names=np.array(plant.state_names),
        state_units=np.array(plant.state_units),
    )
    if status in ("ok", "partially_diverged"):
        metrics.update(value_check(cfg, ctrl, build))
        metrics.update(_optimum_metrics(cfg, run, metrics))
        metrics["status"] = status = _judge(cfg, metrics, rec, status)
    metrics["backend"] = backend
    metrics["layout"] = fused.layout if fused is not None else "batch"
    metrics["shards"] = fused.shards if fused is not None else 1
    metrics["workers"] = fused.workers if fused is not None else 1  # threads on the shards
    metrics["warmup_s"] = compile_s  # the first chunk (the compilation with backend=compiled)
    save_json(run_dir / "metrics.json", metrics)
    if t_cfg.figures and rec.k > 1:
        from .plots import save_figures

        figs = save_figures(
            run_dir, traj, plant.state_names, plant.state_units, cfg.controller.eps, metrics
        )
        if logger is not None:
            for name, fig in figs.items():
                logger.add_figure(f"figures/{name}", fig, k_done, close=False)
    if logger is not None:
        write_hparams_end(logger, metrics, k_done)
        logger.flush()
        logger.close()
    if status == "interrupted":
        code = 130 if stop.signal == signal.SIGINT else 143
        print(
            f"interrupted at t={sim.t:.3f} s; resume with trainer.resume={run_dir}", file=sys.stderr
        )
        raise SystemExit(code)
    if status == "diverged":
        print(f"every robot diverged; the last good checkpoint is in {run_dir}", file=sys.stderr)
        raise SystemExit(3)
    return metrics


def _backend(cfg: DictConfig, sim: Simulator):
    """``(FusedLoop or None, the backend used)`` for ``trainer.backend``: ``auto`` takes the
    fused loop where it supports the run (:meth:`FusedLoop.supports`), else the eager one;
    ``fused``/``compiled`` on a run it does not support is a config error with the reason."""
    from .fused import FusedLoop

    want = cfg.trainer.backend
    if want == "eager":
        return None, "eager"
    why = FusedLoop.supports(sim)
    if why:
        if want == "auto":
            return None, "eager"
        raise ConfigError("trainer.backend", want, f"not for this run: {why}; use eager or auto")
    compiled = want == "compiled"
    shards = cfg.trainer.get("shards")
    t = cfg.trainer
    try:
        fused = FusedLoop(
            sim,
            compile=compiled,
            chunk=int(t.compile_chunk),
            shards=shards,
            # the training loop's calls: one per interval between logs and checkpoints
            call_steps=math.gcd(int(t.log_every), int(t.checkpoint_every or t.log_every)),
        )
    except ValueError as e:  # shards the loop cannot take (a small batch, no loop of steps)
        if shards is None:
            raise
        raise ConfigError("trainer.shards", shards, str(e)) from None
    return fused, "compiled" if fused.compile else "fused"  # (no compiler here: fused)


def _weights(ctrl, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(w_c, w_a)`` ``[B, l]`` of a learning controller; ``[B, 0]`` for a baseline."""
    if ctrl.critic is None:
        empty = like.new_empty(like.shape[0], 0)
        return empty, empty
    return ctrl.critic.weight, ctrl.actor.weight


@dataclass
class CostSpec:
    """The cost (8)-(9) a run is measured by: ``Q1, Q2 [n, n]``, diagonal ``R [m, m]``,
    ``eps``, the discount ``chi`` (1/s) and the delay estimate of the ``Q2`` term (s)."""

    Q1: torch.Tensor
    Q2: torch.Tensor
    R: torch.Tensor
    eps: float
    chi: float
    delay_estimate: float


def cost_spec(cfg: DictConfig, n: int, m: int, delay: float) -> CostSpec | None:
    """The learning controller's own cost, or for a baseline the root ``cost`` node
    (``Q``, ``R``, ``chi``; no delayed term), or None (a baseline with no ``cost``: it
    reports no realised cost and no optimum)."""
    from .systems.base import as_matrix

    c = cfg.controller
    if is_adp(cfg):
        t1 = delay if c.get("delay_estimate") is None else float(c.delay_estimate)
        q, q2, r, chi = c.Q, c.Q_delay, c.R, c.chi
    elif cfg.get("cost") is not None:
        t1, q, q2, r, chi = 0.0, cfg.cost.Q, 0.0, cfg.cost.R, cfg.cost.chi
    else:
        return None
    return CostSpec(
        as_matrix(_plain(q), n, n, "Q"),
        as_matrix(_plain(q2), n, n, "Q_delay"),
        as_matrix(_plain(r), m, m, "R"),
        float(c.eps),
        float(chi),
        float(t1),
    )


def _utility_of(ctrl, spec: CostSpec) -> torch.Tensor:
    """The utility of (8) at the step just taken: the learning controller's own of the
    applied input (``r_applied``); for a baseline ``z^T Q1 z + U(u)`` of its ``z`` and
    ``u`` with the spec's weights (:func:`~ftadp_torch.cost.quadratic`,
    :func:`~ftadp_torch.cost.saturation_cost`, the functions the controller uses)."""
    last = ctrl.last
    if "r_applied" in last:
        return last["r_applied"]
    from .cost import quadratic, saturation_cost

    z, u = last["z"], last["u"]
    return quadratic(z, spec.Q1.to(z)) + saturation_cost(u, spec.eps, spec.R.to(u))


def _elapsed(t0: float | None) -> float:
    return 0.0 if t0 is None else time.perf_counter() - t0


def _check_resumable(saved: DictConfig, cfg: DictConfig) -> None:
    a = OmegaConf.to_container(saved, resolve=True)
    b = OmegaConf.to_container(cfg, resolve=True)
    for d in (a, b):
        d.get("trainer", {}).pop("resume", None)
        d.get("trainer", {}).pop("progress", None)
        d.pop("hydra", None)
    for key in sorted(set(a) | set(b)):
        if a.get(key) != b.get(key):
            raise ConfigError(
                "trainer.resume",
                cfg.trainer.resume,
                f"the run was made with a different '{key}' config; resume with the same overrides",
            )


def _guard(
    sim: Simulator, ctrl: FTADPController, diverged_at: torch.Tensor, thr: float, t: float
) -> bool:
    """Mark robots whose state or weights are non-finite or beyond ``thr``; freezes their
    learning. Returns whether any robot diverged now."""

    def bad(v: torch.Tensor) -> torch.Tensor:
        return (~torch.isfinite(v) | (v.abs() > thr)).any(-1)

    w_c, w_a = _weights(ctrl, sim.x)
    now = bad(sim.x) | bad(w_c) | bad(w_a)
    now = now.cpu() & ~torch.isfinite(diverged_at)
    if not bool(now.any()):
        return False
    diverged_at[now] = t
    ctrl.diverged_mask = ~torch.isfinite(diverged_at).to(sim.x.device)
    return True


# --------------------------------------------------------------------------- checkpoints
def _save_checkpoint(
    run_dir: Path,
    cfg: DictConfig,
    run: Run,
    rec: Recorder,
    step: int,
    acc,
    max_u,
    diverged_at,
    wall: float,
) -> None:
    ctrl = run.controller
    state = {
        "step": step,
        "config": OmegaConf.to_container(cfg, resolve=True),
        "sim": run.sim.state_dict(),
        "controller": ctrl.state_dict(),
        "controller_buffers": ctrl.buffers_state(),
        "critic_opt": None if ctrl.critic_opt is None else ctrl.critic_opt.state_dict(),
        "actor_opt": None if ctrl.actor_opt is None else ctrl.actor_opt.state_dict(),
        "basis_opt": None if ctrl.basis_opt is None else ctrl.basis_opt.state_dict(),
        "last": {k: v.clone() for k, v in ctrl.last.items()},
        "recorder": rec.state(),
        "acc": acc.cpu(),
        "max_u": max_u.cpu(),
        "diverged_at": diverged_at.clone(),
        "rng": torch.get_rng_state(),
        "wall_time_s": wall,
    }
    save_torch(run_dir / CHECKPOINT, state)


def _restore(ckpt: dict, run: Run, rec: Recorder) -> int:
    ctrl = run.controller
    ctrl.load_state_dict(ckpt["controller"])
    ctrl.load_buffers_state(ckpt["controller_buffers"])
    if ctrl.critic_opt is not None:
        ctrl.critic_opt.load_state_dict(ckpt["critic_opt"])
        ctrl.actor_opt.load_state_dict(ckpt["actor_opt"])
    if ctrl.basis_opt is not None and ckpt["basis_opt"] is not None:
        ctrl.basis_opt.load_state_dict(ckpt["basis_opt"])
    ctrl.last = {k: v.to(ctrl.R.device) for k, v in ckpt["last"].items()}
    run.sim.load_state_dict(ckpt["sim"])
    rec.load(ckpt["recorder"])
    return int(ckpt["step"])


# --------------------------------------------------------------------------- metrics
def _nan_to_none(v: float) -> float | None:
    return None if not math.isfinite(v) else float(v)


def compute_metrics(
    cfg: DictConfig,
    run: Run,
    rec: Recorder,
    acc: torch.Tensor,
    max_u: torch.Tensor,
    diverged_at: torch.Tensor,
    status: str,
    wall: float,
    steps_per_s: float,
) -> dict:
    """The figures of SPEC section 7 (means over the batch, ``per_robot`` beside them)."""
    d = rec.numpy()
    t = torch.from_numpy(d["t"])
    err = torch.from_numpy(d["err"]).to(torch.float64)  # [K, B]
    frac = float(cfg.trainer.tail_fraction)
    rms = M.tail_rms(err, frac)
    mx = M.tail_max(err, frac)
    ok = ~torch.isfinite(diverged_at)
    ctrl = run.controller
    B = err.shape[1]
    energy = acc[0]

    def mean(v: torch.Tensor) -> float | None:
        v = v.to(torch.float64)[ok]
        return _nan_to_none(float(v.mean())) if v.numel() else None

    def per(v: torch.Tensor) -> list:
        return [_nan_to_none(float(x)) for x in v.to(torch.float64)]

    settle: dict[str, Any] = {}
    settle_per: dict[str, list] = {}
    for delta in cfg.trainer.settle_deltas:
        ts = M.settling_time(t, err, float(delta))
        key = f"{float(delta):g}"
        settle_per[key] = per(ts)
        vals = ts[ok]
        settle[key] = (
            None if vals.numel() == 0 or bool(torch.isnan(vals).any()) else float(vals.mean())
        )
    out: dict[str, Any] = {
        "status": status,
        "t_final": float(t[-1]) if t.numel() else 0.0,
        "rms_error_tail": mean(rms),
        "max_error_tail": mean(mx),
        "settling_time": settle,
        "control_energy": mean(energy.cpu()),
        "max_abs_u": mean(max_u.cpu()),
        "max_abs_u_all": _nan_to_none(float(max_u.max())),
        "u_below_eps": bool((max_u < ctrl.eps).all()),
        # of the recorded robots (logger.robots_logged), at the recorder's samples
        "saturation_fraction": _nan_to_none(
            float(M.saturation_fraction(torch.from_numpy(d["u"]), ctrl.eps).mean())
        )
        if d["u"].size
        else None,
        "eps": ctrl.eps,
        "kappa": ctrl.kappa,
        "b": ctrl.b,
        "batch_size": B,
        "n_diverged": int((~ok).sum()),
        "wall_time_s": wall,
        "steps_per_s": steps_per_s,
        "robot_steps_per_s": steps_per_s * B,
        # the closed loop's wall time per step (controller, plant, logging), ms
        "ms_per_step": 1e3 / steps_per_s if steps_per_s else None,
        "controller": type(ctrl).__name__,
        "per_robot": {
            "rms_error_tail": per(rms),
            "max_error_tail": per(mx),
            "settling_time": settle_per,
            "control_energy": per(energy.cpu()),
            "max_abs_u": per(max_u.cpu()),
            "diverged_at": per(diverged_at),
        },
    }
    if cost_spec(cfg, ctrl.n, ctrl.m, run.plant.delay) is not None:
        out["cost"] = mean(acc[1].cpu())
        out["per_robot"]["cost"] = per(acc[1].cpu())
    if ctrl.critic is not None:
        w_c, w_a = ctrl.critic.weight.detach().cpu(), ctrl.actor.weight.detach().cpu()
        out["critic_weights"] = w_c.tolist()
        out["actor_weights"] = w_a.tolist()
        rank = ctrl.replay_rank()
        if rank is not None:
            out["replay_rank"] = per(rank.cpu())
            out["n_features"] = ctrl.critic.n_features
        if ctrl.share_basis:  # w_a and w_c weigh the same features
            gap = M.relative_gap(w_a.double(), w_c.double())
            out["actor_critic_gap"] = mean(gap)
            out["per_robot"]["actor_critic_gap"] = per(gap)
        # the drift over the last fifth, of the robots whose weights are recorded
        for name in ("w_c", "w_a"):
            w = torch.from_numpy(d[name]).to(torch.float64)
            w = w[torch.isfinite(w).all(-1).all(-1)]
            key = "critic_drift" if name == "w_c" else "actor_drift"
            out[key] = _nan_to_none(float(M.drift(w).mean())) if w.shape[0] > 1 else None
    optimum = _optimum(cfg, ctrl)
    if optimum is not None:
        w_star = torch.tensor(optimum, dtype=torch.float64)
        res = {"optimal_weights": optimum}
        for name, w in (("critic", ctrl.critic.weight), ("actor", ctrl.actor.weight)):
            w = w.detach().cpu().to(torch.float64)
            res[f"{name}_rel_error"] = per((w - w_star).norm(dim=-1) / w_star.norm())
            res[f"{name}_max_abs_error"] = per((w - w_star).abs().amax(-1))
        basis = ctrl.critic.basis
        if getattr(basis, "degree", None) == getattr(basis, "min_degree", None) == 2:
            # the optimum's value is positive definite: the learned one must be too
            P = basis.weights_to_matrix(ctrl.critic.weight.detach().cpu().to(torch.float64))
            res["critic_min_eigenvalue"] = per(torch.linalg.eigvalsh(P)[..., 0])
        out["optimum"] = res
    return out


def _judge(cfg: DictConfig, metrics: dict, rec: Recorder, status: str) -> str:
    """The run's status after its figures: ``unstable`` where the error of a robot that
    did not diverge grew (its maximum over the last tenth of the run above ten times that
    over the first tenth and above 1), ``critic_indefinite`` where a check of SPEC section
    9 learned a value that is not positive definite (the optimum's is)."""
    err = torch.from_numpy(rec.numpy()["err"]).to(torch.float64)
    K = err.shape[0]
    if K >= 10:
        head = err[: max(1, K // 10)].amax(0)
        tail = err[K - max(1, K // 10) :].amax(0)
        fin = torch.isfinite(tail)
        gone = metrics.get("per_robot", {}).get("diverged_at")
        if gone is not None:  # a robot the guard stopped is diverged, not unstable
            fin &= torch.tensor([g is None for g in gone])
        if bool((fin & (tail > 10 * head) & (tail > 1.0)).any()):
            return "unstable"
    opt = metrics.get("optimum")
    if opt is not None and opt.get("critic_min_eigenvalue") is not None:
        if min(opt["critic_min_eigenvalue"]) <= 0:
            return "critic_indefinite"
    return status


def optimum_of(cfg: DictConfig, x0: torch.Tensor):
    """``J*`` (:func:`ftadp_torch.optimum.solve`) of a run's config from the controlled
    initial state ``x0 [n]``: the true plant, the controller's cost (Q1, Q2, R, eps, chi,
    the delay estimate), the run's horizon; the best of ``trainer.optimum.starts``."""
    from .optimum import solve

    t = cfg.trainer
    plant = _instantiate(cfg.system, "system")
    reference = _instantiate(cfg.reference, "reference")
    spec = cost_spec(cfg, plant.state_dim, plant.input_dim, plant.delay)
    if spec is None:
        raise ConfigError("cost", None, "a baseline needs the root cost node for J*")
    best = None
    for gain in t.optimum.starts:
        sol = solve(
            plant,
            reference,
            x0=x0.detach().cpu().to(torch.float64),
            horizon=float(t.t_final),
            eps=spec.eps,
            Q1=spec.Q1,
            Q2=spec.Q2,
            R=spec.R,
            chi=spec.chi,
            delay_estimate=spec.delay_estimate,
            h=float(t.optimum.h),
            tail_fraction=float(t.tail_fraction),
            guess_gain=float(gain),
        )
        if sol.success and (best is None or sol.cost < best.cost):
            best = sol
    return best


def _optimum_metrics(cfg: DictConfig, run: Run, metrics: dict) -> dict:
    """``optimal_cost`` (J* for robot 0's initial state) and ``optimality_gap``
    ``(cost - J*) / J*`` of robot 0, where ``trainer.optimum.enabled``."""
    if not cfg.trainer.optimum.enabled or metrics.get("cost") is None:
        return {}
    summary = _cached_optimum(cfg, run)
    if summary is None:
        return {"optimal_cost": None, "optimum_solution": "no start converged"}
    j_star = summary["optimal_cost"]
    cost0 = metrics["per_robot"]["cost"][0]
    return {
        "optimal_cost": j_star,
        "optimality_gap": None if cost0 is None else (cost0 - j_star) / j_star,
        "optimum_solution": summary,
    }


def _cached_optimum(cfg: DictConfig, run: Run) -> dict | None:
    """:func:`optimum_of`'s summary, kept on disk under the problem's hash (the plant,
    reference and cost configs, ``x0``, horizon, interval and starts): the jobs of a
    comparison that share an initial state solve it once.  The folder is
    ``$FTADP_CACHE`` or ``$XDG_CACHE_HOME/ftadp_torch`` (``~/.cache/ftadp_torch``)."""
    import hashlib
    import json
    import os

    from .io import save_json

    p = run.plant
    spec = cost_spec(cfg, p.state_dim, p.input_dim, p.delay)
    q2 = bool(spec.Q2.any())
    key = {
        "system": OmegaConf.to_container(cfg.system, resolve=True),
        "reference": OmegaConf.to_container(cfg.reference, resolve=True),
        "cost": [
            spec.Q1.tolist(),
            spec.Q2.tolist(),
            spec.R.tolist(),
            spec.eps,
            spec.chi,
            spec.delay_estimate if q2 else 0.0,
        ],  # fmt: skip
        "x0": run.x0[0].detach().cpu().to(torch.float64).tolist(),
        "horizon": float(cfg.trainer.t_final),
        "h": float(cfg.trainer.optimum.h),
        "starts": [float(g) for g in cfg.trainer.optimum.starts],
        "tail_fraction": float(cfg.trainer.tail_fraction),
    }
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:24]
    root = os.environ.get("FTADP_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "ftadp_torch"
    )
    path = Path(root) / "optimum" / f"{digest}.json"
    if path.exists():
        return json.loads(path.read_text())
    sol = optimum_of(cfg, run.x0[0])
    if sol is None:
        return None
    summary = sol.summary()
    save_json(path, summary)
    return summary


def _optimum(cfg: DictConfig, ctrl: FTADPController) -> list[float] | None:
    """The known optimal weights of the SPEC section 9 checks (``check.optimum``)."""
    check = cfg.get("check")
    if check is None or ctrl.critic is None:
        return None
    if check.optimum == "riccati":
        from scipy.linalg import solve_continuous_are

        A = np.array(_plain(cfg.system.A), dtype=float)
        Bm = np.array(_plain(cfg.system.B), dtype=float).reshape(A.shape[0], -1)
        Q = ctrl.Q1.cpu().numpy()
        R = ctrl.R.cpu().numpy()
        P = solve_continuous_are(A - ctrl.chi / 2 * np.eye(A.shape[0]), Bm, Q, R)
        basis = ctrl.critic.basis
        return (ctrl.kappa * basis.matrix_to_weights(torch.tensor(P))).tolist()
    return [float(v) for v in check.optimum]
