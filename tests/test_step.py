"""The fused step (``ftadp_torch.step``, the batch layout of ``FusedLoop``) equals the
generic eager step (``Simulator.step`` with ``FTADPController.__call__``) on every basis,
plant and option it allows, and refuses the rest by name.

The closed forms of the bases' products are exact rearrangements of the Jacobian's
(``test_basis_products_equal_the_jacobian``), so a fused run differs from the eager one
by rounding alone; with ``b = 1`` (no ``sig(z)^(2b-1)`` chattering band, see
``ftadp_torch.fused``) 400 steps agree to 1e-10."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from helpers import assert_same_run

from ftadp_torch.bases import MLPBasis, PolynomialBasis, RBFBasis
from ftadp_torch.controller import FTADPController
from ftadp_torch.excitation import ProbingNoise
from ftadp_torch.fused import FusedLoop
from ftadp_torch.networks import Actor, Critic
from ftadp_torch.sim import Simulator
from ftadp_torch.systems import (
    ConstantReference,
    LinearSystem,
    SinusoidDisturbance,
    SinusoidReference,
    VamvoudakisLewis2010,
    WheeledMobileRobot,
)

TOL = 1e-10


@pytest.mark.parametrize(
    "basis",
    [
        PolynomialBasis(6, 2),
        PolynomialBasis(4, 3, 1),  # the Jacobian's default products
        RBFBasis(6, centers="sample", n_centers=20, width=0.7),
        MLPBasis(6, hidden=(7, 5)),
        MLPBasis(6, hidden=(9,), activation="softplus"),
    ],
    ids=["quadratic", "cubic", "rbf", "mlp", "mlp-softplus"],
)
def test_basis_products_equal_the_jacobian(basis):
    """``phi``, ``J_z^T w`` and ``J_z v`` of :meth:`Basis.products` against the products
    of :meth:`features_and_jacobian`'s Jacobian (z at inputs 2 and 0), with the weights
    of two learners stacked: to 1e-14 of the largest entry."""
    gen = torch.Generator().manual_seed(0)
    d, zpos = basis.in_features, [2, 0]
    g = torch.randn(5, d, generator=gen, dtype=torch.float64)
    phi, vjp, jvp = basis.products(g, basis.plan(zpos, torch.float64, "cpu"))
    phi0, J = basis.features_and_jacobian(g)
    Jz = J[..., zpos]
    w = torch.randn(2, 5, phi0.shape[-1], generator=gen, dtype=torch.float64)
    v = torch.randn(2, 5, 2, generator=gen, dtype=torch.float64)
    for got, want in (
        (phi, phi0),
        (vjp(w), torch.einsum("kbl,bln->kbn", w, Jz)),
        (jvp(v), torch.einsum("bln,kbn->kbl", Jz, v)),
    ):
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, rtol=0, atol=1e-14 * float(want.abs().max()))


def _basis(kind: str, d: int):
    return {
        "quadratic": lambda: PolynomialBasis(d, 2),
        "quadratic-z": lambda: PolynomialBasis(d, 2, required=[0, 1]),  # z leads the inputs
        "quadratic-level": lambda: PolynomialBasis(d, 2, level=True),
        "cubic": lambda: PolynomialBasis(d, 3, 1),
        "rbf": lambda: RBFBasis(d, centers="sample", n_centers=12, low=-0.5, high=0.5, width=0.6),
        "mlp": lambda: MLPBasis(d, hidden=(8, 6), scale=0.5),
    }[kind]()


def _run(
    batch=2,
    plant="wmr",
    critic="quadratic",
    actor=None,
    inputs=("z", "z_delayed"),
    disturbance=False,
    method="rk4",
    delay=0.15,
    **kw,
):
    """A (simulator, controller) pair: the robot (delay 0.15 s, 150 steps, so that a few
    hundred steps pass the delay and the 50-step window several times), the linear plant
    (two states, one input; ``linear``: undelayed, ``linear-delayed``: 0.2 s and a delayed
    term) or the Vamvoudakis-Lewis plant; the critic's basis kind and the actor's
    (``None``: the critic's own basis object)."""
    if plant == "wmr":
        dist = SinusoidDisturbance((0.3, 0.2), (1.0, 2.0)) if disturbance else None
        sys_ = WheeledMobileRobot(delay=delay, disturbance=dist)
        nom = WheeledMobileRobot(delay=delay)
        ref = SinusoidReference()
        x0 = torch.rand(batch, 2, generator=torch.Generator().manual_seed(1)) * 0.4
        args = dict(eps=10.0, l1=[100.0, 5.0])
    else:
        if plant == "vl":
            sys_, nom = VamvoudakisLewis2010(), VamvoudakisLewis2010()
        else:
            delayed = plant == "linear-delayed"
            mats = dict(A=[[0.0, 1.0], [-1.0, -0.4]], B=[[0.0], [1.0]])
            if delayed:
                mats.update(delay=0.2, A_delay=[[0.0, 0.0], [0.3, 0.0]])
            sys_, nom = LinearSystem(**mats), LinearSystem(**mats)
        ref = ConstantReference([0.0, 0.0])
        x0 = torch.rand(batch, 2, generator=torch.Generator().manual_seed(1)) * 0.8 - 0.4
        args = dict(eps=5.0, l1=0.5)
    d = 2 * len(inputs)
    cb = _basis(critic, d)
    ab = cb if actor is None else _basis(actor, d)
    c = Critic(cb, 2, inputs=inputs, batch_size=batch, seed=0, init_low=-0.2, init_high=0.5)
    a = Actor(ab, 2, inputs=inputs, batch_size=batch, seed=7, init_low=-0.2, init_high=0.5)
    args.update(dt=1e-3, b=1.0, alpha_c=5.0, alpha_a=3.0, window=0.05, eta=0.2)
    args.update(kw)
    ctrl = FTADPController(nom, ref, c, a, **args)
    return Simulator(sys_, 1e-3, method=method, history=x0, controller=ctrl)


def _probing():
    return ProbingNoise(amplitude=1.5, frequencies=[3.0, 7.0, 11.0], decay=2.0, seed=3)


CASES = {
    "rbf": dict(critic="rbf"),
    "mlp": dict(critic="mlp"),
    "cubic": dict(critic="cubic"),
    "z-factor-whole-gamma": dict(
        critic="quadratic-z", inputs=("z", "xd", "z_delayed", "xd_delayed")
    ),
    "separate-actor": dict(critic="quadratic", actor="rbf"),
    "mlp-critic-quadratic-actor": dict(critic="mlp", actor="quadratic"),
    "whole-gamma-rbf": dict(critic="rbf", inputs=("z", "xd", "z_delayed", "xd_delayed")),
    "disturbance": dict(disturbance=True),
    "probing": dict(probing="noise"),
    "probing-no-correction": dict(probing="noise", probing_correction=False),
    "sampled": dict(mode="sampled"),
    "euler": dict(method="euler"),
    "q-delay-leak": dict(Q_delay=[[2.0, 0.0], [0.0, 1.0]], actor_leak_target="critic"),
    "linear": dict(plant="linear", inputs=("z",)),
    "linear-delayed-mlp": dict(plant="linear-delayed", critic="mlp", delay_estimate=0.1),
    "vl-rbf": dict(plant="vl", critic="rbf", inputs=("z",)),  # Xi from the state each step
    "off-grid-delay": dict(delay=0.1504, delay_estimate=0.1207),  # fixed Hermite fractions
    "off-grid-delay-mlp": dict(critic="mlp", delay=0.0017, delay_estimate=0.0004),
    "frozen-critic": dict(critic="rbf", learn_critic=False),
    "frozen-actor": dict(critic="mlp", learn_actor=False),
    "ft-value": dict(ft_value=True, b=0.75),
    "ft-value-linear-b1": dict(plant="linear", inputs=("z",), ft_value=True),
    "ft-value-rbf-sampled": dict(critic="rbf", ft_value=True, b=0.8, mode="sampled"),
    # the replay stack (eagerly): 50 recordings into 6 slots, the largest kept, solved by
    # least squares, the actor waiting for the stack to span the critic's features
    "replay-least-squares-largest": dict(
        plant="linear",
        inputs=("z",),
        probing="noise",
        replay_size=6,
        replay_every=7,
        replay_keep="largest",
        replay_solver="least_squares",
        replay_actor_waits=True,
        replay_rcond=1e-8,
    ),  # fmt: skip
    # the gradient form on a state-dependent input matrix (its equations' inputs from Xi
    # at the points), the recent ring wrapping
    "replay-gradient-vl": dict(
        plant="vl", critic="rbf", inputs=("z",), probing="noise", replay_size=4, replay_every=9
    ),
    # the sampled mode: a recording at each of the 8 updates into 3 slots, on the robot
    "replay-sampled": dict(mode="sampled", probing="noise", replay_size=3, replay_every=1),
}


def _case(name: str):
    kw = dict(CASES[name])
    if kw.get("probing") == "noise":
        kw["probing"] = _probing()
    return kw


@pytest.mark.parametrize("case", sorted(CASES))
def test_fused_step_equals_the_generic_step(case):
    """400 steps (past the delays, 150 and 200 steps, and the critic's 50-step window:
    8 critic updates in the sampled mode) of the eager fused loop, in calls of 100 and two
    of 50, equal the generic loop's: state, weights, every ring and ``controller.last``,
    to 1e-10."""
    a, b = _run(**_case(case)), _run(**_case(case))
    assert FusedLoop.supports(a) == ""
    loop = FusedLoop(a)
    assert loop.layout == "batch"
    acc = torch.zeros(2, 2, dtype=torch.float64)
    with torch.no_grad():
        for _ in range(400):
            b.step()
    for k in [100] * 3 + [50, 50]:
        loop.advance(k, acc, torch.zeros(2, dtype=torch.float64))
    if b.controller.q_buf is not None:
        torch.testing.assert_close(a.controller.q_buf.values, b.controller.q_buf.values)
    assert_same_run(a, b, TOL)
    ctrl = b.controller
    if ctrl.replay_size:  # the stack was filled past its slots, and excites some directions
        assert ctrl.rp_count > ctrl.replay_size and bool((ctrl.rp_rank > 0).all())
    assert bool(torch.isfinite(acc).all()) and bool((acc[1] > 0).all())


def test_a_restart_keeps_the_replay_stack_and_starts_its_ring_again():
    """An episode's restart (:meth:`FusedLoop.restart`) zeroes the replay stack's inputs'
    ring with the others and keeps the stack, as the weights are kept; the next episode
    records from its first window on, as a new run's stack records."""
    sim = _run(**_case("replay-sampled"))
    loop, ctrl = FusedLoop(sim), sim.controller
    loop.advance(200)
    stack = [t.clone() for t in (ctrl.rp_gamma, ctrl.rp_phi, ctrl.rp_target)]
    count = ctrl.rp_count
    assert count == 3 and float(ctrl.u_buf.values.abs().sum()) > 0
    loop.restart(sim.buffer.history.clone())
    assert ctrl.u_buf.count == 0 and float(ctrl.u_buf.values.abs().sum()) == 0
    assert ctrl.rp_count == count
    for a, b in zip(stack, (ctrl.rp_gamma, ctrl.rp_phi, ctrl.rp_target)):
        assert torch.equal(a, b)
    loop.advance(51)  # step 50 (the 51st) closes the first window: a recording
    assert ctrl.rp_count == count + 1


def test_the_fused_cost_is_the_applied_inputs():
    """With probing the realised cost (8) accumulates the utility of the applied (probed)
    input, as the trainer's eager loop does (``r_applied``), not of ``u_hat``."""
    from ftadp_torch.metrics import add_step_cost

    a, b = _run(probing=_probing()), _run(probing=_probing())
    acc = torch.zeros(2, 2, dtype=torch.float64)
    FusedLoop(a).advance(300, acc, torch.zeros(2, dtype=torch.float64))
    want = torch.zeros(2, dtype=torch.float64)
    c = b.controller
    with torch.no_grad():
        for _ in range(300):
            t = b.t
            b.step()
            add_step_cost(want, c.last["r_applied"], t, c.chi, b.dt)
    torch.testing.assert_close(acc[1], want, rtol=1e-12, atol=0)
    assert not torch.equal(a.controller.last["r_applied"], a.controller.last["r"])


def test_what_the_step_refuses_it_names():
    """A delay shorter than a step, a host-side reference, the extrapolation, a subclass:
    each refused with its reason, and ``FusedLoop`` raises it."""
    from ftadp_torch.systems import FunctionReference

    cases = [
        (_run(delay=0.0004), None, "shorter than one step"),
        (
            _run(),
            lambda s: setattr(s.controller, "reference", FunctionReference(lambda t: [0] * 2, 2)),
            "reference",
        ),  # fmt: skip
        (_run(extrapolation_points=4), None, "ex_points=4"),
    ]
    for sim, change, reason in cases:
        if change is not None:
            change(sim)
        assert reason in FusedLoop.supports(sim)
        with pytest.raises(ValueError, match=reason):
            FusedLoop(sim)

    class Mine(FTADPController):
        pass

    sim = _run()
    sim.controller.__class__ = Mine
    assert "subclass" in FusedLoop.supports(sim)


def test_the_rows_step_names_what_only_the_batch_step_takes():
    """Runs the batch step takes but the robots-innermost one does not: the reason, and
    ``layout='rows'`` refused with it."""
    for kw, reason in (
        (dict(critic="cubic"), "another degree than 2"),
        (dict(critic="rbf", actor="cubic"), "another degree than 2"),
        (dict(critic="quadratic-level"), "with a level"),
        (dict(plant="vl", critic="quadratic", inputs=("z",)), "G_const"),
    ):
        sim = _run(**kw)
        assert FusedLoop.supports(sim) == ""
        assert reason in FusedLoop.rows_supports(sim), (kw, FusedLoop.rows_supports(sim))
        with pytest.raises(ValueError, match=reason):
            FusedLoop(sim, compile=True, layout="rows")
    assert FusedLoop.rows_supports(_run()) == ""


# Each case takes several of the options the rows step implements beyond the default
# (the default itself: tests/test_fused.py), so that every option runs compiled at least
# once with fewer graphs to build (each case is a graph of its own, 25-40 s to compile
# cold on a 2-core CPU): the plants, the integrator, delays off the grid, the
# disturbance, the sampled mode, the whole Gamma on the quadratic basis (the products
# with the critic's columns folded into the plan) and on RBF, an actor on the critic's
# basis (quadratic, RBF, MLP) and on one of its own (four pairings), probing noise with
# and without its correction and in two shards, and the finite-time value with b < 1
# and b = 1.  Fewer combinations than one case per option: Euler runs on the linear
# plant only, the finite-time value on the robot with an RBF critic only.
ROWS_CASES = {
    "linear-euler-separate-actor": dict(
        plant="linear", inputs=("z",), method="euler", critic="quadratic", actor="rbf"
    ),
    "linear-delayed-mlp-ft-value-b1": dict(
        plant="linear-delayed", critic="mlp", delay_estimate=0.1, ft_value=True
    ),
    "disturbance-off-grid-delay-sampled": dict(
        disturbance=True, delay=0.1504, delay_estimate=0.1207, mode="sampled"
    ),
    "whole-gamma": dict(inputs=("z", "xd", "z_delayed", "xd_delayed")),
    "whole-gamma-rbf": dict(critic="rbf", inputs=("z", "xd", "z_delayed", "xd_delayed")),
    "mlp-critic-quadratic-actor": dict(critic="mlp", actor="quadratic"),
    "probing-two-shards": dict(batch=4, probing="noise", shards=2),
    "probing-rbf-mlp-sampled": dict(critic="rbf", actor="mlp", probing="noise", mode="sampled"),
    "ft-value-probing-no-correction": dict(
        critic="rbf",
        actor="quadratic",
        ft_value=True,
        b=0.75,
        probing="noise",
        probing_correction=False,
    ),
}


@pytest.mark.compiler
@pytest.mark.filterwarnings("error:the compiled loop of steps failed")  # not the fallback
@pytest.mark.parametrize("case", sorted(ROWS_CASES))
def test_compiled_rows_layout_equals_the_generic_step(case):
    """The robots-innermost form of the same step (the CPU's compiled loop of steps) on
    the bases, plants, delays, disturbance, probing noise (with its correction, and in
    two shards: each its robots' phases and correction window), integrator and mode it
    takes beyond the default: 600 steps in two calls (277 and 323) equal the generic
    loop's to 1e-10."""
    kw = dict(ROWS_CASES[case])
    shards = kw.pop("shards", None)
    if kw.get("probing") == "noise":
        kw["probing"] = _probing()
    a, b = _run(**kw), _run(**kw)
    loop = FusedLoop(a, compile=True, layout="rows", shards=shards)
    assert loop.layout == "rows" and loop.compile and loop.shards == (shards or 1)
    with torch.no_grad():
        for _ in range(600):
            b.step()
    B = a.x.shape[0]
    e, m = torch.zeros(2, B, dtype=torch.float64), torch.zeros(B, dtype=torch.float64)
    loop.advance(277, e, m)
    loop.advance(323, e, m)
    assert_same_run(a, b, TOL)


def test_vl_plant_value_after_learning_is_finite():
    """The Vamvoudakis-Lewis plant's state-dependent input matrix enters Xi at each step
    (``G_const`` None): 3 s of learning stay finite and the loop keeps the simulator's
    clock."""
    sim = _run(plant="vl", critic="quadratic", inputs=("z",))
    assert sim.controller.G_const is None
    FusedLoop(sim).advance(3000)
    assert sim.n == 3000 and math.isclose(sim.t, 3.0)
    assert bool(torch.isfinite(sim.x).all() and torch.isfinite(sim.controller.critic.weight).all())


@pytest.mark.compiler
@pytest.mark.parametrize(
    "case",
    [
        dict(critic="rbf", actor="mlp", disturbance=True, probing="noise", delay=0.1504,
             delay_estimate=0.1207, mode="sampled"),
        dict(plant="linear-delayed", critic="mlp", delay_estimate=0.1),
        dict(plant="linear", inputs=("z",), probing="noise", replay_size=6, replay_every=7,
             replay_keep="largest", replay_actor_waits=True, replay_rcond=1e-8),
    ],
    ids=["robot-rbf-mlp-disturbed-probed-offgrid-sampled", "linear-mlp", "linear-replay"],
)  # fmt: skip
def test_compiled_batch_layout_equals_the_generic_step(case):
    """The same step compiled in the batch layout (graphs of 3 steps, so each call of 100
    ends with one step run eagerly; the GPU's form) on three runs: a critic and an actor
    on two bases, a disturbance, probing noise, delays off the grid and the sampled mode
    on the robot; the delayed linear plant with an MLP basis; a replay stack (its
    tensors the graphs' inputs, its 79 recordings eager steps between them, 7 steps
    apart: two graphs of 3 steps between two; the largest windows kept, the actor
    waiting for the stack to span: one robot's from step 85, the other's all along).
    600 steps equal the generic loop's to 1e-10.  (The replay's gradient form: its
    least-squares form, eagerly in
    ``test_fused_step_equals_the_generic_step``, inverts a Gram matrix whose smallest
    eigenvalue is 4e-8 of its largest in these short windows, which would carry the
    graphs' other rounding into the weights amplified up to 1/rcond = 1e8.)"""
    kw = dict(case)
    if kw.get("probing") == "noise":
        kw["probing"] = _probing()
    a, b = _run(**kw), _run(**kw)
    loop = FusedLoop(a, compile=True, chunk=3, layout="batch")
    assert loop.layout == "batch" and loop.compile
    with torch.no_grad():
        for _ in range(600):
            b.step()
    for _ in range(6):
        loop.advance(
            100, torch.zeros(2, 2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)
        )
    assert loop.compile  # (not fallen back to the eager step)
    assert_same_run(a, b, TOL)


@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "compiled"])
def test_rows_forms_equal_the_batch_forms(compiled):
    """The robots-innermost forms the rows step calls (``robots=-1``) against the batch
    forms on the transposed inputs: the quadratic basis's products with the critic's
    columns folded into its plan (a wider Gamma read directly, against the selected
    columns with the plain plan), the quadratic form of (8) and the actor's gradient
    (67); eagerly and compiled (where ``small_matmul`` and the row sums unroll).  They
    re-associate the same sums of a few terms: to 1e-14 of the largest entry."""
    from ftadp_torch.cost import quadratic
    from ftadp_torch.optim import actor_gradient

    gen = torch.Generator().manual_seed(1)
    f64 = dict(generator=gen, dtype=torch.float64)
    B, D, m = 5, 8, 2
    cols, zpos = [0, 1, 4, 5], [0, 1]  # [z, z_delayed] of an 8-column Gamma
    basis = PolynomialBasis(len(cols), 2)
    G = torch.randn(B, D, **f64)
    l = basis.n_features
    w, v = torch.randn(B, l, **f64), torch.randn(B, 2, **f64)
    Q, R = torch.randn(2, 2, **f64), torch.tensor([[1.5, 0.2], [0.3, 0.7]], dtype=torch.float64)
    Xi, sech2, z_u = torch.randn(m, 2, **f64), torch.rand(B, m, **f64), torch.randn(B, m, **f64)

    plan = basis.plan(zpos, torch.float64, "cpu", cols)  # made once, outside the graph

    def rows(G_rows, w_rows, v_rows, z_rows, sech2_rows, z_u_rows):
        phi, vjp, jvp = basis.products(G_rows, plan, robots=-1)
        grad = actor_gradient(jvp, Xi, sech2_rows, R, z_u_rows, 2.5, robots=-1)
        return phi, vjp(w_rows), jvp(v_rows), quadratic(z_rows, Q, robots=-1), grad

    fn = torch.compile(rows, fullgraph=True, dynamic=False) if compiled else rows
    got = fn(G.T, w.T, v.T, v.T, sech2.T, z_u.T)
    phi, vjp, jvp = basis.products(G[:, cols], basis.plan(zpos, torch.float64, "cpu"))
    want = (
        phi.T,
        vjp(w).T,
        jvp(v).T,
        quadratic(v, Q),
        actor_gradient(jvp, Xi.unsqueeze(0), sech2, R, z_u, 2.5).T,
    )
    for a, b in zip(got, want, strict=True):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=0, atol=1e-14 * float(b.abs().max()))
    with pytest.raises(ValueError, match="quadratic basis"):
        PolynomialBasis(4, 3, 1).plan(zpos, torch.float64, "cpu", cols)


@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "compiled"])
@pytest.mark.parametrize("kind", ["rbf", "mlp"])
def test_rbf_and_mlp_rows_forms_equal_the_batch_forms(kind, compiled):
    """The RBF and MLP bases' robots-innermost products (``robots=-1``, ``g [d, B]``)
    against their batch forms on the transposed inputs, eagerly and compiled: the same
    sums in another association (a matmul's blocking): to 1e-14 of the largest entry."""
    gen = torch.Generator().manual_seed(2)
    f64 = dict(generator=gen, dtype=torch.float64)
    B, d, zpos = 7, 6, [2, 0]
    basis = _basis(kind, d)
    g = torch.randn(B, d, **f64)
    w, v = torch.randn(B, basis.n_features, **f64), torch.randn(B, 2, **f64)
    plan = basis.plan(zpos, torch.float64, "cpu")

    def rows(g_rows, w_rows, v_rows):
        phi, vjp, jvp = basis.products(g_rows, plan, robots=-1)
        return phi, vjp(w_rows), jvp(v_rows)

    fn = torch.compile(rows, fullgraph=True, dynamic=False) if compiled else rows
    got = fn(g.T, w.T, v.T)
    phi, vjp, jvp = basis.products(g, plan)
    for a, b in zip(got, (phi.T, vjp(w).T, jvp(v).T), strict=True):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=0, atol=1e-14 * float(b.abs().max()))


@pytest.mark.compiler
@pytest.mark.filterwarnings("error:the compiled loop of steps failed")
def test_rows_run_with_probing_resumes_from_its_state():
    """A robots-innermost run in two shards with probing noise and its correction, saved
    after 300 steps as a checkpoint holds it (the simulator's and controller's states,
    the controller's rings, the correction's window among them, re-laid robots-innermost
    in the run) and loaded into a new pair stepped by a new rows loop, as
    ``restore_checkpoint`` does: its next 300 steps equal the first run's, bit for bit
    (the same graph on the same numbers)."""
    kw = dict(batch=4, probing=_probing())
    a = _run(**kw)
    la = FusedLoop(a, compile=True, layout="rows", shards=2)
    la.advance(300)
    saved = copy.deepcopy(
        (a.state_dict(), a.controller.state_dict(), a.controller.buffers_state(), a.controller.last)
    )
    la.advance(300)
    b = _run(**kw)
    b.controller.load_state_dict(saved[1])
    b.controller.load_buffers_state(saved[2])
    b.controller.last = saved[3]
    b.load_state_dict(saved[0])
    lb = FusedLoop(b, compile=True, layout="rows", shards=2)
    lb.advance(300)
    assert b.n == a.n == 600
    assert torch.equal(a.x, b.x)
    for p, q in ((a.controller.critic.weight, b.controller.critic.weight),
                 (a.controller.actor.weight, b.controller.actor.weight),
                 (a.controller.q_buf.values, b.controller.q_buf.values)):  # fmt: skip
        assert torch.equal(p, q)
