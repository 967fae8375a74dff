"""The outcome of a run: its metrics (SPEC section 7 and the measures of learning), its
status, the cost it is measured by, and the optima it is compared with (J*, the
known optimal weights of the SPEC section 9 checks)."""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from . import metrics as M
from .build import Run, instantiate_node, plain
from .config import ConfigError, is_adp
from .controller import FTADPController
from .io import save_json
from .samples import Recorder


def weights_of(ctrl, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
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
        as_matrix(plain(q), n, n, "Q"),
        as_matrix(plain(q2), n, n, "Q_delay"),
        as_matrix(plain(r), m, m, "R"),
        float(c.eps),
        float(chi),
        float(t1),
    )


def utility_of(ctrl, spec: CostSpec) -> torch.Tensor:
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


def nan_to_none(v: float) -> float | None:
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
        return nan_to_none(float(v.mean())) if v.numel() else None

    def per(v: torch.Tensor) -> list:
        return [nan_to_none(float(x)) for x in v.to(torch.float64)]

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
        "max_abs_u_all": nan_to_none(float(max_u.max())),
        "u_below_eps": bool((max_u < ctrl.eps).all()),
        # of the recorded robots (logger.robots_logged), at the recorder's samples
        "saturation_fraction": nan_to_none(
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
        nuisance = getattr(ctrl.critic, "nuisance", None)
        if nuisance is not None:  # critic_basis.nuisance: the solve's weights beside the value
            out["critic_nuisance_weights"] = nuisance.detach().cpu().tolist()
        for kind in ("replay", "extrapolation"):  # the directions each stack excites
            rank = getattr(ctrl, f"{kind}_rank")()
            if rank is not None:
                out[f"{kind}_rank"] = per(rank.cpu())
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
            out[key] = nan_to_none(float(M.drift(w).mean())) if w.shape[0] > 1 else None
    optimum = known_optimum(cfg, ctrl)
    if optimum is not None:
        res = {"optimal_weights": optimum}
        for name, net in (("critic", ctrl.critic), ("actor", ctrl.actor)):
            opt = optimum if name == "critic" or ctrl.share_basis else known_optimum(cfg, ctrl, net)
            if opt is None or len(opt) != net.n_features:
                continue  # an actor on a basis that cannot hold the known optimum
            if name == "actor" and not ctrl.share_basis:
                res["actor_optimal_weights"] = opt
            w_star = torch.tensor(opt, dtype=torch.float64)
            w = net.weight.detach().cpu().to(torch.float64)
            res[f"{name}_rel_error"] = per((w - w_star).norm(dim=-1) / w_star.norm())
            res[f"{name}_max_abs_error"] = per((w - w_star).abs().amax(-1))
        basis = ctrl.critic.basis
        if getattr(basis, "quadratic", False):
            # the optimum's value is positive definite: the learned one must be too
            P = basis.weights_to_matrix(ctrl.critic.weight.detach().cpu().to(torch.float64))
            res["critic_min_eigenvalue"] = per(torch.linalg.eigvalsh(P)[..., 0])
        out["optimum"] = res
    return out


def judge(cfg: DictConfig, metrics: dict, rec: Recorder, status: str) -> str:
    """The run's status after its figures, judged on the error ``|z|`` of each robot that
    did not diverge (a robot the guard stopped is ``diverged`` already):

    - ``unstable`` where the error grew: its maximum over the last tenth of the run above
      ten times its initial error and above 1 (a run that oscillates at a hundred times
      its initial error from its first second on grew too, though not within the run);
    - ``not_tracking`` (of a run otherwise ``ok``; ``partially_diverged`` says more) where
      it did not grow that much but ends no better than it began:
      its RMS over the last tenth at least its initial error and above 1 (a controller
      whose error settles at or above where it started has not tracked, whether or not
      the state is bounded);
    - ``large_transient`` (of a run otherwise ``ok``) where it ends tracking but its error
      rose on the way above ten times its initial error and above 1 (a policy that drives
      the robot far off before it returns: its cost, not its tail, says how far);
    - ``critic_indefinite`` where a check of SPEC section 9 learned a value that is not
      positive definite (the optimum's is).

    The floor of 1 is in the error's units: a run started on the reference (initial error
    0) with a small tail is not judged."""
    err = torch.from_numpy(rec.numpy()["err"]).to(torch.float64)
    K = err.shape[0]
    if K >= 10:
        head = err[0]
        last = err[K - max(1, K // 10) :]
        tail, rms = last.amax(0), last.square().mean(0).sqrt()
        fin = torch.isfinite(tail)
        gone = metrics.get("per_robot", {}).get("diverged_at")
        if gone is not None:  # a robot the guard stopped is diverged, not unstable
            fin &= torch.tensor([g is None for g in gone])
        if bool((fin & (tail > 10 * head) & (tail > 1.0)).any()):
            return "unstable"
        if status == "ok" and bool((fin & (rms >= head) & (rms > 1.0)).any()):
            return "not_tracking"  # a partial divergence says more
        peak = err.amax(0)
        if status == "ok" and bool((fin & (peak > 10 * head) & (peak > 1.0)).any()):
            return "large_transient"
    opt = metrics.get("optimum")
    if opt is not None and opt.get("critic_min_eigenvalue") is not None:
        if min(opt["critic_min_eigenvalue"]) <= 0:
            return "critic_indefinite"
    return status


def optimum_of(cfg: DictConfig, x0, *, t0: float = 0.0, history=None):
    """``J*`` (:func:`ftadp_torch.optimum.solve`) of a run's config from the controlled
    initial state ``x0 [n]`` (or the integrated ``[N]``): the true plant, the controller's
    cost (Q1, Q2, R, eps, chi, the delay estimate), the run's horizon; the best of
    ``trainer.optimum.starts``.  ``t0`` and ``history`` as ``solve`` takes them: the rest
    of the horizon from ``t0`` (s) on, from that state and past.  With
    ``trainer.progress`` a bar on the standard error counts the starts (each an IPOPT
    solve, up to a minute or two on the default run) and shows the best cost so far."""
    from tqdm import tqdm

    from .optimum import solve

    t = cfg.trainer
    plant = instantiate_node(cfg.system, "system")
    reference = instantiate_node(cfg.reference, "reference")
    spec = cost_spec(cfg, plant.state_dim, plant.input_dim, plant.delay)
    if spec is None:
        raise ConfigError("cost", None, "a baseline needs the root cost node for J*")
    x0 = torch.as_tensor(x0).detach().cpu().to(torch.float64)
    best = None
    with tqdm(
        list(t.optimum.starts), desc="J* (starts)", unit="start", file=sys.stderr,
        disable=not t.get("progress", False), dynamic_ncols=True,
    ) as bar:  # fmt: skip
        for gain in bar:
            sol = solve(
                plant,
                reference,
                x0=x0,
                horizon=float(t.t_final) - t0,
                eps=spec.eps,
                Q1=spec.Q1,
                Q2=spec.Q2,
                R=spec.R,
                chi=spec.chi,
                delay_estimate=spec.delay_estimate,
                h=float(t.optimum.h),
                tail_fraction=float(t.tail_fraction),
                guess_gain=float(gain),
                t0=t0,
                history=history,
            )
            if sol.success and (best is None or sol.cost < best.cost):
                best = sol
            bar.set_postfix_str("best: none" if best is None else f"best {best.cost:.6g}")
    return best


class RunDiverged(RuntimeError):
    """The run up to ``trainer.optimum.hold`` diverged (robot 0's state is not finite
    there), so there is no state to solve the optimum from (:func:`held_optimum`)."""


def held_optimum(cfg: DictConfig, run_dir: Path):
    r"""The least cost of any input that agrees with the config's own run up to
    ``trainer.optimum.hold`` (``t_h``, s): the run itself for ``t_h`` (``ftadp-train``
    with ``trainer.t_final = t_h``, its outputs in ``run_dir``), whose realised cost
    ``C(t_h)`` of (8) is exact, then :func:`~ftadp_torch.optimum.solve` from the
    integrated state robot 0 reached, with ``t0 = t_h`` and the past the run recorded
    (its trajectory on the optimum's grid; before ``t = 0`` the initial state), over
    the rest of the horizon.  By the principle of optimality
    ``J*(t_h) = C(t_h) + J*_{[t_h, T]}`` bounds from below the cost of every controller
    that applies the run's input until ``t_h`` (on the input grid of
    ``trainer.optimum.h``): how much of ``J*``'s saving is still open to one that has
    not changed its input by then.  Returns ``hold``, ``prefix_cost``,
    ``tail_optimal_cost``, ``held_optimal_cost`` and the tail solution's summary (one
    episode: ``trainer.episodes = 1``, ``t_h >= controller.window``, the trajectory
    recorded on the optimum's grid; :func:`~ftadp_torch.config.validate` says so), with
    the tail :class:`~ftadp_torch.optimum.Optimum`; None where no start converged.
    Raises :class:`RunDiverged` where robot 0's run diverged before ``t_h``."""
    from .train import train

    t = cfg.trainer
    hold = float(t.optimum.hold)
    pre = OmegaConf.create(OmegaConf.to_container(cfg, resolve=False))
    pre.trainer.t_final = hold
    pre.trainer.optimum.hold = 0.0
    pre.trainer.optimum.enabled = False
    pre.trainer.class_optimum.enabled = False
    pre.trainer.value_check.samples = 0
    pre.trainer.figures = False
    try:
        metrics = train(pre)
    except SystemExit as e:  # (train's exit 3: every robot diverged)
        if e.code != 3:
            raise
        metrics = None
    prefix = None if metrics is None else metrics["per_robot"]["cost"][0]
    if prefix is None or not math.isfinite(prefix):
        raise RunDiverged(
            f"robot 0's run diverged before trainer.optimum.hold={hold} s: no optimum from "
            f"its state (its outputs are in {run_dir})"
        )
    traj = np.load(Path(run_dir) / "trajectory.npz")
    ts, xs = traj["t"], traj["x"][:, 0, :]  # [K1 + 1], [K1 + 1, N]
    plant = instantiate_node(cfg.system, "system")
    n, h = plant.state_dim, float(t.optimum.h)
    k1 = round(hold / h)
    if len(ts) != k1 + 1 or abs(ts[-1] - hold) > 1e-9 * max(1.0, hold):
        raise RuntimeError(
            f"the run recorded {len(ts)} samples up to {ts[-1]} s, not {k1 + 1} to {hold} s"
        )
    D = round(plant.delay / h)
    past = xs[:k1, :n]  # the nodes before t_h; before t = 0, the initial state
    if D > k1:
        past = np.concatenate((np.repeat(xs[:1, :n], D - k1, 0), past), 0)
    try:
        best = optimum_of(cfg, xs[-1], t0=hold, history=past[past.shape[0] - D :] if D else None)
    except ValueError as e:
        raise ConfigError("trainer.optimum.hold", hold, str(e)) from None
    if best is None:
        return None
    out = {k: v for k, v in best.summary().items() if k != "optimal_cost"}
    return {
        "hold": hold,
        "prefix_cost": prefix,
        "tail_optimal_cost": best.cost,
        "held_optimal_cost": prefix + best.cost,
        **out,
    }, best


def optimum_metrics(cfg: DictConfig, run: Run, metrics: dict) -> dict:
    """``optimal_cost`` (J* for robot 0's initial state) and ``optimality_gap``
    ``(cost - J*) / J*`` of robot 0, where ``trainer.optimum.enabled``."""
    if not cfg.trainer.optimum.enabled or metrics.get("cost") is None:
        return {}
    summary = cached_optimum(cfg, run)
    if summary is None:
        return {"optimal_cost": None, "optimum_solution": "no start converged"}
    j_star = summary["optimal_cost"]
    cost0 = metrics["per_robot"]["cost"][0]
    return {
        "optimal_cost": j_star,
        "optimality_gap": None if cost0 is None else (cost0 - j_star) / j_star,
        "optimum_solution": summary,
    }


def cached_optimum(cfg: DictConfig, run: Run) -> dict | None:
    """:func:`optimum_of`'s summary, kept on disk under the problem's hash (the plant,
    reference and cost configs, ``x0``, horizon, interval and starts): the jobs of a
    comparison that share an initial state solve it once.  The folder is
    ``$FTADP_CACHE`` or ``$XDG_CACHE_HOME/ftadp_torch`` (``~/.cache/ftadp_torch``)."""
    import hashlib
    import json
    import os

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


def known_optimum(cfg: DictConfig, ctrl: FTADPController, net=None) -> list[float] | None:
    """The known optimal weights of the SPEC section 9 checks (``check.optimum``), in the
    basis of ``net`` (the critic by default; a Riccati optimum in any polynomial basis,
    zero on the monomials not of degree 2; a listed one as listed)."""
    check = cfg.get("check")
    if check is None or ctrl.critic is None:
        return None
    if check.optimum == "riccati":
        from scipy.linalg import solve_continuous_are

        A = np.array(plain(cfg.system.A), dtype=float)
        Bm = np.array(plain(cfg.system.B), dtype=float).reshape(A.shape[0], -1)
        Q = ctrl.Q1.cpu().numpy()
        R = ctrl.R.cpu().numpy()
        P = solve_continuous_are(A - ctrl.chi / 2 * np.eye(A.shape[0]), Bm, Q, R)
        basis = (ctrl.critic if net is None else net).basis
        if not hasattr(basis, "matrix_to_weights"):
            return None
        try:
            return (ctrl.kappa * basis.matrix_to_weights(torch.tensor(P))).tolist()
        except ValueError:  # a basis that cannot hold x^T P x (required factors)
            return None
    return [float(v) for v in check.optimum]
