"""Off-policy policy iteration (``trainer.improve_by=off_policy``,
:mod:`ftadp_torch.off_policy`): the recorded episode gives back the actor's own input, and
on a linear plant one step from recorded data is Kleinman's step."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.linalg import solve_continuous_are, solve_continuous_lyapunov
from test_learning import _lqr_run

from ftadp_torch.off_policy import episode_data
from ftadp_torch.samples import Recorder


def _config(*overrides):
    from hydra import compose, initialize_config_dir
    from test_train import CONF

    from ftadp_torch.config import validate

    with initialize_config_dir(str(CONF), version_base="1.3"):
        return validate(compose("config", overrides=["logger=none", *overrides]))


def _record(cfg):
    """One episode of the config ``cfg``, every step of every robot recorded: ``(run,
    rec, applied)``, ``applied`` the inputs the simulator applied, ``[B, m]`` each."""
    from ftadp_torch.build import build
    from ftadp_torch.run_metrics import weights_of

    run = build(cfg)
    sim, ctrl, B = run.sim, run.controller, run.sim.batch
    n, m, N = run.plant.state_dim, run.plant.input_dim, run.plant.integrated_dim
    lc, la = (w.shape[1] for w in weights_of(ctrl, sim.x))
    rec = Recorder(1, run.steps + 1, B, B, N, n, m, lc, la, sim.x.dtype, sim.x.device)
    rec.record(sim.t, sim.x, ctrl.reference(sim.t), sim.u, *weights_of(ctrl, sim.x), n)
    applied = []
    for _ in range(run.steps):
        u = sim.step()
        applied.append(u.clone())
        rec.record(sim.t, sim.x, ctrl.reference(sim.t), u, *weights_of(ctrl, sim.x), n)
    return run, rec, applied


def test_the_recorded_episode_gives_the_actors_input():
    """Gamma rebuilt from an episode recorded at every step (the state, the reference, the
    delayed psi ``t1hat / dt`` steps back, before ``t1hat`` the first) is the controller's
    own: the actor's input at it equals, to rounding, the input that was applied over each
    step (no probing: the applied input is the actor's), also after the delay (0.5 s)
    has passed, where the delayed half of the paper's Gamma moves the control."""
    cfg = _config("learning=false", "trainer.t_final=0.7", "trainer.record_every=1")
    run, rec, applied = _record(cfg)
    ctrl, n, m = run.controller, run.plant.state_dim, run.plant.input_dim
    G, u = episode_data(ctrl, rec)
    assert G.shape == (run.steps + 1, 1, 4 * n) and u.shape == (run.steps + 1, 1, m)
    mu = ctrl.actor_input(G[:-1, 0], ctrl.actor.weight.expand(run.steps, -1))
    torch.testing.assert_close(u[:-1, 0], torch.cat(applied), rtol=0, atol=0)
    torch.testing.assert_close(mu, u[:-1, 0], rtol=1e-12, atol=1e-12)
    late = int(0.6 / cfg.trainer.dt)  # after the delay: z_delayed is no longer z(0)
    assert not torch.equal(G[late, 0, 2 * n : 3 * n], G[0, 0, :n])


def _value(K):
    """The value ``P`` of the policy ``u = -K x`` on lqr_check's plant (Q1 = I, R = 1)."""
    A, B = np.array([[0.0, 1.0], [-1.0, -2.0]]), np.array([[0.0], [1.0]])
    return solve_continuous_lyapunov((A - B @ K).T, -(np.eye(2) + K.T @ K))


def _kleinman(P_prev):
    K = np.array([[0.0, 1.0]]) @ P_prev  # B^T P, R = 1
    return K, _value(K)


def _kleinman_run(tmp_path, name, *overrides):
    """lqr_check's plant, both laws off, from the LQR of 10 Q1: episodes of 20 s from
    ``x0 = [1, 0]`` with the experiment's probing, an off-policy improvement after each
    but the last (the metrics of :func:`~test_learning._lqr_run`)."""
    return _lqr_run(
        tmp_path, name, "learning=false", "controller.replay.size=0",
        "trainer.improve_every=1", "trainer.improve_by=off_policy", "trainer.record_every=1",
        "trainer.t_final=20", "trainer.x0=[1.0,0.0]", *overrides,
    )  # fmt: skip


def _lqr10():
    """lqr_check's plant ``(A, B)`` and the Riccati solution ``P10`` of 10 Q1 (the
    initial policy's ``K0 = B^T P10``)."""
    A, B = np.array([[0.0, 1.0], [-1.0, -2.0]]), np.array([[0.0], [1.0]])
    return A, B, solve_continuous_are(A, B, 10 * np.eye(2), np.eye(1))


@pytest.mark.slow
@pytest.mark.parametrize("shared, shrink", [(False, False), (True, False), (True, True)])
def test_one_off_policy_step_is_kleinmans_step(tmp_path, shared, shrink):
    """lqr_check's plant, both laws off: from the LQR of 10 Q1 (``K0``), one episode of
    20 s with the experiment's probing, then one off-policy improvement, one more
    episode with the improved policy and, at the end, the critic solved for it alone.
    Kleinman's step from ``K0``: its value ``P0`` (Lyapunov) and ``K1 = R^-1 B^T P0``.
    The actor's weights on the monomials ``[x1^2, x1 x2, x2^2]`` act through
    ``B^T grad = [w2, 2 w3] x``: ``w2 = 2 P0_12``, ``w3 = P0_22`` (the first is not
    identified: ``B`` has no first row, so the Tikhonov term keeps it at ``K0``'s
    weight); the critic ends at the value ``P1`` of ``K1``.  The equations are
    the continuous ones to the trapezoid's second order in dt (0.01 s, windows of 0.5 s)
    and U(u) is ``u'Ru`` to ``(u / eps)^2 / 6 < 1e-4`` (eps = 100, |u| < 2.5): 1e-3.
    ``shared`` (``trainer.improve_shared``): two robots from other starts, their windows
    in one solve: the same step, and the same weights for both, to the last bit.
    ``shrink`` (``trainer.improve_shrink``): the step's standard error is the split
    halves' (below), so the step is taken whole but for ``(s / m)^2``, under 1e-6 of it:
    Kleinman's step all the same."""
    batch = ("trainer.batch_size=2", "trainer.x0_spread=0.5") if shared else ()
    m = _kleinman_run(
        tmp_path, "op", "trainer.episodes=2", f"trainer.improve_shared={shared}",
        f"trainer.improve_shrink={shrink}", *batch,
    )  # fmt: skip
    assert m["status"] == "ok", m["status"]
    assert m["episode_left_out"] == [0, 0]  # both episodes in the solves (the guard's 10)
    if shared:
        assert m["actor_weights"][0] == m["actor_weights"][1]
        assert m["critic_weights"][0] == m["critic_weights"][1]
    A, B, P10 = _lqr10()
    K1, P0 = _kleinman(P10)
    _, P1 = _kleinman(P0)
    w_a, w_c = np.array(m["actor_weights"][0]), np.array(m["critic_weights"][0])
    np.testing.assert_allclose(w_a[1:], [2 * P0[0, 1], P0[1, 1]], rtol=1e-3)
    # kept but for the eigen-solver's mixing of the null direction with the weakest
    # excited ones (machine eps times the Gram matrix's spread of eigenvalues)
    assert w_a[0] == pytest.approx(P10[0, 0], rel=1e-6)
    np.testing.assert_allclose(w_c, [P1[0, 0], 2 * P1[0, 1], P1[1, 1]], rtol=1e-3)
    assert m["policy_cost"][1] < m["policy_cost"][0]
    # the last evaluation's greedy policy is Kleinman's next, K2 = B^T P1 (the first
    # weight kept): greedy_gap |w_K2 - w_K1| / |w_K1|, each vector within 1e-3 of its
    # norm as above, so the gap within 2e-3
    w1 = np.array([P10[0, 0], 2 * P0[0, 1], P0[1, 1]])
    w2 = np.array([P10[0, 0], 2 * P1[0, 1], P1[1, 1]])
    gap = np.linalg.norm(w2 - w1) / np.linalg.norm(w1)
    assert m["greedy_gap"] == pytest.approx(gap, abs=2e-3) and gap > 0.05
    # the improvement's move, K0's weights to K1's (the first kept): the same 2e-3
    w0 = np.array([P10[0, 0], 2 * P10[0, 1], P10[1, 1]])
    move = np.linalg.norm(w1 - w0) / np.linalg.norm(w0)
    assert len(m["policy_move"]) == 1 and m["policy_move"][0] == pytest.approx(move, abs=2e-3)
    if not shared:
        assert "greedy_gap_noise" not in m  # one solve per robot: no halves to compare
        assert "policy_move_noise" not in m
        return
    # the improvement's step by halves: each robot alone Kleinman's step to K1, each
    # greedy vector within 1e-3 of |w_K1| of K1's, so the standard error (half their
    # distance, relative to |w_K0|) within 1e-3 |w_K1| / |w_K0|
    (s1,) = m["policy_move_noise"]
    assert 0 <= s1 < 1e-3 * np.linalg.norm(w1) / np.linalg.norm(w0), s1
    # the split halves are the two robots, each alone the same Kleinman's step: each
    # greedy vector within 1e-3 of |w_K2| of K2's, so their distance within 2e-3 |w_K2|
    # and the standard error (half of it, relative to |w_K1|) within 1e-3 |w_K2| / |w_K1|
    bound = 1e-3 * np.linalg.norm(w2) / np.linalg.norm(w1)
    assert 0 <= m["greedy_gap_noise"] < bound, (m["greedy_gap_noise"], bound)
    if shrink:  # the fraction taken: 1 - (s / m)^2, s < 1e-3 m / 0.05 at the move above
        assert len(m["policy_step"]) == 1 and 1 - 1e-6 < m["policy_step"][0] <= 1
    else:
        assert "policy_step" not in m


@pytest.mark.slow
@pytest.mark.parametrize("memory, solved", [(1, [1, 2, 2]), (2, [1, 2, 3])])
def test_the_earlier_policies_episodes_evaluate_the_current_policy(
    tmp_path, caplog, memory, solved
):
    """``trainer.episode_memory``: three episodes in the setting of
    :func:`test_one_off_policy_step_is_kleinmans_step`, an improvement after each of the
    first two.  With ``memory`` earlier episodes kept, the solves use the episodes
    ``solved`` (the log's count: the second improvement from ``K0``'s and ``K1``'s
    episodes, the last evaluation from two or all three), and the steps are still
    Kleinman's: the actor ends at ``K2 = B^T P1`` and the critic at the value ``P2`` of
    ``K2``.  The equations of an episode that ``K0`` drove are formed for the policy
    being evaluated and hold for its value exactly on this linear plant with its
    quadratic basis, so the same 1e-3 as there."""
    import logging

    with caplog.at_level(logging.INFO, logger="ftadp_torch.episodes"):
        m = _kleinman_run(
            tmp_path, "memory", "trainer.episodes=3", f"trainer.episode_memory={memory}"
        )
    assert m["status"] == "ok", m["status"]
    logged = [r.getMessage() for r in caplog.records if r.getMessage().startswith("off-policy")]
    assert [int(s.split(" from ")[1].split()[0]) for s in logged] == solved
    A, B, P10 = _lqr10()
    _, P0 = _kleinman(P10)
    _, P1 = _kleinman(P0)
    _, P2 = _kleinman(P1)
    w_a, w_c = np.array(m["actor_weights"][0]), np.array(m["critic_weights"][0])
    np.testing.assert_allclose(w_a[1:], [2 * P1[0, 1], P1[1, 1]], rtol=1e-3)
    np.testing.assert_allclose(w_c, [P2[0, 0], 2 * P2[0, 1], P2[1, 1]], rtol=1e-3)
    assert m["policy_cost"][2] < m["policy_cost"][1] < m["policy_cost"][0]


@pytest.mark.slow
@pytest.mark.parametrize("iterations, tol, steps", [(3, 0.0, 3), (10, 0.005, 4)])
def test_iterations_on_one_episode_are_kleinmans_steps(tmp_path, caplog, iterations, tol, steps):
    """``trainer.improve_iterations``: in the setting of
    :func:`test_one_off_policy_step_is_kleinmans_step`, the one improvement takes
    ``steps`` policy-iteration steps on the first episode's data (driven by ``K0``), each
    step's equations formed for the policy the step before gave, as Jiang and Jiang
    iterate on one data set: the actor ends at Kleinman's ``K_s = B^T P_{s-1}`` (the
    first weight kept at ``K0``'s), and the last evaluation, on the episode ``K_s``
    drove, gives its value ``P_s``.  The logged moves are Kleinman's,
    ``|w_{k+1} - w_k| / |w_k|``: 0.227, 0.084, 0.0134, 3.5e-4, ... .  With
    ``trainer.improve_tol=0.005`` the ten steps asked stop after the fourth, the first
    whose move is below it (the third's 0.0134 is not: both are farther from 0.005 than
    the moves' 2e-3 below).  Each step's equations hold to the 1e-3 of the one-step test
    for any policy evaluated from these data
    (:func:`test_the_earlier_policies_episodes_evaluate_the_current_policy`), and
    Kleinman's map is Newton's on the Riccati equation: an error in the policy a step
    starts from enters its result to second order near the fixed point (its derivative
    vanishes there), so the steps' errors do not add up and the last step's 1e-3 bounds
    the result (measured with three steps: 1.7e-4 on the actor, 9e-5 on the critic)."""
    import logging

    with caplog.at_level(logging.INFO, logger="ftadp_torch.episodes"):
        m = _kleinman_run(
            tmp_path, "iters", "trainer.episodes=2", f"trainer.improve_iterations={iterations}",
            f"trainer.improve_tol={tol}",
        )  # fmt: skip
    assert m["status"] == "ok", m["status"]
    A, B, P10 = _lqr10()
    Ps = [P10]
    for _ in range(steps + 1):
        Ps.append(_kleinman(Ps[-1])[1])  # the values of K0, K1, ...
    w_a, w_c = np.array(m["actor_weights"][0]), np.array(m["critic_weights"][0])
    P, Pv = Ps[steps], Ps[steps + 1]  # K_s = B^T P, its value Pv
    np.testing.assert_allclose(w_a[1:], [2 * P[0, 1], P[1, 1]], rtol=1e-3)
    assert w_a[0] == pytest.approx(P10[0, 0], rel=1e-6)
    np.testing.assert_allclose(w_c, [Pv[0, 0], 2 * Pv[0, 1], Pv[1, 1]], rtol=1e-3)
    logged = [r.getMessage() for r in caplog.records if "on the same episodes" in r.getMessage()]
    assert len(logged) == steps
    moves = [float(s.rsplit("move ", 1)[1]) for s in logged]
    ws = [np.array([P10[0, 0], 2 * P[0, 1], P[1, 1]]) for P in Ps[: steps + 1]]  # K0 ... K_s
    want = [np.linalg.norm(b - a) / np.linalg.norm(a) for a, b in zip(ws, ws[1:])]
    np.testing.assert_allclose(moves, want, atol=2e-3)  # each vector to 1e-3 of its norm
    assert m["policy_move"][0] == pytest.approx(
        np.linalg.norm(ws[-1] - ws[0]) / np.linalg.norm(ws[0]), abs=2e-3
    )


def test_the_memory_keeps_the_latest_episodes():
    """After an improvement ``data`` holds its last ``trainer.episode_memory`` episodes
    (the latest, the same tuples), also where the caller takes the actor's step
    (``actor=False``: :class:`~ftadp_torch.episodes.LineSearch`), and after the last
    evaluation (``final``) nothing."""
    from ftadp_torch.episodes import improve_from_data, record_episode

    cfg = _config(
        "experiment=lqr_check", "learning=false", "controller.replay.size=0",
        "trainer.t_final=3", "trainer.record_every=1", "trainer.episodes=4",
        "trainer.improve_every=1", "trainer.improve_by=off_policy",
        "trainer.episode_memory=2",
    )  # fmt: skip
    run, rec, _ = _record(cfg)
    ctrl, data = run.controller, []
    for _ in range(3):
        record_episode(ctrl, rec, data, 10.0)
    latest = data[1:]
    improve_from_data(cfg, ctrl, data)
    assert len(data) == 2 and all(a is b for a, b in zip(data, latest))
    record_episode(ctrl, rec, data, 10.0)
    latest = data[1:]
    improve_from_data(cfg, ctrl, data, actor=False)  # the line search's path
    assert len(data) == 2 and all(a is b for a, b in zip(data, latest))
    improve_from_data(cfg, ctrl, data, actor=False, final=True)
    assert data == []


def test_the_iterations_take_their_steps_and_stop_where_no_episode_is_kept(caplog):
    """``trainer.improve_iterations=3``: one improvement from an episode logs three steps,
    each the move of the step before's policy, and ends where three single
    improvements from the same data end (the same solves, in the same order, to the last
    bit); where no robot's episode is kept there is nothing to iterate on: no step is
    logged and the weights stay as they were."""
    import logging

    from ftadp_torch.episodes import improve_from_data, record_episode

    over = ("experiment=lqr_check", "learning=false", "controller.replay.size=0",
            "trainer.t_final=3", "trainer.record_every=1", "trainer.episodes=2",
            "trainer.improve_every=1", "trainer.improve_by=off_policy")  # fmt: skip
    cfg, one = _config(*over, "trainer.improve_iterations=3"), _config(*over)
    run, rec, _ = _record(cfg)
    ctrl = run.controller
    w0 = [p.detach().clone() for p in (ctrl.critic.weight, ctrl.actor.weight)]
    data = []
    record_episode(ctrl, rec, data, 10.0)
    episode = list(data)
    with caplog.at_level(logging.INFO, logger="ftadp_torch.episodes"):
        improve_from_data(cfg, ctrl, data)
    steps = [r.getMessage() for r in caplog.records if "on the same episodes" in r.getMessage()]
    assert len(steps) == 3 and steps[0].startswith("off-policy step 1 of 3")
    w3 = [p.detach().clone() for p in (ctrl.critic.weight, ctrl.actor.weight)]
    with torch.no_grad():
        ctrl.critic.weight.copy_(w0[0])
        ctrl.actor.weight.copy_(w0[1])
    for _ in range(3):
        improve_from_data(one, ctrl, list(episode))
    assert torch.equal(ctrl.critic.weight, w3[0]) and torch.equal(ctrl.actor.weight, w3[1])

    G, u, _ = episode[0]
    none = [(G, u, torch.zeros_like(episode[0][2]))]
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="ftadp_torch.episodes"):
        improve_from_data(cfg, ctrl, none)
    assert not [r for r in caplog.records if "on the same episodes" in r.getMessage()]
    assert torch.equal(ctrl.critic.weight, w3[0]) and torch.equal(ctrl.actor.weight, w3[1])


@pytest.mark.slow
def test_a_damped_off_policy_step_moves_that_fraction_of_the_way(tmp_path):
    """``trainer.improve_step=0.25`` in the setting of
    :func:`test_one_off_policy_step_is_kleinmans_step`: the actor moves a quarter of the
    way from ``K0`` to Kleinman's ``K1``, to ``Kh = K0 + (K1 - K0) / 4`` (the identified
    weights ``w2, w3`` a quarter of the way, the first kept), and the critic ends at the
    value ``Ph`` of ``Kh`` (Lyapunov), not of ``K1``; the last evaluation's greedy policy
    is ``B^T Ph``, and ``greedy_gap`` the move to it.  The same 1e-3 as there (the step
    is the undamped one's, moved exactly; the critic's equations the same)."""
    m = _kleinman_run(tmp_path, "damped", "trainer.episodes=2", "trainer.improve_step=0.25")
    assert m["status"] == "ok", m["status"]
    A, B, P10 = _lqr10()
    K0, P0 = _kleinman(P10)  # the initial policy and its value
    K1 = B.T @ P0  # Kleinman's step
    Kh = K0 + (K1 - K0) / 4
    Ph = _value(Kh)
    w_a, w_c = np.array(m["actor_weights"][0]), np.array(m["critic_weights"][0])
    np.testing.assert_allclose(w_a[1:], [2 * Kh[0, 0], Kh[0, 1]], rtol=1e-3)
    assert w_a[0] == pytest.approx(P10[0, 0], rel=1e-6)
    np.testing.assert_allclose(w_c, [Ph[0, 0], 2 * Ph[0, 1], Ph[1, 1]], rtol=1e-3)
    # the undamped step's critic would be the value of K1: far from this one
    assert np.abs(_value(K1) - Ph).max() > 0.05 * np.abs(Ph).max()
    wh = np.array([P10[0, 0], 2 * Kh[0, 0], Kh[0, 1]])
    w2 = np.array([P10[0, 0], 2 * Ph[0, 1], Ph[1, 1]])
    gap = np.linalg.norm(w2 - wh) / np.linalg.norm(wh)
    assert m["greedy_gap"] == pytest.approx(gap, abs=2e-3) and gap > 0.05
    # the move a quarter of the full step's (K0's weights to K1's), to the same 2e-3
    w0 = np.array([P10[0, 0], 2 * K0[0, 0], K0[0, 1]])
    w1 = np.array([P10[0, 0], 2 * K1[0, 0], K1[0, 1]])
    move = np.linalg.norm(w1 - w0) / np.linalg.norm(w0) / 4
    assert m["policy_move"][0] == pytest.approx(move, abs=2e-3)


@pytest.mark.slow
@pytest.mark.parametrize("critic_degree", [2, 4])
def test_the_off_policy_step_with_the_actor_on_a_basis_of_its_own(tmp_path, critic_degree):
    """The actor on a basis of its own (``actor_basis``; the value's gradient in the
    inputs' directions is then identified in the actor's basis, the value in the
    critic's): the setting of :func:`test_one_off_policy_step_is_kleinmans_step`, the
    actor on the quadratic monomials of ``x``.  With the critic on the same monomials (a
    second basis object: the separate path) the step is the shared path's to rounding;
    with the critic on the monomials of degrees 2 to 4 (3 + 4 + 5 features) the actor
    still takes Kleinman's ``K1`` and the critic ends at the value of ``K1`` on its
    quadratic monomials with its cubic and quartic weights at zero, to the same 1e-3
    (``P1``'s value is quadratic; ``U(u)``'s quartic part, ``(u / eps)^2 / 6 < 1e-4`` of
    it, and the trapezoid's second-order error are all the rest)."""
    common = (
        "learning=false", "controller.replay.size=0", "trainer.episodes=2",
        "trainer.improve_every=1", "trainer.improve_by=off_policy", "trainer.record_every=1",
        "trainer.t_final=20", "trainer.x0=[1.0,0.0]",
    )  # fmt: skip
    actor = ("+basis@actor_basis=polynomial", "actor_basis.inputs=[z]", "actor_basis.degree=2")
    m = _lqr_run(tmp_path, "sep", *common, *actor, f"critic_basis.degree={critic_degree}")
    assert m["status"] == "ok", m["status"]
    assert "actor_critic_gap" not in m  # not defined between two bases
    w_a, w_c = np.array(m["actor_weights"][0]), np.array(m["critic_weights"][0])
    assert w_a.shape == (3,) and w_c.shape == ({2: 3, 4: 12}[critic_degree],)
    A, B, P10 = _lqr10()
    K1, P0 = _kleinman(P10)
    _, P1 = _kleinman(P0)
    np.testing.assert_allclose(w_a[1:], [2 * P0[0, 1], P0[1, 1]], rtol=1e-3)
    np.testing.assert_allclose(w_c[:3], [P1[0, 0], 2 * P1[0, 1], P1[1, 1]], rtol=1e-3)
    np.testing.assert_allclose(w_c[3:], 0.0, atol=1e-3 * np.abs(P1).max())
    assert m["policy_cost"][1] < m["policy_cost"][0]
    if critic_degree == 2:  # the same equations as the shared basis's, summed otherwise
        ref = _lqr_run(tmp_path, "one", *common)
        np.testing.assert_allclose(w_a, ref["actor_weights"][0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(w_c, ref["critic_weights"][0], rtol=1e-9, atol=1e-12)


def test_an_off_policy_run_checks_its_value_without_its_noise(tmp_path):
    """``experiment=policy_iteration_off_policy`` shortened (three episodes of 0.3 s, one
    short improvement): the value check of its probed run is a run of its own, one episode of
    8 robots with the probing and the policy iteration off (its config is valid although
    the run logs one robot), and the run ends ``ok`` with a finite ``value_error``."""
    from hydra import compose, initialize_config_dir
    from test_train import CONF

    from ftadp_torch.train import train

    overrides = ["experiment=policy_iteration_off_policy", "logger=none",
                 "trainer.figures=false", "trainer.progress=false", "trainer.t_final=0.3",
                 "trainer.episodes=3", "trainer.improve_every=1",
                 "controller.replay.rcond=0.5",  # a short step: 0.3 s of data
                 "trainer.value_check.horizon=0.5", f"+run_dir={tmp_path}"]  # fmt: skip
    with initialize_config_dir(str(CONF), version_base="1.3"):
        m = train(compose("config", overrides=overrides))
    assert m["status"] == "ok"
    assert m["value_check"]["backend"] != "compiled" and np.isfinite(m["value_error"])
    assert m["value_check"]["samples"] == 8 and len(m["policy_cost"]) == 3
    assert np.isfinite(m["greedy_gap"]) and len(m["per_robot"]["greedy_gap"]) == 1


@pytest.mark.parametrize("mode", ["same", "redraw"])
def test_each_exploring_episode_redraws_its_probing(tmp_path, mode):
    """``trainer.episode_probing=redraw``: with learning off and no exploring starts, the
    episodes differ only by the probing noise; an exploring episode's has new phases (its
    cost differs), and the last episode's are the run's own again (its cost equals the
    first's to the last bit); ``same`` repeats the first episode three times."""
    m = _lqr_run(
        tmp_path, mode, "learning=false", "controller.replay.size=0", "trainer.episodes=3",
        "trainer.t_final=5", f"trainer.episode_probing={mode}",
    )  # fmt: skip
    c = m["episode_cost"]
    assert c[2] == c[0]
    assert (c[1] != c[0]) == (mode == "redraw"), c


def _recorded_episode(*overrides):
    """One episode of ``experiment=lqr_check`` (learning off, 3 s, every step of two
    robots recorded): ``(ctrl, rec)``."""
    cfg = _config(
        "experiment=lqr_check", "learning=false", "controller.replay.size=0",
        "trainer.t_final=3", "trainer.record_every=1", "trainer.batch_size=2",
        "trainer.x0=[1.0,0.0]", "trainer.x0_spread=0.5", *overrides,
    )  # fmt: skip
    run, rec, _ = _record(cfg)
    return run.controller, rec


def _solve(ctrl, data, w0):
    """The shared off-policy step from the weights ``w0 = (w_c, w_a)``: the new
    ``[w_c, w_a]`` of robot 0 and the greedy weights."""
    from ftadp_torch.off_policy import improve_off_policy

    with torch.no_grad():
        ctrl.critic.weight.copy_(w0[0])
        ctrl.actor.weight.copy_(w0[1])
    _, greedy = improve_off_policy(ctrl, data, 5, 1e-10, shared=True)
    w = torch.cat((ctrl.critic.weight[0], ctrl.actor.weight[0])).clone()
    return w, greedy


def test_the_greedy_steps_noise_is_the_distance_of_the_split_halves():
    """:func:`~ftadp_torch.off_policy.greedy_step_noise` on normal equations whose
    solutions are known: each even robot's equations solved by ``s_e``, each odd one's by
    ``s_o`` (``H_r = X_r^T X_r`` of full rank, ``b_r = -H_r s``), so the halves' solves
    give ``s_e`` and ``s_o`` but for the Tikhonov term (``rcond`` 1e-12 of the largest
    eigenvalue, its pull ``mu / lam_min`` under 1e-9 of the distance to the weights:
    1e-8) and the noise is ``|s_e[l_c:] - s_o[l_c:]| sqrt(n_e n_o) / (n_e + n_o) /
    |w_a|``. Five robots (three even, two odd), then robot 3's episode left out (two of
    three against one), then every odd robot's (``NaN``)."""
    from types import SimpleNamespace as net

    from ftadp_torch.off_policy import greedy_step_noise

    gen = torch.Generator().manual_seed(0)
    lc, la, B = 3, 4, 5
    X = torch.randn(B, 40, lc + la, generator=gen, dtype=torch.float64)
    H = X.transpose(1, 2) @ X
    s_e, s_o = (torch.randn(lc + la, generator=gen, dtype=torch.float64) for _ in range(2))
    sol = torch.stack([s_e if r % 2 == 0 else s_o for r in range(B)])
    b = -(H @ sol.unsqueeze(-1)).squeeze(-1)
    w = torch.randn(B, lc + la, generator=gen, dtype=torch.float64)
    critic = net(n_features=lc, weight=w[:, :lc], fit_weight=lambda: w[:, :lc])
    ctrl = net(critic=critic, actor=net(weight=w[:, lc:]))
    d = float(torch.linalg.vector_norm(s_e[lc:] - s_o[lc:]) / torch.linalg.vector_norm(w[0, lc:]))
    keep = torch.ones(B, dtype=torch.bool)
    assert greedy_step_noise(ctrl, [(None, None, keep)], H, b, 1e-12) == pytest.approx(
        d * np.sqrt(3 * 2) / 5, rel=1e-8
    )
    # robot 3 left out: its equations are zero (normal_equations' where), n_o = 1; two
    # episodes of the same robots count twice
    out = keep.clone()
    out[3] = False
    H3, b3 = H.clone(), b.clone()
    H3[3], b3[3] = 0.0, 0.0
    data = [(None, None, out), (None, None, out)]
    assert greedy_step_noise(ctrl, data, H3, b3, 1e-12) == pytest.approx(
        d * np.sqrt(6 * 2) / 8, rel=1e-8
    )
    odd_out = torch.tensor([True, False, True, False, True])
    assert np.isnan(greedy_step_noise(ctrl, [(None, None, odd_out)], H, b, 1e-12))


def test_the_shrinkage_is_the_positive_part_james_stein_factor():
    """:func:`~ftadp_torch.off_policy.shrinkage`: ``max(0, 1 - (s / m)^2)``; the whole
    step where ``s`` is not known, none where there is no step."""
    from ftadp_torch.off_policy import shrinkage

    assert shrinkage(0.1, 0.05) == pytest.approx(0.75, rel=1e-15)
    assert shrinkage(0.08, 0.031) == pytest.approx(1 - (0.031 / 0.08) ** 2, rel=1e-15)
    assert shrinkage(0.1, 0.1) == 0.0 and shrinkage(0.754, 0.951) == 0.0
    assert shrinkage(0.1, float("nan")) == 1.0
    assert shrinkage(0.0, 0.1) == 0.0 and shrinkage(float("nan"), 0.1) == 0.0


def test_a_shrunk_step_moves_the_actor_that_fraction_of_the_greedy_step(caplog):
    """``trainer.improve_shrink`` on one episode of the robot (four robots, 1 s, the
    shared experiment's probing, so that the halves disagree): the critic is the full
    step's (the same solve, to the last bit), and the actor moves ``f = 1 - (s / m)^2``
    of the way to the greedy policy, ``m`` the full step's move and ``s``
    :func:`~ftadp_torch.off_policy.greedy_step_noise` of the same equations, each
    computed here from a second recording of the same run (deterministic); ``f``, in
    (0, 1) here, is appended to ``steps`` and logged."""
    import logging

    from ftadp_torch.episodes import improve_from_data, record_episode
    from ftadp_torch.off_policy import greedy_step_noise, improve_off_policy, normal_equations

    cfg = _config(
        "experiment=policy_iteration_shared", "trainer.t_final=1", "trainer.batch_size=4",
        "trainer.episodes=2", "trainer.improve_shrink=true",
    )  # fmt: skip
    runs = [_record(cfg) for _ in range(2)]
    (a, rec_a, _), (b, rec_b, _) = runs
    data_a, data_b = [], []
    record_episode(a.controller, rec_a, data_a, 10.0)
    record_episode(b.controller, rec_b, data_b, 10.0)
    ctrl = b.controller
    w_a = ctrl.actor.weight.detach().clone()
    H, bb = normal_equations(ctrl, data_b, int(cfg.controller.replay.every))
    s = greedy_step_noise(ctrl, data_b, H, bb, float(cfg.controller.replay.rcond))
    improve_off_policy(ctrl, data_b, int(cfg.controller.replay.every),
                       float(cfg.controller.replay.rcond), shared=True)  # fmt: skip
    g = ctrl.actor.weight.detach().clone()
    m = float(torch.linalg.vector_norm(g[0] - w_a[0]) / torch.linalg.vector_norm(w_a[0]))
    f = 1 - (s / m) ** 2
    assert 0 < f < 1, (s, m)
    steps, noises = [], []
    with caplog.at_level(logging.INFO, logger="ftadp_torch.episodes"):
        improve_from_data(cfg, a.controller, data_a, steps=steps, noises=noises)
    assert steps == [pytest.approx(f, rel=1e-12)] and noises == [pytest.approx(s, rel=1e-12)]
    assert torch.equal(a.controller.critic.weight, ctrl.critic.weight)
    torch.testing.assert_close(
        a.controller.actor.weight, w_a + f * (g - w_a), rtol=1e-12, atol=1e-12
    )
    assert "off-policy step shrunk to" in caplog.text


def test_each_shared_step_records_its_standard_error(tmp_path, caplog):
    """``policy_move_noise``: each shared one-step improvement appends its greedy step's
    :func:`~ftadp_torch.off_policy.greedy_step_noise` from the normal equations that the
    step then solves (formed once: the step is the one without the figure, to the last
    bit; the robot's shared experiment on four robots, 1 s, as above, where the halves
    disagree).  Through the trainer (lqr_check's plant, two robots, two improvements) the
    list is in metrics.json and TensorBoard (``policy/move_noise``, steps 1 and 2);
    absent where an improvement is more than one step (``trainer.improve_iterations``)."""
    import logging

    from test_train import tb_scalars, train_here

    from ftadp_torch.episodes import improve_from_data, record_episode
    from ftadp_torch.off_policy import greedy_step_noise, improve_off_policy, normal_equations

    cfg = _config(
        "experiment=policy_iteration_shared", "trainer.t_final=1", "trainer.batch_size=4",
        "trainer.episodes=2",
    )  # fmt: skip
    (a, rec_a, _), (b, rec_b, _) = (_record(cfg) for _ in range(2))
    data_a, data_b = [], []
    record_episode(a.controller, rec_a, data_a, 10.0)
    record_episode(b.controller, rec_b, data_b, 10.0)
    every, rcond = int(cfg.controller.replay.every), float(cfg.controller.replay.rcond)
    H, bb = normal_equations(b.controller, data_b, every)
    s = greedy_step_noise(b.controller, data_b, H, bb, rcond)
    improve_off_policy(b.controller, data_b, every, rcond, shared=True)
    noises = []
    with caplog.at_level(logging.INFO, logger="ftadp_torch.episodes"):
        improve_from_data(cfg, a.controller, data_a, noises=noises)
    assert noises == [pytest.approx(s, rel=1e-12)] and s > 0
    assert "standard error by split halves" in caplog.text
    for net in ("critic", "actor"):
        assert torch.equal(getattr(a.controller, net).weight, getattr(b.controller, net).weight)
    # through the trainer
    args = ["experiment=lqr_check", "learning=false", "controller.replay.size=0",
            "trainer.episodes=3", "trainer.improve_every=1", "trainer.improve_by=off_policy",
            "trainer.record_every=1", "trainer.t_final=2", "trainer.x0=[1.0,0.0]",
            "trainer.batch_size=2", "trainer.x0_spread=0.5", "trainer.improve_shared=true",
            "trainer.figures=false"]  # fmt: skip
    m = train_here(tmp_path / "pi", *args)
    noise = m["policy_move_noise"]
    assert len(noise) == len(m["policy_move"]) == 2 and all(v > 0 for v in noise), noise
    ev = tb_scalars(tmp_path / "pi").Scalars("policy/move_noise")
    assert [e.step for e in ev] == [1, 2]
    for e, v in zip(ev, noise):
        assert e.value == pytest.approx(v, rel=1e-6)  # (stored as float32)
    m = train_here(tmp_path / "it", *args, "trainer.improve_iterations=2", "logger=none")
    assert "policy_move_noise" not in m and len(m["policy_move"]) == 2


def test_an_episode_that_left_the_tracking_regime_is_left_out_of_the_solve():
    """``trainer.episode_guard``: robot 1's recorded episode blown up after 1 s (its state
    a thousand times larger from there on: the error 1e3 times its initial one, past the
    guard's 10) is left out of the shared solve, and the solve is robot 0's alone: the
    same as with robot 1's episode replaced by a copy of robot 0's (the normal equations
    doubled, their Tikhonov solution the same: ``mu`` scales with ``H``; the doubling is
    exact in floating point, 1e-10 of the weights leaves the eigen-solver's rounding); one
    with NaN data is left out whatever the guard.  Without the guard the blown-up
    episode is kept and moves the solution by more than its own size; where no robot
    is kept the weights stay and the greedy policy is NaN."""
    from ftadp_torch.episodes import record_episode

    ctrl, rec = _recorded_episode()
    w0 = tuple(p.detach().clone() for p in (ctrl.critic.weight, ctrl.actor.weight))
    n = ctrl.n
    dup = []
    assert record_episode(ctrl, rec, dup, 10.0) == 0 and dup[0][2].tolist() == [True, True]
    G, u, _ = dup[0]
    dup[0] = (torch.stack((G[:, 0], G[:, 0]), 1), torch.stack((u[:, 0], u[:, 0]), 1), dup[0][2])
    w_dup, g_dup = _solve(ctrl, dup, w0)

    late = int(1.0 / 0.01)  # lqr_check's dt = 0.01 s
    rec.data["x"][late : rec.k, 1, :n] *= 1e3
    rec.data["err"][late : rec.k, 1] *= 1e3
    guarded, unguarded = [], []
    assert record_episode(ctrl, rec, guarded, 10.0) == 1
    assert guarded[0][2].tolist() == [True, False]
    w_g, g_g = _solve(ctrl, guarded, w0)
    torch.testing.assert_close(w_g, w_dup, rtol=1e-10, atol=1e-10 * float(w_dup.abs().max()))
    torch.testing.assert_close(g_g, g_dup, rtol=1e-10, atol=1e-10 * float(g_dup.abs().max()))

    assert record_episode(ctrl, rec, unguarded, None) == 0
    w_u, _ = _solve(ctrl, unguarded, w0)
    assert float((w_u - w_dup).norm()) > float(w_dup.norm())

    rec.data["x"][late : rec.k, 1, :n] = float("nan")
    nan = []
    assert record_episode(ctrl, rec, nan, None) == 1 and nan[0][2].tolist() == [True, False]
    w_n, _ = _solve(ctrl, nan, w0)
    torch.testing.assert_close(w_n, w_dup, rtol=1e-10, atol=1e-10 * float(w_dup.abs().max()))

    none = [(G, u, torch.tensor([False, False]))]
    w_0, g_0 = _solve(ctrl, none, w0)
    assert torch.equal(w_0, torch.cat((w0[0][0], w0[1][0])))
    assert bool(g_0.isnan().all())


def test_a_run_leaves_out_the_episodes_that_left_the_tracking_regime(tmp_path):
    """Through ``ftadp-train`` (``experiment=lqr_check``, learning off, two episodes of
    5 s, one off-policy improvement per robot, four robots from the reference spread by
    U(-2, 2), probing 5 and ``trainer.episode_guard=1``: an error that rises above its
    initial one, or above 1, is out): the last episode's count in ``episode_left_out``
    is the rule recomputed from the saved trajectory (every step, every robot), some
    robots but not all, and TensorBoard's ``episode/left_out`` is the list; each robot
    left out has no greedy gap and the run's is the mean of the others'.  The value
    check and the policy costs run their frozen configs with the guard reset (a config
    error otherwise)."""
    from test_train import read_metrics, tb_scalars, train_here

    run = tmp_path / "guard"
    train_here(
        run, "experiment=lqr_check", "learning=false", "controller.replay.size=0",
        "trainer.episodes=2", "trainer.improve_every=1", "trainer.improve_by=off_policy",
        "trainer.record_every=1", "trainer.t_final=5", "trainer.x0=[0.0,0.0]",
        "trainer.batch_size=4", "trainer.x0_spread=2.0", "trainer.episode_guard=1",
        "controller.probing.amplitude=5", "trainer.value_check.samples=2",
        "trainer.figures=false",
    )  # fmt: skip
    m = read_metrics(run)
    assert m["status"] == "ok", m["status"]
    err = np.load(run / "trajectory.npz")["err"]
    out = ~(err <= np.maximum(err[0], 1.0)).all(0)
    assert 0 < out.sum() < 4 and len(m["episode_left_out"]) == 2
    assert m["episode_left_out"][-1] == out.sum()
    ev = tb_scalars(run).Scalars("episode/left_out")
    assert [(e.step, e.value) for e in ev] == list(enumerate(m["episode_left_out"]))
    gaps = m["per_robot"]["greedy_gap"]
    assert [g is None for g in gaps] == out.tolist()
    assert m["greedy_gap"] == pytest.approx(np.mean([g for g in gaps if g is not None]))
    assert np.isfinite(m["value_error"]) and len(m["policy_cost"]) == 2


def _cost(K, x0=(1.0, 0.0)):
    """``x0' P_K x0``, the cost of ``u = -K x`` on lqr_check's plant (Q1 = I, R = 1)."""
    x = np.array(x0)
    return float(x @ _value(K) @ x)


def _sampled_cost(K, x0=(1.0, 0.0), dt=0.01):
    """The run's own cost of ``u = -K x`` on lqr_check's plant: the input held over each
    step of ``dt`` (the exact zero-order-hold discretisation, which RK4 integrates to
    ``dt^4``) and the cost summed by the left rule, ``dt x0' S x0`` with ``S = Q + K'K +
    F' S F``, ``F = Ad - Bd K`` (the first-order error of the left rule, 1 % here, is
    in both)."""
    from scipy.linalg import expm, solve_discrete_lyapunov

    A, B = np.array([[0.0, 1.0], [-1.0, -2.0]]), np.array([[0.0], [1.0]])
    E = expm(np.block([[A, B], [np.zeros((1, 3))]]) * dt)
    F = E[:2, :2] - E[:2, 2:] @ K
    x = np.array(x0)
    return float(dt * x @ solve_discrete_lyapunov(F.T, np.eye(2) + K.T @ K) @ x)


@pytest.mark.slow
def test_a_line_searched_step_takes_the_full_step_where_it_lowers_the_cost(tmp_path):
    """``trainer.improve_search=[1.0,0.5]`` in the setting of
    :func:`test_one_off_policy_step_is_kleinmans_step` (one robot): Kleinman's step
    lowers the cost from every state, so the full step is taken (``policy_step`` [1]) and
    the actor ends at ``K1``, to the 1e-3 of that test."""
    m = _lqr_run(
        tmp_path, "ls", "learning=false", "controller.replay.size=0", "trainer.episodes=2",
        "trainer.improve_every=1", "trainer.improve_by=off_policy", "trainer.record_every=1",
        "trainer.t_final=20", "trainer.x0=[1.0,0.0]", "trainer.improve_search=[1.0,0.5]",
    )  # fmt: skip
    assert m["status"] == "ok" and m["policy_step"] == [1.0]
    A, B, P10 = _lqr10()
    _, P0 = _kleinman(P10)
    np.testing.assert_allclose(m["actor_weights"][0][1:], [2 * P0[0, 1], P0[1, 1]], rtol=1e-3)
    assert m["policy_cost"][1] < m["policy_cost"][0]


@pytest.mark.parametrize("fractions", [[1.0, 0.5], [1.0]])
def test_a_line_search_backs_off_a_step_that_raises_the_cost(tmp_path, fractions):
    """``trainer.improve_search`` on the critic's improvement (``lqr_check``, both laws
    off, one improvement): a critic whose greedy gain overshoots the optimum, ``Kt = K0
    + 1.5 (K* - K0)`` from the LQR of 10 Q1 (``K0``), costs more from ``x0 = [1, 0]``
    than ``K0`` (2.39 against 1.96, Lyapunov), and half the step less (1.47).  With
    ``[1, 0.5]`` the half step is taken: the actor exactly half way (a lerp), the costs
    the sampled-data ones (:func:`_sampled_cost`) to 1e-3 (``U(u)`` is ``u'Ru`` to
    1e-4, as in the Kleinman tests); with ``[1]`` no step lowers the cost and the policy
    stays, bit for bit.  ``policy_cost`` never rises.  The value check and the policy
    costs run their frozen configs with the search reset (a config error otherwise)."""
    A, B, P10 = _lqr10()
    Ps = solve_continuous_are(A, B, np.eye(2), np.eye(1))
    K0, Ks = B.T @ P10, B.T @ Ps
    Kt, Kh = K0 + 1.5 * (Ks - K0), K0 + 0.75 * (Ks - K0)
    assert _cost(Kt) > 1.2 * _cost(K0) and _cost(Kh) < 0.8 * _cost(K0)  # the premise
    w0 = np.array([P10[0, 0], 2 * K0[0, 0], K0[0, 1]])  # u = -(w2 / 2 x1 + w3 x2)
    wt = [float(P10[0, 0]), float(2 * Kt[0, 0]), float(Kt[0, 1])]
    m = _lqr_run(
        tmp_path, "back", "learning=false", "controller.replay.size=0",
        "trainer.episodes=2", "trainer.improve_every=1", "trainer.t_final=20",
        "trainer.x0=[1.0,0.0]", f"controller.critic_init={{init: {wt}}}",
        f"trainer.improve_search={fractions}", "trainer.value_check.samples=2",
    )  # fmt: skip
    # (the critic, held at the overshooting weights, is not the positive definite value
    # of any policy: lqr_check's Riccati check says so, and the status with it)
    assert m["status"] == "critic_indefinite" and np.isfinite(m["value_error"])
    w_a, c = np.array(m["actor_weights"][0]), m["policy_cost"]
    np.testing.assert_allclose(c[0], _sampled_cost(K0), rtol=1e-3)
    if len(fractions) == 2:
        assert m["policy_step"] == [0.5]
        np.testing.assert_allclose(w_a, w0 + 0.5 * (np.array(wt) - w0), rtol=1e-12)
        np.testing.assert_allclose(c[1], _sampled_cost(Kh), rtol=1e-3)
        assert c[1] < c[0]
    else:
        assert m["policy_step"] == [0.0]
        w_init = np.load(tmp_path / "back" / "policies.npz")["actor"][0]
        assert w_a.tolist() == w_init.tolist() and c[1] == c[0]


def test_nuisance_monomials_stay_in_the_solve_and_leave_the_value(tmp_path):
    """``critic_basis.nuisance``: the critic's monomials without a factor of ``z`` (on the
    cubic Gamma of the robot, ``n = 2``: those of the other six inputs alone, 21 + 56 =
    77 of 156) are held apart.  One shared step from the same recorded episode (the
    robot's shared experiment, four robots, 0.5 s) is the whole basis's step to the last
    bit: the same greedy policy and its standard error, the critic's weights and the
    nuisance ones together the plain critic's; the critic's ``weight`` zero at those
    monomials and the nuisance weights zero elsewhere, so its value is the plain
    critic's sum over the monomials with a factor of ``z`` alone.  Through the trainer
    the split is in ``metrics.json`` and the nuisance weights in the checkpoint."""
    from test_train import train_here

    from ftadp_torch.episodes import record_episode
    from ftadp_torch.off_policy import greedy_step_noise, improve_off_policy, normal_equations

    args = ("experiment=policy_iteration_shared_cubic_nuisance", "trainer.t_final=0.5",
            "trainer.batch_size=4", "trainer.episodes=2")  # fmt: skip
    cfg = _config(*args)
    runs = [_record(cfg), _record(_config(*args, "critic_basis.nuisance=false"))]
    (a, rec_a, _), (b, rec_b, _) = runs
    data_a, data_b = [], []
    record_episode(a.controller, rec_a, data_a, 10.0)
    record_episode(b.controller, rec_b, data_b, 10.0)
    for x, y in zip(data_a[0], data_b[0]):
        assert torch.equal(x, y)  # (the critic drives nothing with the laws off)
    ca, cb = a.controller.critic, b.controller.critic
    mask = torch.tensor([all(i >= 2 for i in c) for c in ca.basis.monomials])
    assert int(mask.sum()) == 77 and ca.n_features == 156
    assert torch.equal(ca.nuisance_mask.cpu(), mask) and cb.nuisance_mask is None
    assert torch.equal(ca.fit_weight(), cb.weight)  # the initial weights, split
    every, rcond = int(cfg.controller.replay.every), float(cfg.controller.replay.rcond)
    noise = []
    for run, data in ((a, data_a), (b, data_b)):
        H, bb = normal_equations(run.controller, data, every)
        noise.append(greedy_step_noise(run.controller, data, H, bb, rcond))
        improve_off_policy(run.controller, data, every, rcond, shared=True)
    assert noise[0] == noise[1] and noise[0] > 0
    assert torch.equal(a.controller.actor.weight, b.controller.actor.weight)
    assert torch.equal(ca.fit_weight(), cb.weight)
    assert torch.all(ca.weight[:, mask] == 0) and torch.all(ca.nuisance[:, ~mask] == 0)
    for k in (0, 250, 500):  # the four robots' Gamma [4, 8] at 0, 0.25 and 0.5 s
        G = data_a[0][0][k]
        part = (cb.weight * cb.features(G))[:, ~mask].sum(-1)
        assert torch.allclose(ca.value(G), part, rtol=1e-12, atol=0)
        assert (cb.value(G) - part).abs().min() > 1e-6  # the nuisance weights hold a part
    # through the trainer: the split in metrics.json, the nuisance weights in the checkpoint
    m = train_here(tmp_path / "run", "experiment=policy_iteration_shared_cubic_nuisance",
                   "trainer.t_final=0.3", "trainer.batch_size=4", "trainer.episodes=2",
                   "trainer.figures=false", "logger=none", "trainer.value_check.samples=2",
                   "trainer.value_check.horizon=0.2")  # fmt: skip
    w, nu = torch.tensor(m["critic_weights"]), torch.tensor(m["critic_nuisance_weights"])
    assert torch.all(w[:, mask] == 0) and torch.all(nu[:, ~mask] == 0) and nu.abs().sum() > 0
    assert m["value_error"] is not None and m["greedy_gap"] > 0
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert torch.equal(ckpt["controller"]["critic.nuisance"].cpu().to(nu.dtype), nu)
