r"""The best cost that the ADP's policy class reaches on a run: a yardstick between the
learned cost and ``J*``.

The control (62) with the actor's weights held constant, ``u = -eps tanh(Xi (grad_z
w_a^T phi(Gamma) + l1 sig(z)^{2b-1}))``, is a family of policies indexed by ``w_a``.
The lowest realised cost (8)-(9) of that family from the run's initial state,

.. math:: J_{class} = \min_{w_a} J(w_a) \ge J^*,

splits the gap of a learning run, ``cost - J*``, into the share that no learning law of
this basis can close (``J_class - J*``: the basis, the finite-time term, the saturation)
and the share that the laws leave (``cost - J_class``).

It is found by the cross-entropy method (Rubinstein and Kroese 2004; the policy search
of Mannor, Rubinstein and Gat 2003), a direct search that needs only costs: each
generation draws ``population`` weight vectors from a Gaussian, runs them as the robots
of one batch (learning off, the run's fused or compiled loop, one compilation for every
generation), and refits the Gaussian's mean and per-weight spread to the ``elite``
cheapest.  Only the weights that can move the control are searched: those of the
features whose input-weighted gradient ``Xi J_z`` is not identically zero (checked at
random Gammas); the others stay at their initial values.  The first candidate of each
generation is the current mean, so the search's own starting cost is measured, equal
to the run's ``cost`` with learning off.  It is a search, not a proof: ``J_class`` is an upper bound
of the class's true minimum (a better point may lie elsewhere).  An extension beyond
the paper, which reports no such figure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from omegaconf import DictConfig, OmegaConf

from .config import ConfigError, check_class_optimum, is_adp
from .schemas import one_policy

#: the share of the elite's spread in the next generation's (the rest is the last
#: spread's): the plain method (1) collapses on a narrow valley before reaching its floor
#: (the linear plant of the tests stalled 16 % above the optimum); a smoothed spread is the
#: usual remedy (Rubinstein and Kroese, section 4.7)
SMOOTH = 0.5


@dataclass
class ClassOptimum:
    """The search's result: ``cost`` the lowest cost found, ``weights`` its actor
    weights ``[l]``, ``initial_cost`` the cost of the run's own initial weights,
    ``history`` the best cost after each generation, ``searched`` the indices of the
    weights searched."""

    cost: float
    weights: list[float]
    initial_cost: float
    history: list[float] = field(default_factory=list)
    searched: list[int] = field(default_factory=list)

    def summary(self) -> dict:
        """The JSON form (a search in which every candidate diverged: ``None`` costs)."""
        finite = lambda v: v if math.isfinite(v) else None  # noqa: E731
        return {
            "class_optimum": finite(self.cost),
            "initial_cost": finite(self.initial_cost),
            "history": [finite(v) for v in self.history],
            "searched_features": self.searched,
            "weights": self.weights,
        }


def search_config(cfg: DictConfig, population: int, x0: list | None = None) -> DictConfig:
    """The run's config as the search runs it: ``population`` robots from ``x0`` (default
    ``trainer.x0``; no spread), learning, probing, replay and extrapolation off, one
    episode (no exploring starts, no policy iteration)."""
    if not is_adp(cfg):
        target = cfg.controller.get("_target_")
        raise ConfigError("controller", target, "the search needs the FT-ADP controller")
    c = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    t, ctl = c.trainer, c.controller
    t.batch_size, t.x0_spread, t.resume = int(population), 0.0, None
    one_policy(c)
    if x0 is not None:
        t.x0 = [float(v) for v in x0]
    ctl.learn_critic = ctl.learn_actor = False
    ctl.probing.amplitude = 0.0
    ctl.replay.size = 0
    if "extrapolation" in ctl:
        ctl.extrapolation.points = 0
    return c


def acting_features(ctrl, samples: int = 64) -> torch.Tensor:
    """Indices of the actor's features whose gradient moves the control: ``Xi J_z`` (the
    input-weighted ``z`` Jacobian of (62), the nominal input matrix at the origin) is not
    zero at ``samples`` random Gammas ``N(0, 1)^{4n}`` (seeded).  A feature of an
    unactuated direction (the linear plant's ``x_1^2``) cannot change the input."""
    w = ctrl.actor.weight
    gen = torch.Generator().manual_seed(0)
    G = torch.randn(samples, 4 * ctrl.n, generator=gen, dtype=torch.float64)
    G = G.to(dtype=w.dtype, device=w.device)
    _, J = ctrl.actor.features_and_jacobian(G)
    Jz = ctrl.actor.z_jacobian(J)  # [samples, l, n]
    x = torch.zeros(1, ctrl.n, dtype=w.dtype, device=w.device)
    Xi = ctrl._xi(ctrl.nominal.input_matrix(0.0, x))[0]  # [m, n]
    moves = torch.einsum("mn,sln->slm", Xi, Jz).abs().sum((0, 2))
    return (moves > 1e-12 * moves.max()).nonzero().flatten().cpu()


class Population:
    """``population`` robots of the run's config from ``x0`` (:func:`search_config`:
    learning, probing and replay off), on the run's fused loop (one loop, and where it
    compiles one compilation, for every call of :meth:`costs`).  The shared evaluator of
    :func:`search`, :func:`ftadp_torch.segment.segment` and the policies' costs of policy
    iteration (:func:`~ftadp_torch.episodes.policy_costs`, the line search); ``record``:
    keep the error norm of every robot at the run's sampling, for :meth:`tails`.

    ``compile``: whether the loop compiles, as the caller decided (the trainer passes its
    run's verdict, so that a run and its evaluations step alike; where nothing compiles
    here, the eager step with :class:`~ftadp_torch.fused.FusedLoop`'s one warning, as
    the run itself falls back); ``None``: a config error for ``compiled`` where nothing
    compiles here, and otherwise compiled with
    ``trainer.backend=compiled``, and with ``auto`` where the trainer's rule says it pays
    (:func:`~ftadp_torch.toolchain.compile_pays`) for the ``calls`` calls of
    :meth:`costs` the caller expects, ``calls`` times the run's steps (a search of 15
    generations on the default run compiles; one evaluation of a short run steps
    eagerly)."""

    def __init__(
        self,
        cfg: DictConfig,
        population: int,
        x0: list | None = None,
        record: bool = False,
        calls: int = 1,
        compile: bool | None = None,
    ) -> None:
        from .build import build
        from .fused import FusedLoop
        from .toolchain import compile_pays, compiler_missing

        self.run = build(search_config(cfg, population, x0))
        sim, self.ctrl = self.run.sim, self.run.controller
        why = FusedLoop.supports(sim)
        if why:
            raise ConfigError("controller", None, f"the search runs on the fused loop: {why}")
        device = sim.x.device
        want, t = cfg.trainer.backend, cfg.trainer
        if compile is None:  # alone: the config decides
            if want == "compiled" and compiler_missing(device.type) is not None:
                raise ConfigError("trainer.backend", want, compiler_missing(device.type))
            steps = max(int(calls), 1) * self.run.steps
            compile = want == "compiled" or (
                want == "auto" and compile_pays(int(t.compile_min_steps), device.type, steps)
            )
        # (a caller's verdict where nothing compiles here: the eager step, warned once, as
        # the caller's own run fell back)
        self.loop = FusedLoop(sim, compile=bool(compile), call_steps=self.run.steps)
        self.population = int(population)
        w = self.ctrl.actor.weight
        self.acc = torch.zeros(2, population, dtype=w.dtype, device=device)
        self.max_u = torch.zeros(population, dtype=w.dtype, device=device)
        self.rec = None
        self.tail_fraction = float(cfg.trainer.tail_fraction)
        if record:  # the error norm of every robot at the run's own sampling (its tail RMS)
            from .samples import Recorder

            every, ctrl = int(cfg.trainer.record_every), self.ctrl
            sizes = (sim.x.shape[1], ctrl.n, ctrl.m, ctrl.critic.weight.shape[1], w.shape[1])
            slots = self.run.steps // every + 1
            self.rec = Recorder(every, slots, population, 1, *sizes, w.dtype, device)

    @property
    def initial_weights(self) -> torch.Tensor:
        """The config's initial actor weights ``[l]`` (robot 0's)."""
        return self.ctrl.actor.weight[0].detach().clone()

    def costs(self, W: torch.Tensor) -> torch.Tensor:
        """The realised cost (8)-(9) of each row of the actor weights ``W [population, l]``
        held constant over the run from ``x0``: ``[population]`` float64 on the CPU, a
        diverged robot's ``inf``."""
        w = self.ctrl.actor.weight
        with torch.no_grad():
            w.copy_(W)
            self.loop.restart(self.run.x0)
            self.acc.zero_()
            rec = self.rec
            if rec is not None:
                sim, ctrl = self.run.sim, self.ctrl
                rec.k = 0
                rec.record(sim.t, sim.x, ctrl.reference(sim.t), sim.u,
                           ctrl.critic.weight, w, ctrl.n)  # fmt: skip
            self.loop.advance(self.run.steps, self.acc, self.max_u, rec=rec)
            c = self.acc[1].double().cpu()
        return torch.where(torch.isfinite(c), c, torch.full_like(c, math.inf))

    def tails(self) -> torch.Tensor:
        """The RMS of the tracking error ``|z|`` over the last ``trainer.tail_fraction``
        of the samples of the last :meth:`costs` call, as a run's ``rms_error_tail`` is
        taken (the same sampling, ``trainer.record_every``): ``[population]`` float64 on
        the CPU, a diverged robot's ``inf``.  Needs ``record=True``."""
        from .metrics import tail_rms

        if self.rec is None:
            raise RuntimeError("Population(record=True) keeps the samples that tails() reads")
        err = self.rec.data["err"][: self.rec.k].double().cpu()
        v = tail_rms(err, self.tail_fraction)
        return torch.where(torch.isfinite(v), v, torch.full_like(v, math.inf))


def search(
    cfg: DictConfig,
    population: int = 128,
    generations: int = 15,
    elite: int = 16,
    scale: float = 0.3,
    seed: int = 0,
    progress: bool = False,
    x0: list | None = None,
) -> ClassOptimum:
    """The cross-entropy search of the module docstring on the (validated) run config
    ``cfg``.  ``scale``: the first generation's spread of each searched weight, relative
    to ``max(|w|, 1)`` of its initial value; then the elite's own spread."""
    check_class_optimum(population, elite, generations, scale)
    pop = Population(cfg, population, x0, calls=generations)
    ctrl, costs = pop.ctrl, pop.costs
    w0 = pop.initial_weights
    device = w0.device
    act = acting_features(ctrl).to(device)
    mean = w0[act].clone()
    spread = mean.abs().clamp(min=1.0) * scale
    gen = torch.Generator(device=device).manual_seed(int(seed))

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=generations, desc="class optimum", unit="gen")
    best, best_w, history, initial = math.inf, w0, [], math.nan
    for g in range(generations):
        W = w0.expand(population, -1).clone()
        noise = torch.randn(population, act.numel(), generator=gen, dtype=W.dtype, device=device)
        noise[0] = 0.0  # the current mean itself
        W[:, act] = mean + noise * spread
        c = costs(W)
        if g == 0:
            initial = float(c[0])
        order = torch.argsort(c)
        if float(c[order[0]]) < best:
            best, best_w = float(c[order[0]]), W[int(order[0])].clone()
        top = W[order[:elite].to(device)][:, act]
        mean = top.mean(0)
        fit = top.std(0) if elite > 1 else spread / 2
        spread = (SMOOTH * fit + (1 - SMOOTH) * spread).clamp(min=1e-12)
        history.append(best)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(best=f"{best:.6g}")
    if bar is not None:
        bar.close()
    return ClassOptimum(
        cost=best,
        weights=best_w.double().cpu().tolist(),
        initial_cost=initial,
        history=history,
        searched=act.cpu().tolist(),
    )


def search_run(cfg: DictConfig, x0: list | None = None, progress: bool = False) -> ClassOptimum:
    """:func:`search` with the run config's own settings, ``trainer.class_optimum``."""
    co = cfg.trainer.class_optimum
    return search(
        cfg,
        population=co.population,
        generations=co.generations,
        elite=co.elite,
        scale=co.scale,
        seed=co.seed,
        progress=progress,
        x0=x0,
    )


def class_metrics(cfg: DictConfig, x0: list, metrics: dict) -> dict:
    """``class_optimum`` (the search's cost from robot 0's initial state ``x0``, settings
    ``trainer.class_optimum``) and ``class_gap`` ``(cost - J_class) / J_class`` of robot 0,
    where ``trainer.class_optimum.enabled`` and the run has a cost; else ``{}``."""
    if not cfg.trainer.class_optimum.enabled or not is_adp(cfg) or metrics.get("cost") is None:
        return {}
    res = search_run(cfg, x0=x0)
    cost0 = metrics["per_robot"]["cost"][0]
    gap = None if cost0 is None or not math.isfinite(res.cost) else (cost0 - res.cost) / res.cost
    out = res.summary()
    return {"class_optimum": out["class_optimum"], "class_gap": gap, "class_search": out}
