"""TensorBoard for a run: the scalars of a step, the custom-scalars layout (each mean
over the robots with its band of one standard deviation), and the hyperparameters:
written when the run starts (so a killed job is in the HParams view too), with every
override of the job and the keys the sweeps vary, and the final metrics at the end."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

# the core hyperparameters of every run (dotted config keys); the job's overrides and
# the keys a sweep varies (hydra.sweeper.params) are added to them
HPARAM_KEYS = (
    "controller._target_",
    "controller.b",
    "controller.l1",
    "controller.eps",
    "controller.Q",
    "controller.R",
    "controller.chi",
    "controller.window",
    "controller.alpha_c",
    "controller.alpha_a",
    "controller.eta",
    "controller.mode",
    "controller.delay_estimate",
    "controller.probing.amplitude",
    "controller.replay.size",
    "controller.extrapolation.points",
    "system._target_",
    "system.delay",
    "system.mass",
    "system.drawbar_resistance",
    "system.disturbance",
    "critic_basis._target_",
    "critic_basis.inputs",
    "actor_basis._target_",
    "trainer.dt",
    "trainer.batch_size",
    "trainer.seed",
    "trainer.dtype",
    "learning",
)
# the final metrics declared to the HParams view at the start (written as final/<name>)
FINAL_METRICS = (
    "cost",
    "rms_error_tail",
    "max_error_tail",
    "control_energy",
    "max_abs_u",
    "optimality_gap",
    "class_gap",
    "value_error",
    "actor_critic_gap",
    "greedy_gap",
    "greedy_gap_noise",
    "critic_drift",
    "actor_drift",
    "n_diverged",
    "ms_per_step",
)


def make_logger(cfg: DictConfig, run_dir: Path, start: int):
    """A ``SummaryWriter`` on the run directory (``None`` with ``logger.tensorboard``
    off); a resumed run purges the events after its checkpoint's step."""
    if not cfg.logger.tensorboard:
        return None
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(run_dir), purge_step=start if start else None)


def _hp_value(v: Any) -> int | float | str | bool:
    if isinstance(v, bool | int | float | str):
        return v
    if v is None:
        return "null"
    return str(OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v)


def job_overrides() -> list[str]:
    """The task overrides of this Hydra job (``[]`` outside Hydra)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return list(HydraConfig.get().overrides.task)
    except Exception:
        return []


def _swept_keys() -> list[str]:
    try:
        from hydra.core.hydra_config import HydraConfig

        params = HydraConfig.get().sweeper.get("params") or {}
        return [str(k) for k in params]
    except Exception:
        return []


def hparams_of(cfg: DictConfig, overrides: list[str] | None = None) -> dict:
    """The hyperparameters of a run, ``{dotted key: int | float | str | bool}``: the core
    keys (:data:`HPARAM_KEYS`) where the config has them, every override of the job (a
    group choice such as ``controller=lqr`` by its name, a value by the composed value)
    and the keys a sweep varies."""
    overrides = job_overrides() if overrides is None else overrides
    hp: dict = {}
    keys = list(HPARAM_KEYS) + _swept_keys()
    for key in keys:
        v = OmegaConf.select(cfg, key, default="__missing__")
        if isinstance(v, str) and v == "__missing__":
            continue
        if key.endswith("._target_") and isinstance(v, str):
            v = v.rsplit(".", 1)[-1]
        hp[key] = _hp_value(v)
    for ov in overrides:
        key, eq, raw = ov.lstrip("+~").partition("=")
        if not eq or key.startswith("hydra"):
            continue
        v = OmegaConf.select(cfg, key.split("@")[-1], default=None)
        hp[key] = raw if v is None or OmegaConf.is_dict(v) else _hp_value(v)
    return hp


def write_hparams_start(logger, cfg: DictConfig) -> None:
    """The HParams view's experiment and session start: the hyperparameters and the
    final metrics it will show (filled at the end by :func:`write_hparams_end`)."""
    from torch.utils.tensorboard.summary import hparams

    exp, ssi, _ = hparams(hparams_of(cfg), {f"final/{k}": 0.0 for k in FINAL_METRICS})
    logger.file_writer.add_summary(exp)
    logger.file_writer.add_summary(ssi)


def write_hparams_end(logger, metrics: dict, step: int) -> None:
    """The final metrics (``final/<key>``, every finite number of ``metrics.json``) and
    the session end."""
    from torch.utils.tensorboard.summary import hparams

    final = [
        (f"final/{k}", float(v))
        for k, v in metrics.items()
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    ]
    add_scalars(logger, final, step)
    _, _, sei = hparams({}, {})
    logger.file_writer.add_summary(sei)


def layout(tags: list[str]) -> dict:
    """The custom-scalars layout: one chart per scalar of :func:`log_step`, the mean
    with its band (``Margin``: the ``_lo`` and ``_hi`` edges, mean -/+ one standard
    deviation over the robots), grouped by the tag's category."""
    out: dict = {}
    for tag in tags:
        category, _, name = tag.partition("/")
        out.setdefault(category, {})[name] = ["Margin", [tag, tag + "_lo", tag + "_hi"]]
    return out


def add_scalars(logger, scalars: list[tuple[str, float]], step: int) -> None:
    """``logger.add_scalar(tag, value, step)`` for each pair, as one TensorBoard event that
    holds them all (one summary of many values, read back as the same scalars): an event
    per scalar costs ~50 us on a slow CPU, ~7 ms per log of ~130 scalars, as much as 50
    compiled steps of 64 robots."""
    from tensorboard.compat.proto.summary_pb2 import Summary

    values = [Summary.Value(tag=t, simple_value=float(v)) for t, v in scalars]
    logger.file_writer.add_summary(Summary(value=values), step)


def finite_stats(V: torch.Tensor) -> tuple[list[float], list[float]]:
    """Mean and standard deviation (unbiased) of the finite entries of each row of
    ``V [T, B]``, as two lists of ``T`` numbers read from the device at once; ``nan``
    for a row with no finite entry, a standard deviation of 0 for a row with one."""
    fin = torch.isfinite(V)
    cnt = fin.sum(-1)
    mean = torch.where(fin, V, 0.0).sum(-1) / cnt
    dev = torch.where(fin, V - mean.unsqueeze(-1), 0.0)
    std = torch.where(cnt > 1, (dev * dev).sum(-1) / (cnt - 1).clamp(min=1), 0.0).sqrt()
    both = torch.stack((mean, torch.where(cnt > 0, std, math.nan))).tolist()
    return both[0], both[1]


def log_step(logger, cfg: DictConfig, ctrl, sim, k: int, B: int, weights) -> float:
    """TensorBoard scalars at step ``k``: mean (and spread over the robots) of the tracking
    error, states, inputs, utility, weight norms, residuals and Lyapunov terms, the first
    64 weights' means, the first robots' errors; returns the mean error norm (the progress
    bar's).  The statistics are computed together and read from the device in one go, and
    the scalars written as one event (:func:`add_scalars`).  ``weights``: ``(w_c, w_a)``
    ``[B, l]`` (``[B, 0]`` for a baseline).  The first call also writes the custom-scalars
    layout (:func:`layout`): each mean with its band of one standard deviation over the
    robots, whose edges are the ``_lo``/``_hi`` scalars written beside the ``_std``."""
    z = ctrl.last["z"]
    enorm = z.norm(dim=-1)
    if logger is None:
        return finite_stats(enorm.unsqueeze(0))[0][0]
    names = sim.system.state_names
    tags: list[str] = ["tracking/error_norm"]
    rows: list[torch.Tensor] = [enorm]
    for i in range(z.shape[1]):
        tags += [f"tracking/z_{names[i]}", f"tracking/{names[i]}"]
        rows += [z[:, i], sim.x[:, i]]
    u = ctrl.last["u"]
    for i in range(u.shape[1]):
        tags.append(f"control/{sim.system.input_names[i]}")
        rows.append(u[:, i])
    tags.append("control/utility")
    rows.append(ctrl.last["r"])
    means: list[tuple[str, torch.Tensor]] = []  # plain means over the robots
    for tag, w in zip(("critic", "actor"), weights):
        if w.shape[1] == 0:
            continue
        tags.append(f"{tag}/norm")
        rows.append(w.norm(dim=-1))
        means.append((tag, w[:, :64].mean(0)))
    if "z_B" in ctrl.last:
        tags.append("critic/residual_abs")
        rows.append(ctrl.last["z_B"].abs())
    if "z_u" in ctrl.last:
        tags.append("actor/input_error")
        rows.append(ctrl.last["z_u"].norm(dim=-1))
    for kind in ("replay", "extrapolation"):  # the directions the critic's stacks excite
        get = getattr(ctrl, f"{kind}_rank", None)
        rank = get() if get is not None else None
        if rank is not None:
            tags.append(f"critic/{kind}_rank")
            rows.append(rank)
    for key, v in ctrl.diagnostics().items():
        if v is not None:
            tags.append(f"lyapunov/{key}")
            rows.append(v)
    mu, sd = finite_stats(torch.stack([r.to(enorm.dtype) for r in rows]))
    scalars: list[tuple[str, float]] = []
    for tag, m, s in zip(tags, mu, sd):
        scalars.append((tag, m))
        if B > 1:
            scalars += [(tag + "_std", s), (tag + "_lo", m - s), (tag + "_hi", m + s)]
    if means:
        values = iter(torch.cat([m for _, m in means]).tolist())
        scalars += [(f"{tag}/w{j}", next(values)) for tag, m in means for j in range(m.numel())]
    R = min(B, int(cfg.logger.robots_logged))
    if B > 1:
        scalars += [(f"robots/error_norm_{r}", e) for r, e in enumerate(enorm[:R].tolist())]
    add_scalars(logger, scalars, k)
    if B > 1 and not getattr(logger, "_ftadp_layout", False):
        logger.add_custom_scalars(layout(tags))
        logger._ftadp_layout = True
    h = int(cfg.logger.histograms_every)
    if h and k % h == 0 and ctrl.critic is not None:
        logger.add_histogram("critic/weights", ctrl.critic.weight, k)
        logger.add_histogram("actor/weights", ctrl.actor.weight, k)
    return mu[0]
