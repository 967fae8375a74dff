"""Repeated episodes of one run (``trainer.episodes``): each episode's cost, and the
restart of the next from the run's initial states (or exploring starts about them)."""

from __future__ import annotations

import logging
import math

import torch
from omegaconf import DictConfig
from torch import Tensor

from .run_metrics import weights_of
from .samples import Recorder
from .schemas import EPISODE_GUARD

log = logging.getLogger(__name__)
#: the log line of a shared step's standard error (an improvement's and the last evaluation's)
NOISE_LOG = "the greedy step's standard error by split halves of the batch: %.4g"


def mean_cost(acc, diverged_at) -> float | None:
    """An episode's realised cost (8), the mean over the robots that have not diverged
    (as ``metrics.json``'s ``cost``); ``None`` if none is left."""
    ok = ~torch.isfinite(diverged_at).to(acc.device)
    return float(acc[1][ok].double().mean()) if bool(ok.any()) else None


def damped(w: Tensor, target: Tensor, step: float) -> Tensor:
    r"""``w + step (target - w)``: the policy-iteration step taken as a fraction ``step``
    in ``(0, 1]`` (``trainer.improve_step``) from the current policy's weights ``w``
    towards the greedy one's ``target`` (any shape; ``step = 1`` returns ``target``
    itself, bit for bit).  Damped (optimistic) policy iteration, beyond the paper: the
    fixed points are the undamped iteration's (``target = w``), and an iteration that
    oscillates about one (policy oscillation and chattering, Bertsekas, J. Control
    Theory Appl. 2011; the mixture step of conservative policy iteration, Kakade and
    Langford, ICML 2002) converges to it where its Jacobian's eigenvalues ``lam`` have
    ``|1 - step (1 - lam)| < 1``."""
    return target if step == 1.0 else torch.lerp(w, target, step)


class LineSearch:
    r"""``trainer.improve_search``: the improvement step taken as the largest of the
    ``fractions`` (in ``(0, 1]``, decreasing) whose policy costs less than the current
    one, beyond the paper.  Each improvement evaluates the current policy ``w`` and the
    candidates ``w + s (w' - w)`` towards the greedy one ``w'`` (robot 0's weights
    ``[l]``; one policy for the run) by their realised cost (8)-(9) from ``x0``, each
    held constant with learning, probing and replay off, all in one batch
    (:class:`~ftadp_torch.class_optimum.Population`, the evaluator of ``policy_cost``),
    and takes the first that is cheaper; where none is, the policy stays (step 0).  So
    ``policy_cost`` never rises: approximate policy iteration guarded by the quantity
    it claims to lower (a backtracking line search on the measured cost, as in the
    safe policy improvement of conservative policy iteration, Kakade and Langford, ICML
    2002).  A policy search guided by the critic, at one evaluation batch of
    ``len(fractions) + 1`` robots per improvement; ``steps`` lists each one's accepted
    fraction (``metrics.json`` ``policy_step``)."""

    def __init__(self, cfg: DictConfig, x0: list, fractions, compile: bool | None = None) -> None:
        self.cfg, self.x0, self.compile = cfg, x0, compile
        self.fractions = [float(s) for s in fractions]
        self.steps: list[float] = []
        self._pop = None

    def __call__(self, w: Tensor, target: Tensor) -> Tensor:
        """The accepted weights ``[l]`` from the current ``w`` and the greedy ``target``
        ``[l]`` (a non-finite ``target``: every candidate costs ``inf``, ``w`` stays)."""
        from .class_optimum import Population

        if self._pop is None:  # built once (one loop for every improvement), the RNG untouched
            with torch.random.fork_rng(devices=[]):
                n = len(self.fractions) + 1
                self._pop = Population(self.cfg, n, self.x0, compile=self.compile)
        with torch.no_grad():
            cand = torch.stack([w] + [torch.lerp(w, target, s) for s in self.fractions])
        cost = self._pop.costs(cand)
        for i, s in enumerate(self.fractions, 1):
            if cost[i] < cost[0]:
                log.info("line search: step %s taken, cost %.6g -> %.6g", s, cost[0], cost[i])
                self.steps.append(s)
                return cand[i]
        log.info("line search: no step lowers the cost %.6g (%s): the policy stays",
                 cost[0], [float(c) for c in cost[1:]])  # fmt: skip
        self.steps.append(0.0)
        return w.detach().clone()

    def take(self, ctrl, target: Tensor) -> None:
        """The step from the actor's weights (robot 0's, the batch's one policy) to the
        greedy ``target`` ``[l]``, given to every robot, in place."""
        w = self(ctrl.actor.weight[0].detach(), target)
        with torch.no_grad():
            ctrl.actor.weight.copy_(w.expand_as(ctrl.actor.weight))


def improve_policy(ctrl, step: float = 1.0) -> None:
    r"""The improvement step of policy iteration: the actor's weights ``[B, l]`` set to the
    critic's (with ``step < 1``, moved that fraction of the way, :func:`damped`), in
    place (the compiled loops read the same tensors), so that (62) becomes
    ``u = -eps tanh(Xi (grad_z L_{w_c}(Gamma) + l1 sig(z)^{2b-1}))``, ``Xi = R^-1
    G_hat^T / (2 eps kappa)``: the greedy input of the value ``w_c^T phi`` learned for
    the policy so far (with ``controller.ft_value``, of ``w_c^T phi + V_ft``): the IRL
    policy iteration of Vrabie, Pastravanu, Abu-Khalaf and Lewis (Automatica 2009), with
    constrained inputs as in Modares, Lewis and Naghibi-Sistani (Automatica 2014), of
    which the paper's (68) is the synchronous (gradient) form.  Needs the actor on the
    critic's basis (``actor_basis=null``, checked by the config)."""
    with torch.no_grad():
        ctrl.actor.weight.copy_(damped(ctrl.actor.weight, ctrl.critic.weight, step))


def next_episode(
    cfg: DictConfig,
    run,
    fused,
    rec: Recorder,
    acc,
    max_u,
    explore: bool,
    episode: int,
    data: list | None = None,
    left_out: list | None = None,
    search: LineSearch | None = None,
    steps: list | None = None,
    noises: list | None = None,
) -> bool:
    """Start the next episode of ``trainer.episodes``: the run from its initial states
    again (:meth:`FusedLoop.restart <ftadp_torch.fused.FusedLoop.restart>`: the same
    tensors, so the compiled graph goes on), the weights as they are, the accumulators
    and the recorder from zero, the first sample recorded.  ``explore`` (an episode
    before the last): the initial states plus ``U(-s, s)`` per state, ``s =
    trainer.episode_spread`` (exploring starts, drawn from a generator seeded with the
    seed and the episode); with ``trainer.episode_probing=redraw`` its probing noise
    with new phases too (:meth:`~ftadp_torch.excitation.ProbingNoise.redraw`; the last
    episode's are the first's).  With ``trainer.improve_every = N > 0`` an episode that is a
    multiple of ``N`` starts with :func:`improve_policy`, or with ``trainer.improve_by=
    off_policy`` with :func:`~ftadp_torch.off_policy.improve_off_policy` from the
    episodes since the last improvement (``data``: the list of them, the episode just
    ended appended here, emptied by the improvement but for the last
    ``trainer.episode_memory``; ``left_out``: the number of its
    robots left out of the improvement appended, :func:`record_episode`; ``search``:
    the step taken by :class:`LineSearch`, ``trainer.improve_search``; ``steps``: the
    fraction of each step taken with ``trainer.improve_shrink`` appended; ``noises``:
    each shared step's standard error appended, :func:`improve_from_data`); returns
    whether it did."""
    from .build import initial_states

    sim, ctrl, t = run.sim, run.controller, cfg.trainer
    every = int(t.get("improve_every", 0))
    improved = bool(every) and episode % every == 0
    if data is not None:
        n_out = record_episode(ctrl, rec, data, t.get("episode_guard", EPISODE_GUARD))
        if left_out is not None:
            left_out.append(n_out)
    if improved and data is not None:
        greedy = improve_from_data(
            cfg, ctrl, data, actor=search is None, steps=steps, noises=noises
        )
        if search is not None:
            search.take(ctrl, greedy[0])
    elif improved and search is not None:
        search.take(ctrl, ctrl.critic.weight[0].detach())
    elif improved:
        improve_policy(ctrl, float(t.get("improve_step", 1.0)))
    n = run.plant.state_dim
    x0 = initial_states(t, n, sim.batch, float(t.x0_spread))
    s = float(t.episode_spread)
    if explore and s > 0:
        gen = torch.Generator().manual_seed(int(t.seed) * 1_000_003 + episode)
        x0 = x0 + (2 * torch.rand(x0.shape, generator=gen, dtype=x0.dtype) - 1) * s
    probing = getattr(ctrl, "probing", None)
    if probing is not None and t.get("episode_probing", "same") == "redraw":
        probing.redraw(episode if explore else 0)
    fused.restart(x0)
    acc.zero_()
    max_u.zero_()
    rec.k = 0
    rec.record(sim.t, sim.x, ctrl.reference(sim.t), sim.u, *weights_of(ctrl, sim.x), n)
    return improved


def record_episode(ctrl, rec: Recorder, data: list, guard: float | None) -> int:
    """Append the episode ``rec`` holds to ``data``: its Gamma and applied inputs
    (:func:`~ftadp_torch.off_policy.episode_data`, copied) and which robots' windows
    enter the improvement (:func:`~ftadp_torch.off_policy.tracking_robots` at
    ``guard``, ``trainer.episode_guard``: those that stayed in the tracking regime).
    Returns how many robots are left out, logged with their indices."""
    from .off_policy import episode_data, tracking_robots

    G, u = (a.clone() for a in episode_data(ctrl, rec))
    keep = tracking_robots(rec.data["err"][: rec.k], G, u, guard)
    data.append((G, u, keep))
    out = (~keep).nonzero().flatten().tolist()
    if out:
        log.warning(
            "episode left out of the improvement for robot(s) %s: its error left the "
            "tracking regime (trainer.episode_guard=%s) or its data is not finite",
            out,
            guard,
        )
    return len(out)


def improve_from_data(
    cfg: DictConfig,
    ctrl,
    data: list,
    actor: bool = True,
    final: bool = False,
    equations: tuple[Tensor, Tensor] | None = None,
    steps: list | None = None,
    noises: list | None = None,
) -> Tensor:
    """:func:`~ftadp_torch.off_policy.improve_off_policy` from the episodes ``data``
    (windows every ``controller.replay.every`` steps, Tikhonov at
    ``controller.replay.rcond``), then ``data`` emptied but for its last
    ``trainer.episode_memory`` episodes, kept for the next solves (the off-policy
    equations hold on any applied input, and are formed for the policy being evaluated:
    the earlier policies' episodes are data for the later ones, as in Jiang and Jiang,
    who solve every step from one data set; ``trainer.improve_iterations = N``: ``N``
    steps on ``data``, each formed for the policy the one before gave, their moves
    logged, as Jiang and Jiang iterate on one data set, stopping after the first whose
    move is below ``trainer.improve_tol``); ``actor=False``: the critic
    alone (the actor's step left to the caller, :class:`LineSearch`, or none: ``final``,
    the evaluation of the last policy at the end of a run, which empties ``data``); with
    ``trainer.improve_shared`` one solution for the whole batch.  Logs how many of
    the ``l_c + l_a`` directions the windows excite.  Returns the greedy policy's weights
    ``[B, l_a]`` (:func:`~ftadp_torch.off_policy.improve_off_policy`; the actor moves
    ``trainer.improve_step`` of the way to them, :func:`damped`).  ``equations``: the
    normal equations of ``data`` where the caller has formed them (one step only).
    ``trainer.improve_shrink`` (an improvement, shared): the actor's step shrunk by its
    standard error (:func:`~ftadp_torch.off_policy.improve_shrunk`), the fraction taken
    logged and appended to ``steps``.  ``noises`` (an improvement of one step, shared,
    two robots or more): the greedy step's split-half standard error
    (:func:`~ftadp_torch.off_policy.greedy_step_noise`, from the normal equations the
    step solves, formed once) logged and appended (``metrics.json`` ``policy_move_noise``)."""
    from .metrics import relative_gap
    from .off_policy import equations_and_noise, improve_off_policy, improve_shrunk

    c = cfg.controller.replay
    shared = bool(cfg.trainer.get("improve_shared", False))
    step = float(cfg.trainer.get("improve_step", 1.0))
    iters = int(cfg.trainer.get("improve_iterations", 1)) if actor and not final else 1
    tol = float(cfg.trainer.get("improve_tol", 0.0))
    shrink = bool(cfg.trainer.get("improve_shrink", False)) and actor and not final
    if equations is not None and (iters > 1 or shrink):
        raise ValueError(
            "the normal equations of one data set hold for one step only, and the shrunk "
            "step forms its own"
        )
    for i in range(iters):
        w_a = ctrl.actor.weight.detach().clone()
        if shrink:  # (one step, shared: the config's checks)
            rank, greedy, fraction, move, noise = improve_shrunk(
                ctrl, data, int(c.every), float(c.rcond), step
            )
            log.info(
                "off-policy step shrunk to %.4g of the way: move %.4g, its standard error %.4g",
                fraction,
                move,
                noise,
            )
            if steps is not None:
                steps.append(fraction)
            if noises is not None:
                noises.append(noise)
            continue
        if noises is not None and iters == 1 and actor and not final and shared:
            equations, noise = equations_and_noise(
                ctrl, data, int(c.every), float(c.rcond), equations
            )
            log.info(NOISE_LOG, noise)
            noises.append(noise)
        rank, greedy = improve_off_policy(
            ctrl, data, int(c.every), float(c.rcond), actor, shared, step, equations
        )
        if iters > 1:
            if bool(greedy.isnan().all()):
                break  # no robot's episode kept: nothing to iterate on (the weights stay)
            move = relative_gap(greedy.double().cpu(), w_a.double().cpu()).nanmean()
            log.info("off-policy step %d of %d on the same episodes: move %.4g", i + 1, iters, move)
            if move < tol:
                break  # settled (trainer.improve_tol)
    what = "policy improved" if actor else "policy evaluated"
    kept = int(sum(int(keep.sum()) for *_, keep in data))
    log.info(
        "off-policy %s from %d episodes (%d of %d robot episodes kept): %s of %d "
        "directions excited",
        what,
        len(data),
        kept,
        len(data) * int(data[0][2].numel()),
        rank.tolist(),
        ctrl.critic.n_features + ctrl.actor.n_features,
    )
    memory = 0 if final else int(cfg.trainer.get("episode_memory", 0))
    del data[: max(len(data) - memory, 0)]
    return greedy


def evaluate_last_policy(cfg: DictConfig, ctrl, data: list) -> tuple[Tensor, float | None]:
    """The last evaluation of an off-policy run (:func:`improve_from_data` with
    ``final``): the critic solved for the last policy from its episodes, and the greedy
    policy of that value ``[B, l_a]`` (:func:`greedy_gap`).  With
    ``trainer.improve_shared`` and two robots or more, also the split-half standard
    error of the greedy step (:func:`~ftadp_torch.off_policy.greedy_step_noise`,
    ``NaN`` where a half keeps no episode; ``None`` otherwise), from the same normal
    equations, formed once."""
    from .off_policy import equations_and_noise

    shared = bool(cfg.trainer.get("improve_shared", False))
    if not (shared and ctrl.actor.weight.shape[0] >= 2):
        return improve_from_data(cfg, ctrl, data, actor=False, final=True), None
    c = cfg.controller.replay
    equations, noise = equations_and_noise(ctrl, data, int(c.every), float(c.rcond))
    log.info(NOISE_LOG, noise)
    greedy = improve_from_data(cfg, ctrl, data, actor=False, final=True, equations=equations)
    return greedy, noise


def greedy_gap(ctrl, greedy: Tensor) -> dict:
    """``greedy_gap``: ``|w_a' - w_a| / |w_a|`` per robot, the move the next policy-
    iteration step would make from the last policy ``w_a`` to the greedy policy ``w_a'``
    of its own value (the last evaluation's, ``[B, l_a]``); 0 at a fixed point of the
    iteration, where the policy is greedy for its value: what ``actor_critic_gap`` says
    of the paper's laws (there the actor's fixed point is ``w_a = w_c``), for the
    off-policy step, whose ``w_a'`` and ``w_c`` are not the same weights.  ``w_a'`` is
    the regularised solution (Tikhonov towards ``w_a`` at ``controller.replay.rcond``):
    the directions the windows do not excite are kept at ``w_a`` and the weakly excited
    ones shrunk towards it, so a small gap says that the regularised iteration has
    stopped moving, not by itself that the policy is optimal.  A robot with no episode
    kept (:func:`record_episode`) has no greedy policy: its gap is ``NaN`` and the mean
    is over the others'."""
    from .metrics import relative_gap

    gap = relative_gap(greedy.double().cpu(), ctrl.actor.weight.detach().double().cpu())
    return {"greedy_gap": float(gap.nanmean()), "per_robot": gap.tolist()}


def policy_moves(policies: list) -> dict:
    r"""How far each improvement moved the policy: ``|w_{k+1} - w_k| / |w_k|`` of robot 0's
    actor weights ``[l]`` as they were set (``{"policy_move": [K]}``; ``None`` where not
    finite).  With ``improve_by=off_policy`` and the full step, ``policy_move[k]`` is the
    greedy gap of policy ``k`` (:func:`greedy_gap`), so the list is the iteration's
    approach to its fixed point, improvement by improvement; with ``trainer.improve_step
    = s`` it is ``s`` times that gap."""
    from .metrics import relative_gap

    out = []
    for a, b in zip(policies, policies[1:]):
        v = float(relative_gap(b.double().cpu(), a.double().cpu()))
        out.append(v if math.isfinite(v) else None)
    return {"policy_move": out}


def policy_costs(
    cfg: DictConfig,
    x0: list,
    policies: list,
    key: str = "policy_cost",
    compile: bool | None = None,
) -> dict:
    """Policy iteration's learning curve (``trainer.improve_every``): the realised cost
    (8)-(9) from ``x0`` ``[n]`` of the initial policy and of each improved one (robot 0's
    actor weights ``[l]`` as they were set), each held constant with learning, probing
    and replay off, one robot each in one batch
    (:class:`~ftadp_torch.class_optimum.Population`): ``{key: [K + 1]}`` (a diverged
    policy's ``None``).  The episodes' own costs (``episode_cost``) carry the probing
    noise and the exploring starts; these do not.  ``key``: ``"policy_cost"`` from robot
    0's start, ``"policy_cost_x0"`` from ``trainer.x0`` itself where the robots start
    spread about it (``trainer.x0_spread``).  Beside it, ``key`` with ``cost`` read as
    ``rms_error_tail`` (``"policy_rms_error_tail"``, ``"policy_rms_error_tail_x0"``):
    each policy's tail RMS of ``|z|`` on the same runs, taken as the run's own
    ``rms_error_tail`` is (:meth:`~ftadp_torch.class_optimum.Population.tails`), so that
    a policy's cost and its tracking come from one simulation.  ``compile``: as for
    :class:`~ftadp_torch.class_optimum.Population` (the trainer passes its run's
    verdict)."""
    from .class_optimum import Population

    pop = Population(cfg, len(policies), x0, record=True, compile=compile)
    c = pop.costs(torch.stack(policies))
    tails = pop.tails()

    def listed(v: torch.Tensor) -> list:
        return [float(e) if math.isfinite(e) else None for e in v.tolist()]

    return {key: listed(c), key.replace("cost", "rms_error_tail"): listed(tails)}
