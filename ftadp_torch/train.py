"""The trainer: build a run from its config, run the batched closed loop, log, save.

``ftadp-train [overrides]`` (:mod:`ftadp_torch.cli`) is a thin ``@hydra.main`` over :func:`train`.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from . import metrics as M
from .build import base_state, build
from .checkpoints import CHECKPOINT, check_resumable, restore_checkpoint, save_checkpoint
from .class_optimum import class_metrics
from .config import ConfigError, validate
from .controller import FTADPController
from .episodes import (
    LineSearch,
    evaluate_last_policy,
    greedy_gap,
    mean_cost,
    next_episode,
    policy_costs,
    policy_moves,
    record_episode,
)
from .graphs import loop_mode
from .io import save_json, save_npz
from .run_metrics import (
    compute_metrics,
    cost_spec,
    judge,
    nan_to_none,
    optimum_metrics,
    utility_of,
    weights_of,
)
from .samples import Recorder
from .schemas import EPISODE_GUARD
from .sim import Simulator, n_steps
from .tblog import log_step, make_logger, write_hparams_end, write_hparams_start
from .value_check import value_check


class Interrupted(Exception):
    pass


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
    from .compile_fixes import switched

    threads = torch.get_num_threads()
    try:
        with switched(bool(cfg.trainer.get("compile_fixes", True))):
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
        check_resumable(saved, cfg)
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
        *(w.shape[1] for w in weights_of(ctrl, sim.x)),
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
        start = restore_checkpoint(ckpt, run, rec)
        acc.copy_(ckpt["acc"])
        max_u.copy_(ckpt["max_u"])
        diverged_at = ckpt["diverged_at"].clone()
        wall_before = float(ckpt["wall_time_s"])
        torch.set_rng_state(ckpt["rng"])
        if bool(torch.isfinite(diverged_at).any()):
            ctrl.diverged_mask = ~torch.isfinite(diverged_at).to(device)
    else:
        rec.record(sim.t, sim.x, ctrl.reference(sim.t), sim.u, *weights_of(ctrl, sim.x), n)
    # (a config error here: before the run starts)
    steps = (run.steps - start) * int(t_cfg.episodes)
    fused, backend = _backend(cfg, sim, steps, spec)
    compiles = _compiles(cfg, sim, steps)  # the evaluators' too: they step as the run would
    episodes = int(t_cfg.episodes)
    episode_cost: list[float] = []  # the mean cost (8) of each episode before the last
    # policy iteration (trainer.improve_every): the policies, robot 0's actor weights
    policies = [ctrl.actor.weight[0].detach().clone()] if t_cfg.improve_every else []
    # trainer.improve_by=off_policy: the episodes since the last improvement (Gamma, u,
    # keep), and up to trainer.episode_memory earlier ones
    data: list | None = [] if t_cfg.get("improve_by", "critic") == "off_policy" else None
    left_out: list[int] = []  # per episode: the robots left out of the improvement
    fractions = t_cfg.get("improve_search")
    search = None
    if fractions is not None:
        search = LineSearch(cfg, run.x0[0].tolist(), fractions, compile=compiles)
    shrunk = [] if t_cfg.get("improve_shrink", False) else None  # each step's fraction taken
    # each shared one-step improvement's greedy step: its standard error by split halves
    one_step = search is None and int(t_cfg.get("improve_iterations", 1)) == 1
    shared = data is not None and bool(t_cfg.get("improve_shared", False)) and sim.batch >= 2
    step_noise: list | None = [] if shared and one_step else None
    if episodes > 1 and fused is None:
        from .fused import FusedLoop

        why = FusedLoop.supports(sim) or f"trainer.backend={t_cfg.backend}"
        raise ConfigError("trainer.episodes", episodes, f"> 1 needs the fused loop, not: {why}")
    logger = make_logger(cfg, run_dir, start)
    if logger is not None and start == 0:
        write_hparams_start(logger, cfg)
        logger.add_text("config", "```yaml\n" + OmegaConf.to_yaml(cfg) + "```", 0)

    # the generic step's autograd mode (a trained basis's optimizer forms its gradient)
    trains_basis = getattr(ctrl, "basis_opt", None) is not None
    stop = _Stop()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    status = "ok"
    from tqdm import tqdm

    bar = tqdm(
        total=run.steps * episodes,
        initial=start,
        unit="step",
        disable=not t_cfg.progress,
        dynamic_ncols=True,
        mininterval=0.5,
        file=sys.stderr,
        # what the loop is doing: the compiled one says so while its first call compiles
        desc="compiling" if backend == "compiled" else backend,
    )
    dt, log_every, rec_every = t_cfg.dt, t_cfg.log_every, t_cfg.record_every
    ck_every = t_cfg.checkpoint_every
    loop_t0, loop_steps = None, 0
    thr = float(t_cfg.divergence_threshold)
    # the fused loop runs whole intervals between the loop's events (logs, checkpoints),
    # writing the records as it goes (compile_chunk divides gcd(rec, log, checkpoint))
    chunk = math.gcd(log_every, ck_every or log_every)
    compile_s = 0.0

    def checkpoint(k: int, wall: float) -> None:  # the run as it is at step k
        save_checkpoint(run_dir, cfg, run, rec, k, acc, max_u, diverged_at, wall)

    try:
        for episode in range(episodes):
            if episode:  # the next episode: the run again from x0, the weights as they are
                episode_cost.append(mean_cost(acc, diverged_at))
                last = episode == episodes - 1
                explore = not last
                if next_episode(
                    cfg,
                    run,
                    fused,
                    rec,
                    acc,
                    max_u,
                    explore,
                    episode,
                    data,
                    left_out,
                    search,
                    shrunk,
                    step_noise,
                ):
                    policies.append(ctrl.actor.weight[0].detach().clone())
            step = start if episode == 0 else 0
            base = episode * run.steps  # the steps of the episodes before (logs, bar)
            while step < run.steps:
                if fused is None:
                    t_n = sim.t
                    with loop_mode(False, trains_basis):
                        u = sim.step()
                    M.add_step_energy(energy, u, dt)
                    if spec is not None:
                        M.add_step_cost(acc[1], utility_of(ctrl, spec), t_n, spec.chi, dt)
                    torch.maximum(max_u, u.abs().amax(-1), out=max_u)
                    k = step + 1
                else:
                    c = min(chunk - step % chunk, run.steps - step)
                    t_c = time.perf_counter()
                    if loop_t0 is None and backend == "compiled":
                        bar.refresh()  # "compiling", shown before the call that compiles
                    u = fused.advance(c, acc, max_u, rec)
                    if loop_t0 is None:
                        compile_s = time.perf_counter() - t_c
                        if backend == "compiled":
                            bar.set_description_str(f"compiled ({compile_s:.1f} s to compile)")
                    k = step + c
                if loop_t0 is None:
                    loop_t0 = time.perf_counter()  # the first step/chunk (warm-up) is not timed
                else:
                    loop_steps += k - step
                step = k
                if fused is None and k % rec_every == 0:
                    rec.record(sim.t, sim.x, ctrl.reference(sim.t), u, *weights_of(ctrl, sim.x), n)
                if k % log_every == 0 or k == run.steps:
                    newly = _guard(sim, ctrl, diverged_at, thr, sim.t)
                    if newly and bool(torch.isfinite(diverged_at).all()):
                        status = "diverged"
                        break
                    err = log_step(logger, cfg, ctrl, sim, base + k, B, weights_of(ctrl, sim.x))
                    bar.set_postfix_str(f"|z|={err:.2e}", refresh=False)
                    bar.update(base + k - bar.n)
                if ck_every and k % ck_every == 0 and k < run.steps:
                    checkpoint(k, wall_before + _elapsed(loop_t0))
                if stop.signal is not None:
                    raise Interrupted
            if status == "diverged":
                break
    except Interrupted:
        status = "interrupted"
    finally:
        bar.close()
        for s, h in old.items():
            signal.signal(s, h)
    k_done = sim.n
    loop_wall = _elapsed(loop_t0)
    greedy = noise = None
    if data is not None and status == "ok":  # the critic: the value of the last policy
        left_out.append(record_episode(ctrl, rec, data, t_cfg.get("episode_guard", EPISODE_GUARD)))
        greedy, noise = evaluate_last_policy(cfg, ctrl, data)
    if status != "diverged":
        checkpoint(k_done, wall_before + loop_wall)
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
    if greedy is not None:  # how far the last policy is from greedy for its own value
        g = greedy_gap(ctrl, greedy)
        metrics["greedy_gap"] = nan_to_none(g["greedy_gap"])
        metrics["per_robot"]["greedy_gap"] = [nan_to_none(v) for v in g["per_robot"]]
        if noise is not None:  # the step's sampling error, by split halves of the batch
            metrics["greedy_gap_noise"] = nan_to_none(noise)
    traj = rec.numpy()
    save_npz(
        run_dir / "trajectory.npz",
        **traj,
        state_names=np.array(plant.state_names),
        state_units=np.array(plant.state_units),
    )
    if policies:  # each policy's actor weights [K + 1, l_a] (robot 0's), kept on a diverged
        # run too, so that any of them can be run again; the moves between them
        metrics.update(policy_moves(policies))
        if search is not None:  # the fraction of each improvement's step taken
            metrics["policy_step"] = search.steps
        elif shrunk is not None:
            metrics["policy_step"] = shrunk
        if step_noise is not None:  # each greedy step's standard error (policy_move's, whole)
            metrics["policy_move_noise"] = [nan_to_none(v) for v in step_noise]
        save_npz(run_dir / "policies.npz", actor=torch.stack(policies).double().cpu().numpy())
    if status in ("ok", "partially_diverged"):
        metrics.update(value_check(cfg, ctrl, build, fused, rec))
        metrics.update(optimum_metrics(cfg, run, metrics))
        metrics.update(class_metrics(cfg, run.x0[0].tolist(), metrics))
        if policies:
            start = run.x0[0].tolist()
            metrics.update(policy_costs(cfg, start, policies, compile=compiles))
            x0 = base_state(cfg.trainer, len(start)).tolist()
            if x0 != start:  # robot 0 starts off trainer.x0: each policy from x0 itself too
                metrics.update(policy_costs(cfg, x0, policies, "policy_cost_x0", compiles))
        metrics["status"] = status = judge(cfg, metrics, rec, status)
    if episodes > 1:  # the learning curve: each episode's mean cost, the last one's too
        metrics["episode_cost"] = episode_cost + [metrics.get("cost")]
        if data is not None:  # how many robots each episode left out of the improvement
            metrics["episode_left_out"] = left_out
        if logger is not None:
            for e, c in enumerate(metrics["episode_cost"]):
                if c is not None:
                    logger.add_scalar("episode/cost", c, e)
            for tag, key in (
                ("policy/cost", "policy_cost"),
                ("policy/cost_x0", "policy_cost_x0"),
                ("policy/rms_error_tail", "policy_rms_error_tail"),
                ("policy/rms_error_tail_x0", "policy_rms_error_tail_x0"),
            ):
                for i, c in enumerate(metrics.get(key, [])):
                    if c is not None:  # (a diverged policy's is None)
                        logger.add_scalar(tag, c, i)
            for i, v in enumerate(metrics.get("policy_move", [])):
                if v is not None:
                    logger.add_scalar("policy/move", v, i + 1)
            for i, v in enumerate(metrics.get("policy_move_noise", [])):
                if v is not None:
                    logger.add_scalar("policy/move_noise", v, i + 1)
            for e, v in enumerate(metrics.get("episode_left_out", [])):
                logger.add_scalar("episode/left_out", v, e)
    metrics["backend"] = backend
    metrics["layout"] = fused.layout if fused is not None else "batch"
    metrics["shards"] = fused.shards if fused is not None else 1
    metrics["workers"] = fused.workers if fused is not None else 1  # threads on the shards
    metrics["warmup_s"] = compile_s  # the first chunk (the compilation with backend=compiled)
    save_json(run_dir / "metrics.json", metrics)
    if t_cfg.figures and rec.k > 1:
        from .plots import figure_image, save_figures

        figs = save_figures(
            run_dir, traj, plant.state_names, plant.state_units, cfg.controller.eps, metrics
        )
        if logger is not None:  # the pixels the PNG was drawn from (not drawn again)
            for name, fig in figs.items():
                logger.add_image(f"figures/{name}", figure_image(fig), k_done, dataformats="HWC")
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


def _backend(cfg: DictConfig, sim: Simulator, steps: int, spec=None):
    """``(the loop or None, the backend used)`` for ``trainer.backend``: ``auto`` takes the
    fused loop where it supports the run (:meth:`FusedLoop.supports`; a baseline's,
    :class:`~ftadp_torch.baseline_loop.BaselineLoop`), compiled where that pays
    (:func:`_compile_pays`), else the eager one; ``fused``/``compiled`` on a run it
    does not support is a config error with the reason."""
    from .baseline_loop import BaselineLoop
    from .fused import FusedLoop

    want = cfg.trainer.backend
    if want == "eager":
        return None, "eager"
    compiled = _compiles(cfg, sim, steps)
    if BaselineLoop.supports(sim) == "":  # a baseline: its own fused loop
        if want == "auto" and not compiled:  # (eagerly the generic step is the faster)
            return None, "eager"
        t = cfg.trainer
        loop = BaselineLoop(sim, compile=compiled, chunk=int(t.compile_chunk), spec=spec)
        return loop, "compiled" if compiled else "fused"
    why = FusedLoop.supports(sim)
    if why:
        if want == "auto":
            return None, "eager"
        raise ConfigError("trainer.backend", want, f"not for this run: {why}; use eager or auto")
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


def _compiles(cfg: DictConfig, sim: Simulator, steps: int) -> bool:
    """The run's verdict: ``trainer.backend=compiled``, or ``auto`` where compiling pays
    (:func:`_compile_pays`).  :func:`_backend` compiles the run's loop by it where the
    fused loop takes the run, and the policy evaluators (``policy_cost``, the line
    search) compile theirs by it, so that they step as the run would."""
    want = cfg.trainer.backend
    return want == "compiled" or (want == "auto" and _compile_pays(cfg, sim, steps))


def _compile_pays(cfg: DictConfig, sim: Simulator, steps: int) -> bool:
    """Whether ``backend=auto`` compiles (:func:`~ftadp_torch.toolchain.compile_pays`)
    the steps that would run eagerly: the run's ``steps`` and, where it runs, the value
    check's horizon, which then runs on the run's compiled graph.  The default, 30000
    steps, compiles the default run (15000 + 30000), whose first run on a cold cache
    then costs what the eager one does and later runs a fraction of it."""
    from .toolchain import compile_pays

    t = cfg.trainer
    vc = t.value_check
    check = 0
    if int(vc.samples) > 0 and getattr(sim.controller, "critic", None) is not None:
        check = n_steps(float(vc.horizon), float(t.dt))
    return compile_pays(int(t.compile_min_steps), sim.x.device.type, steps + check)


def _elapsed(t0: float | None) -> float:
    return 0.0 if t0 is None else time.perf_counter() - t0


def _guard(
    sim: Simulator, ctrl: FTADPController, diverged_at: torch.Tensor, thr: float, t: float
) -> bool:
    """Mark robots whose state or weights are non-finite or beyond ``thr``; freezes their
    learning. Returns whether any robot diverged now."""

    def bad(v: torch.Tensor) -> torch.Tensor:
        return (~torch.isfinite(v) | (v.abs() > thr)).any(-1)

    w_c, w_a = weights_of(ctrl, sim.x)
    now = bad(sim.x) | bad(w_c) | bad(w_a)
    now = now.cpu() & ~torch.isfinite(diverged_at)
    if not bool(now.any()):
        return False
    diverged_at[now] = t
    ctrl.diverged_mask = ~torch.isfinite(diverged_at).to(sim.x.device)
    return True
