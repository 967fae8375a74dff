"""The fused (and compiled) closed loop equals the generic one."""

import re

import pytest
import torch
from helpers import assert_same_run, noise, wmr_controller

import ftadp_torch.fused as fused_mod
import ftadp_torch.graphs as graphs_mod
from ftadp_torch.bench import torch_loop
from ftadp_torch.fused import FusedLoop, own_code, robots_innermost
from ftadp_torch.metrics import add_step_cost
from ftadp_torch.samples import Recorder
from ftadp_torch.sim import Simulator

#: the compiled loop of steps and its shards (before ``fused.LOOP_SINCE`` the rows layout
#: runs one graph per step: ``test_rows_step_graph_where_the_loop_does_not_compile``)
needs_loop = pytest.mark.skipif(
    fused_mod.while_loop is None,
    reason="the compiled loop of steps needs torch " + ".".join(map(str, fused_mod.LOOP_SINCE)),
)


def _pair(batch=3, delay=0.5, **kw):
    """Two identical (simulator, controller) runs from distinct random initial states."""
    x0 = torch.rand(batch, 2, generator=torch.Generator().manual_seed(1)) * 0.4
    sims = []
    for _ in range(2):
        plant, ctrl = wmr_controller(batch=batch, delay=delay, **kw)
        sims.append(Simulator(plant, 1e-3, history=x0.clone(), controller=ctrl))
    return sims


def _generic_steps(
    sim: Simulator, steps: int, rec: Recorder | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``steps`` generic steps; the accumulators ``[2, B]`` (the control energy
    ``int |u|^2 dt`` and the realised discounted cost of (8), as the trainer's eager loop
    adds them) and ``max |u|`` [B].  ``rec`` records them as the trainer's eager loop does."""
    acc = torch.zeros(2, sim.x.shape[0], dtype=torch.float64)
    max_u = torch.zeros_like(acc[0])
    c = sim.controller
    with torch.no_grad():
        for _ in range(steps):
            t_n = sim.t
            u = sim.step()
            acc[0] += (u * u).sum(-1) * sim.dt
            add_step_cost(acc[1], c.last["r_applied"], t_n, c.chi, sim.dt)
            max_u = torch.maximum(max_u, u.abs().amax(-1))
            if rec is not None and sim.n % rec.every == 0:
                w = (c.critic.weight, c.actor.weight)
                rec.record(sim.t, sim.x, c.reference(sim.t), u, *w, c.n)
    return acc, max_u


def _recorder(sim: Simulator, every: int, K: int, R: int) -> Recorder:
    """A recorder of ``sim`` (``K`` slots every ``every`` steps, ``R`` robots in detail)
    with its initial slot written, as the trainer makes it."""
    c = sim.controller
    rec = Recorder(every, K, sim.x.shape[0], R, sim.x.shape[1], c.n, c.m, c.critic.weight.shape[1],
                   c.actor.weight.shape[1], sim.x.dtype, sim.x.device)  # fmt: skip
    rec.record(sim.t, sim.x, c.reference(sim.t), sim.u, c.critic.weight, c.actor.weight, c.n)
    return rec


def _assert_same_records(a: Recorder, b: Recorder, tol: float) -> None:
    """The same slots and, in every series, the same numbers (the times exactly); the
    scratch rows aside."""
    assert a.k == b.k and a.K == b.K
    assert torch.equal(a.data["t"][: a.k], b.data["t"][: b.k])
    for key in a.data:
        x, y = a.data[key][: a.K], b.data[key][: b.K]
        torch.testing.assert_close(x, y, rtol=tol, atol=tol, equal_nan=True)


CASES = {
    "default": {},
    "estimate_differs": {"delay_estimate": 0.3},
    "no_estimate": {"delay_estimate": 0.0},
    "leak_to_critic": {"eta": 0.5, "actor_leak_target": "critic"},
    "delayed_cost": {"Q_delay": 0.5},
    "one_step_delay": {"delay_estimate": 1e-3},
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_fused_equals_the_generic_loop(case):
    """With b = 1 the loop is Lipschitz, and the fused step does the same operations, a
    few summed in another order (acceleration terms up to ~50 m/s^2: ~50 * 2.2e-16 = 1e-14
    per step): equal to 1e-12 past the IRL window (50 steps) and the delay (500 steps),
    chunked at uneven lengths."""
    a, b = _pair(b=1.0, **CASES[case])
    fused = FusedLoop(b)
    with torch.no_grad():
        for _ in range(620):
            a.step()
    for k in (1, 7, 100, 512):
        fused.advance(k)
    assert_same_run(a, b, 1e-12)


def test_samples_in_pieces_and_recorder_errors():
    """Where the loop does not write the samples itself (here the eager batch layout), a
    call runs its steps in pieces that end on them: in any split of the steps, the same
    records as the generic loop's trainer writes, to the fused step's tolerance (above;
    the times exactly).  A recorder that does not fit the run is refused before a step."""
    a, b = _pair(b=1.0)
    rec_a, rec_b = _recorder(a, 10, 11, 2), _recorder(b, 10, 11, 2)
    fused = FusedLoop(b)
    _generic_steps(a, 100, rec_a)
    for k in (7, 25, 3, 65):
        fused.advance(k, rec=rec_b)
    assert rec_b.k == 11
    assert_same_run(a, b, 1e-12)
    _assert_same_records(rec_a, rec_b, 1e-12)
    with pytest.raises(ValueError, match="past the recorder's last slot"):
        fused.advance(10, rec=rec_b)
    with pytest.raises(ValueError, match="should have 11"):
        fused.advance(1, rec=_recorder(a, 10, 20, 2))  # a fresh recorder: 1 sample
    other = _recorder(_pair(batch=2)[0], 10, 20, 2)
    other.k = 11
    with pytest.raises(ValueError, match="holds 2 robots"):
        fused.advance(1, rec=other)
    assert b.n == 100 and rec_b.k == 11


def test_fused_equals_the_generic_loop_with_the_finite_time_term():
    """With b < 1, sig(z)^(2b-1) has an infinite slope at z = 0: once the error reaches
    the band where the sampled loop chatters (|z| ~ 1e-3, after ~0.15 s here), rounding
    decides signs and two correct runs part within that band.  Before it the loop is
    Lipschitz and the two agree as with b = 1."""
    a, b = _pair(delay_estimate=0.3)
    fused = FusedLoop(b)
    with torch.no_grad():
        for _ in range(100):
            a.step()
    fused.advance(100)
    assert float(a.controller.last["z"].abs().min()) > 1e-2  # not yet in the band
    assert_same_run(a, b, 1e-12)


def test_fused_on_the_whole_gamma_and_a_frozen_robot():
    a, b = torch_loop(4, "cpu", torch.float64), torch_loop(4, "cpu", torch.float64)
    mask = torch.tensor([True, False, True, True])
    for s in (a, b):
        s.controller.diverged_mask = mask
        s.controller.b = 1.0  # Lipschitz (see the test above)
    fused = FusedLoop(b)
    with torch.no_grad():
        for _ in range(560):
            a.step()
    fused.advance(560)
    assert_same_run(a, b, 1e-12)
    w0 = torch_loop(4, "cpu", torch.float64).controller.actor.weight[1]
    assert torch.equal(b.controller.actor.weight[1], w0)  # the frozen robot did not learn


@pytest.mark.compiler
def test_compiled_chunks_equal_the_generic_loop():
    """torch.compile may reorder floating-point sums: each step then differs by a few ulp,
    and the (b = 1, Lipschitz) loop amplifies a perturbation by at most exp(L t), with
    L ~ eps Xi_i l1_i |G_i| over both wheels: 0.4 * 100 * 1 = 40 1/s (speed) and
    1.98 * 5 * 5 = 50 1/s (yaw): over 0.2 s e^10 ~ 2e4 times
    ulp-level errors (~1e-14 on accelerations up to 50), i.e. < 1e-10."""
    a, b = _pair(batch=2, b=1.0, delay=0.05)  # the delay of 50 steps is reached
    fused = FusedLoop(b, compile=True, chunk=1, layout="batch")
    with torch.no_grad():
        for _ in range(200):
            a.step()
    fused.advance(200)
    assert_same_run(a, b, 1e-10)


def test_robots_innermost_keeps_shape_and_values():
    t = torch.randn(5, 3, 4, dtype=torch.float64)
    r = robots_innermost(t, 1)
    assert r.shape == t.shape and torch.equal(r, t)
    assert r.permute(0, 2, 1).is_contiguous() and not r.is_contiguous()
    assert robots_innermost(r, 1) is r  # already so: no copy
    w = robots_innermost(torch.randn(3, 36), 0)
    assert w.T.is_contiguous()


ROWS_CASES = {
    "default": ({}, False),
    "z-factor": ({"basis_required": [0, 1]}, False),  # only the monomials with a factor of z
    "one robot": ({"batch": 1}, True),  # (the rows loop is a CPU's default from one robot)
    # a delay of 50 steps (the look-ups leave the constant history inside the run), no
    # delayed psi (Kc = 0), a delayed cost, leakage to the critic, the accumulators
    "branches": (
        {
            "delay": 0.05,
            "delay_estimate": 0.0,
            "Q_delay": 0.5,
            "eta": 0.5,
            "actor_leak_target": "critic",
        },
        True,
    ),
}


@pytest.mark.compiler
@pytest.mark.filterwarnings("error:the compiled loop of steps failed")  # not the fallback
@pytest.mark.parametrize("case", sorted(ROWS_CASES))
def test_rows_layout_equals_the_generic_loop(case):
    """The compiled robots-innermost loop (77 and 123 steps, one call each) equals the
    generic loop to the tolerance derived in test_compiled_chunks_equal_the_generic_loop
    (b = 1, 0.2 s); the run's tensors keep their [B, ...] shapes and values, and the
    generic step goes on from them.  The second call reuses the first's graph (a
    recompilation, from what the first call changed, would cost seconds per run)."""
    kw, accumulate = ROWS_CASES[case]
    kw = dict(kw)
    B = kw.pop("batch", 3)
    a, b = _pair(batch=B, b=1.0, **kw)
    fused = FusedLoop(b, compile=True, layout="rows")
    assert fused.layout == "rows"
    assert b.controller.critic.weight.T.is_contiguous()
    assert b.buffer.values.permute(0, 2, 1).is_contiguous()
    energy = torch.zeros(2, B, dtype=torch.float64) if accumulate else None  # energy, cost
    max_u = torch.zeros(B, dtype=torch.float64) if accumulate else None
    e_ref, m_ref = _generic_steps(a, 200)
    fused.advance(77, energy, max_u)
    with torch._dynamo.config.patch(error_on_recompile=True):
        fused.advance(123, energy, max_u)
    assert_same_run(a, b, 1e-10)
    if accumulate:
        torch.testing.assert_close(energy, e_ref, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(max_u, m_ref, rtol=1e-9, atol=1e-12)
    with torch.no_grad():  # the generic step on the re-laid tensors
        for _ in range(5):
            a.step()
            b.step()
    assert_same_run(a, b, 1e-10)


@pytest.mark.compiler
def test_rows_layout_freezes_a_diverged_robot_exactly():
    """A robot the divergence guard froze keeps its weights bit for bit in the rows step,
    even with a state that is not finite; the others equal the generic loop."""
    a, b = _pair(batch=3, b=1.0)
    mask = torch.tensor([True, False, True])
    for s in (a, b):
        s.controller.diverged_mask = mask
        s.x[1] = float("nan")
    w0 = [b.controller.critic.weight[1].clone(), b.controller.actor.weight[1].clone()]
    fused = FusedLoop(b, compile=True, layout="rows")
    with torch.no_grad():
        for _ in range(120):
            a.step()
    fused.advance(120)
    assert torch.equal(b.controller.critic.weight[1], w0[0])
    assert torch.equal(b.controller.actor.weight[1], w0[1])
    live = [0, 2]
    for x, y in (
        (a.x, b.x),
        (a.controller.critic.weight, b.controller.critic.weight),
        (a.controller.actor.weight, b.controller.actor.weight),
    ):
        torch.testing.assert_close(x[live], y[live], rtol=1e-10, atol=1e-10)


@pytest.mark.compiler
@needs_loop
def test_rows_loop_follows_replaced_tensors_and_masks():
    """The rows layout reuses its views of the run's tensors and its mask between calls:
    a weight's ``.data`` replaced, a new learning mask and one changed in place between
    two calls all reach the next call (the generic loop given the same changes agrees)."""
    a, b = _pair(batch=3, b=1.0)
    fused = FusedLoop(b, compile=True, layout="rows")
    assert fused._rows_loop  # k steps in one compiled call

    def run(steps):
        with torch.no_grad():
            for _ in range(steps):
                a.step()
        fused.advance(steps)

    run(40)
    w = torch.rand(3, b.controller.critic.weight.shape[1], dtype=torch.float64) * 0.1
    for s in (a, b):
        s.controller.critic.weight.data = w.clone()  # a new, batch-major tensor
        s.controller.diverged_mask = torch.tensor([True, False, True])
    run(40)
    frozen = [b.controller.critic.weight[1].clone(), b.controller.actor.weight[1].clone()]
    run(20)
    assert torch.equal(b.controller.critic.weight[1], frozen[0])
    assert torch.equal(b.controller.actor.weight[1], frozen[1])
    for s in (a, b):
        s.controller.diverged_mask[1] = True  # changed in place: robot 1 learns again
    run(40)
    assert not torch.equal(b.controller.actor.weight[1], frozen[1])
    assert_same_run(a, b, 1e-10)


@pytest.mark.compiler
def test_rows_loop_leaves_what_a_caller_holds():
    """The loop steps its state and writes its outputs in place, on tensors of its own
    made at each call: the state a caller held before a call, and the state, input and
    ``ctrl.last`` it held after one, are the same numbers after the next call."""
    _, b = _pair(batch=3, b=1.0)
    fused = FusedLoop(b, compile=True, layout="rows")
    x0 = b.x
    x0_then = x0.clone()
    fused.advance(30)
    held = {"x": b.x, "u": b.u, **b.controller.last}
    then = {k: v.clone() for k, v in held.items()}
    assert not torch.equal(b.x, x0_then)  # (the state moved)
    fused.advance(30)
    assert torch.equal(x0, x0_then)
    for k, v in held.items():
        assert torch.equal(v, then[k]), k
    assert not torch.equal(b.x, then["x"]) and not torch.equal(b.u, then["u"])


@pytest.mark.compiler
def test_rows_step_graph_where_the_loop_does_not_compile(monkeypatch):
    """Where torch.while_loop does not compile (an older torch), the rows layout warns
    and compiles one step per call instead, with the same results; the recorder's
    samples are written after the steps that end on them (in the call that found the
    loop failing, and in pieces after)."""

    def no_loop(*args, **kw):
        raise NotImplementedError("no loops here")

    monkeypatch.setattr(graphs_mod, "while_loop", no_loop)
    a, b = _pair(batch=3, b=1.0, learn_critic=False)  # (and a critic that does not learn)
    rec_a, rec_b = _recorder(a, 7, 8, 3), _recorder(b, 7, 8, 3)
    fused = FusedLoop(b, compile=True, layout="rows")
    with pytest.warns(UserWarning, match="loop of steps failed"):
        fused.advance(30, rec=rec_b)
    assert not fused._rows_loop and fused.compile and fused.layout == "rows"
    assert not fused._samples_in_loop(rec_b) and rec_b.k == 5
    fused.advance(20, rec=rec_b)
    _generic_steps(a, 50, rec_a)
    assert_same_run(a, b, 1e-10)
    _assert_same_records(rec_a, rec_b, 1e-10)
    assert "z_B" not in b.controller.last


@pytest.fixture
def two_threads():
    """torch on 2 threads for the test (the shards' workers are read from it)."""
    t = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(t)


@pytest.mark.compiler
@needs_loop
def test_sharded_rows_loop_equals_the_generic_loop(two_threads):
    """The rows loop split into 3 shards of 2 robots on 2 workers (each shard's loop on
    one thread, worker 0 running shards 0 and 2 one after the other, worker 1 shard 1 at
    the same time) does each robot's operations of the unsplit step, so it equals the
    generic loop to the rows test's tolerance: states, buffers, weights, the
    accumulators and ``ctrl.last``; a frozen robot of the third shard keeps its weights
    bit for bit; the constant history is each shard's own (a delay of 50 steps).  The
    second call runs the shards in the pool (the first, which compiles, in turn).  The
    loop writes the recorder's samples (every 10 steps, 2 robots in detail: in shard 0)
    as the generic loop's trainer records them, to the same tolerance."""
    kw, _ = ROWS_CASES["branches"]
    a, b = _pair(batch=6, b=1.0, **kw)
    for s in (a, b):
        s.controller.diverged_mask = torch.tensor([True, True, True, True, False, True])
    w0 = [b.controller.critic.weight[4].clone(), b.controller.actor.weight[4].clone()]
    rec_a, rec_b = _recorder(a, 10, 21, 2), _recorder(b, 10, 21, 2)
    fused = FusedLoop(b, compile=True, layout="rows", shards=3)
    assert fused.workers == 2
    energy, max_u = torch.zeros(2, 6, dtype=torch.float64), torch.zeros(6, dtype=torch.float64)
    e_ref, m_ref = _generic_steps(a, 200, rec_a)
    fused.advance(77, energy, max_u, rec_b)
    assert fused._pool is None  # the compiling call: the shards in turn
    assert fused._samples_in_loop(rec_b) and rec_b.k == 8
    assert torch.isnan(rec_b.data["err"][8:-1]).all()  # no slot past the last sample
    with torch._dynamo.config.patch(error_on_recompile=True):
        fused.advance(123, energy, max_u, rec_b)
    assert fused.shards == 3 and fused._rows_loop and fused._pool is not None
    assert_same_run(a, b, 1e-10)
    _assert_same_records(rec_a, rec_b, 1e-10)
    torch.testing.assert_close(energy, e_ref, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(max_u, m_ref, rtol=1e-9, atol=1e-12)
    assert torch.equal(b.controller.critic.weight[4], w0[0])
    assert torch.equal(b.controller.actor.weight[4], w0[1])


@pytest.mark.compiler
@needs_loop
def test_sharded_loop_reads_weights_changed_between_calls():
    """A shard steps on its own copies of the weights and the window of rewards
    (``_views_of_shards``), copied in before each call and back after it: weights and
    rewards written in place between two calls (a reset of one robot, a scaled critic)
    are the ones the next call steps from, as in the generic loop.  On one thread the
    two shards run one after the other in the caller's thread (no pool)."""
    a, b = _pair(batch=6, delay=0.05)
    t = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        fused = FusedLoop(b, compile=True, layout="rows", shards=2)
    finally:
        torch.set_num_threads(t)
    assert fused.workers == 1
    fused.advance(40)
    fused.advance(40)  # (the calls after the compiling one)
    assert fused._pool is None
    _generic_steps(a, 80)
    for s in (a, b):
        c = s.controller
        with torch.no_grad():
            c.critic.weight.mul_(0.5)
            c.actor.weight[4].zero_()  # a robot of the second shard
            c.r_buf.values[:, 1].fill_(0.25)  # a robot of the first
    fused.advance(60)
    _generic_steps(a, 60)
    assert_same_run(a, b, 1e-10)
    assert not torch.equal(
        a.controller.actor.weight[4], torch.zeros_like(a.controller.actor.weight[4])
    )


@pytest.mark.compiler
@needs_loop
def test_a_failing_shard_is_waited_for_and_raised(two_threads):
    """When one shard's call raises, ``advance`` returns only after every shard's call
    has ended (none goes on writing the run's tensors), then raises the error."""
    import threading
    import time

    fused = FusedLoop(torch_loop(16, "cpu", torch.float64), compile=True, shards=2)
    ended = []

    def fake(n, stop, flat, *rest):  # shard 0 returns at once, shard 1 fails late
        if threading.current_thread().name.startswith("ftadp-shard"):
            time.sleep(0.2)
            ended.append("shard 1")
            raise RuntimeError("shard 1 failed")
        ended.append("shard 0")
        return stop

    fused._rows_fns["loop"], fused._pending = fake, None  # as if compiled
    with pytest.raises(RuntimeError, match="shard 1 failed"):
        fused.advance(10)
    assert ended == ["shard 0", "shard 1"]


@pytest.mark.compiler
@needs_loop
def test_shard_choice_and_errors():
    m = FusedLoop.SHARD_MIN_ROBOTS
    sim = torch_loop(2 * m, "cpu", torch.float64)
    f = FusedLoop(sim, compile=True)
    assert f.shards == (2 if torch.get_num_threads() >= 2 else 1)  # 2m robots: 2 at most
    assert f.workers == f.shards
    # the most workers up to the threads that split the batch evenly, >= m robots each
    # (B <= 256: one block per worker) ...
    assert (m, FusedLoop.SHARD_MAX_ROBOTS) == (64, 256)  # (the cases below are for these)
    cases = [((128, 2), 2), ((128, 4), 2), ((1024, 16), 16), ((768, 16), 12)]
    cases += [((129, 2), 1), ((64, 2), 1), ((128, 1), 1), ((256, 1), 1)]
    # ... then the fewest even blocks (a multiple of the workers, >= m robots each) of at
    # most 256 robots each: 4096 robots on 2 threads in 16 blocks of 256, on 1 in 16;
    # 1536 = 6 x 256; 1030 = 10 x 103; 1202 = 2 x 601 (no even split below 601 but 1)
    cases += [((4096, 2), 16), ((4096, 1), 16), ((1536, 2), 6), ((1536, 4), 8)]
    cases += [((1030, 2), 10), ((1202, 2), 2), ((1202, 1), 2), ((257, 1), 1)]
    assert [f._shards_of(None, B, T) for (B, T), _ in cases] == [s for _, s in cases]
    # calls of fewer than BLOCK_MIN_STEPS steps: one block per worker (a block's call
    # costs more than the cache saves over a few steps)
    few = FusedLoop.BLOCK_MIN_STEPS
    assert f._shards_of(None, 4096, 2, few) == 16 and f._shards_of(None, 4096, 2, few - 1) == 2
    assert f._shards_of(None, 4096, 1, 10) == 1 and f._shards_of(8, 4096, 2, 10) == 8
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="call_steps must be an int >= 1"):
            FusedLoop(sim, compile=True, call_steps=bad)
    assert FusedLoop(sim, compile=True, shards=1).shards == 1
    assert FusedLoop(torch_loop(4, "cpu", torch.float64), compile=True).shards == 1  # 4 < m
    with pytest.raises(ValueError, match="must divide the batch"):
        FusedLoop(sim, compile=True, shards=3 if (2 * m) % 3 else 5)
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="int >= 1"):
            FusedLoop(sim, compile=True, shards=bad)
    with pytest.raises(ValueError, match="compiled loop of the rows layout"):
        FusedLoop(sim, shards=2)  # eager: the batch layout


@pytest.mark.compiler
def test_layout_choice_and_errors(monkeypatch):
    sim = torch_loop(16, "cpu", torch.float64)
    assert FusedLoop(sim, compile=True).layout == "rows"  # auto on a CPU: the rows loop
    one = FusedLoop(torch_loop(1, "cpu", torch.float64), compile=True).layout
    assert one == ("batch" if fused_mod.while_loop is None else "rows")  # (from one robot)
    small = FusedLoop(torch_loop(4, "cpu", torch.float64), compile=True, layout="batch")
    assert small.layout == "batch" and small.shards == 1
    monkeypatch.setattr(graphs_mod, "while_loop", None)  # no loop of steps (a GPU's case)
    assert FusedLoop(torch_loop(4, "cpu", torch.float64), compile=True).layout == "batch"
    assert FusedLoop(sim, compile=True).layout == "rows"  # one graph per step from 16
    monkeypatch.undo()
    assert FusedLoop(sim).layout == "batch"  # eager: the batch layout's matrix forms
    with pytest.raises(ValueError, match="compile=True"):
        FusedLoop(sim, layout="rows")
    with pytest.raises(ValueError, match="layout"):
        FusedLoop(sim, compile=True, layout="columns")


def test_supports_names_what_it_cannot_run():
    """Both layouts take probing noise, an off-grid delay and the sampled mode (what the
    batch step takes and the robots-innermost one does not is named by ``rows_supports``:
    ``tests/test_step.py``); a replay stack runs on the batch step alone (its recordings
    between the loop's calls): the robots-innermost step names it, and compiled the
    loop takes the batch layout; the extrapolation is refused by both layouts."""
    for kw in (dict(probing=noise()), dict(delay=0.3305), dict(mode="sampled")):
        (sim, _) = _pair(batch=1, **kw)
        assert FusedLoop.supports(sim) == "" and FusedLoop.rows_supports(sim) == ""
    (sim, _) = _pair(batch=1, replay_size=3)
    assert FusedLoop.supports(sim) == ""
    assert "replay_size=3" in FusedLoop.rows_supports(sim)
    with pytest.raises(ValueError, match="replay_size=3"):
        FusedLoop(sim, compile=True, layout="rows")
    assert FusedLoop(sim).layout == "batch"
    (sim, _) = _pair(batch=1, extrapolation_points=3)
    assert "ex_points=3" in FusedLoop.supports(sim)
    with pytest.raises(ValueError, match="ex_points"):
        FusedLoop(sim)


@pytest.mark.compiler
def test_trainer_backends_agree_and_report(tmp_path):
    """The eager loop and ``trainer.backend=auto`` (the fused loop here) give the same run;
    a run the fused loop cannot take falls back under ``auto`` (an explicit request is
    refused: :func:`test_train.test_bad_value_is_a_one_line_config_error`)."""
    from test_train import train_here

    common = ["trainer.t_final=0.1", "trainer.batch_size=2", "logger=none"]
    common += ["trainer.figures=false", "trainer.x0_spread=0.1"]
    out = {b: train_here(tmp_path / b, f"trainer.backend={b}", *common) for b in ("eager", "auto")}
    assert out["eager"]["backend"] == "eager" and out["auto"]["backend"] == "fused"
    assert out["eager"]["shards"] == out["auto"]["shards"] == 1
    for key in ("rms_error_tail", "max_error_tail", "control_energy", "max_abs_u", "cost"):
        assert out["auto"][key] == pytest.approx(out["eager"][key], rel=1e-12)
    torch.testing.assert_close(
        torch.tensor(out["auto"]["actor_weights"]),
        torch.tensor(out["eager"]["actor_weights"]),
        rtol=1e-12,
        atol=1e-12,
    )
    # a run the fused loop cannot take: auto falls back; a replay stack: the fused loop
    probe = train_here(tmp_path / "probe", "controller.extrapolation.points=4", *common)
    assert probe["backend"] == "eager"
    replay = train_here(tmp_path / "replay", "controller.replay.size=5", *common)
    assert replay["backend"] == "fused"


@pytest.mark.compiler
@needs_loop
def test_trainer_blocks_follow_its_calls(two_threads):
    """The trainer calls the loop once per interval between logs and checkpoints, and
    tells the loop so: 1024 robots on 2 threads in 4 blocks at 100 steps per call, in 2
    (one per worker) where checkpoints every 30 steps cut the calls to 10 steps."""
    from omegaconf import OmegaConf

    from ftadp_torch.train import _backend

    sim = torch_loop(1024, "cpu", torch.float64)
    for ck, shards in ((0, 4), (30, 2)):
        t = {"backend": "compiled", "compile_chunk": 5, "shards": None, "log_every": 100}
        cfg = OmegaConf.create({"trainer": {**t, "checkpoint_every": ck}})
        fused, backend = _backend(cfg, sim, 100)
        assert backend == "compiled" and (fused.shards, fused.workers) == (shards, 2)


@pytest.mark.compiler
def test_trainer_compiled_rows_record_inside_the_loop(tmp_path):
    """``trainer.backend=compiled`` on 16 robots (the rows layout, its loop called once
    per log interval of 50 steps, the samples every 10 written inside it) keeps the
    trajectory the eager trainer keeps, sample for sample, to the rows test's tolerance
    (b = 1; the times exactly), and the same metrics."""
    import numpy as np
    from test_train import ftadp_train, read_metrics

    common = ["trainer.t_final=0.1", "trainer.batch_size=16", "logger=none", "trainer.log_every=50"]
    common += ["trainer.figures=false", "trainer.x0_spread=0.1", "controller.b=1.0"]
    common += ["trainer.num_threads=1"]
    traj, met, bar = {}, {}, {}
    for backend in ("eager", "compiled"):
        proc = ftadp_train(
            tmp_path / backend, f"trainer.backend={backend}", *common, "trainer.progress=true"
        )
        traj[backend] = np.load(tmp_path / backend / "trajectory.npz")
        met[backend] = read_metrics(tmp_path / backend)
        bar[backend] = proc.stderr
    assert met["compiled"]["layout"] == "rows" and met["compiled"]["shards"] == 1
    # the progress bar says what the loop does: compiling, then compiled; or eager
    assert "compiling:" in bar["compiled"] and "compiled (" in bar["compiled"]
    assert "eager:" in bar["eager"] and "compil" not in bar["eager"]
    a, b = traj["eager"], traj["compiled"]
    assert a["t"].shape == b["t"].shape == (11,) and np.array_equal(a["t"], b["t"])
    for key in ("err", "x", "xd", "u", "w_c", "w_a"):
        assert a[key].shape == b[key].shape and np.isfinite(b[key]).all(), key
        np.testing.assert_allclose(b[key], a[key], rtol=1e-10, atol=1e-10, err_msg=key)
    for key in ("rms_error_tail", "max_error_tail", "control_energy", "max_abs_u", "cost"):
        assert met["compiled"][key] == pytest.approx(met["eager"][key], rel=1e-9)


@pytest.mark.compiler
def test_a_failing_compiler_falls_back_to_the_eager_step(monkeypatch):
    """If torch.compile cannot build the graph (no C++ compiler, say), the first call
    warns and runs the same step eagerly: the run goes on with the same results."""

    def broken(fn, **kw):
        def call(*args):
            raise RuntimeError("no compiler here")

        return call

    monkeypatch.setattr(torch, "compile", broken)
    for layout in ("batch", "rows"):
        a, b = _pair(batch=2, b=1.0)
        fused = FusedLoop(b, compile=True, chunk=5, layout=layout)
        with pytest.warns(UserWarning, match="no compiler here"):
            fused.advance(10)
        assert not fused.compile and fused.layout == "batch"
        fused.advance(3)
        with torch.no_grad():
            for _ in range(13):
                a.step()
        assert_same_run(a, b, 1e-12)


@pytest.mark.compiler
def test_each_loop_compiles_its_own_code(monkeypatch):
    """Dynamo allows 8 graphs per code object: every FusedLoop hands torch.compile a copy
    of its step with a code object of its own, so a process may build any number."""
    seen = []

    def fake(fn, **kw):
        if getattr(fn, "__func__", fn).__qualname__.startswith(("FusedLoop.", "RowsLoop.")):
            seen.append(fn)  # (run eagerly, the loop of steps compiles its own helpers)
        return fn

    monkeypatch.setattr(torch, "compile", fake)
    for batch, layout in ((16, "rows"), (24, "rows"), (2, "batch"), (3, "batch")):
        FusedLoop(torch_loop(batch, "cpu", torch.float64), compile=True, layout=layout).advance(10)
    codes = [getattr(f, "__func__", f).__code__ for f in seen]
    assert len(seen) == 4 and len({id(c) for c in codes}) == 4
    # the copy computes the same, as a method and as a function
    loop = FusedLoop(torch_loop(2, "cpu", torch.float64))
    assert own_code(loop.supports)(loop.sim) == ""
    assert own_code(lambda a, b=2: a * b)(3) == 6


@pytest.mark.compiler
def test_own_code_lifts_the_recompile_limit():
    """With a recompile limit of 1, a second shape fails on a shared code object and
    compiles on a copy (tiny graphs: the mechanism, not the step).  The limit is set with
    the config's own ``patch`` (monkeypatch's undo deletes a config module's entry, and
    every later compile then fails)."""
    import torch._dynamo

    def step(x):
        return x * 2 + 1

    cfg = torch._dynamo.config  # (torch before 2.7 names the limit cache_size_limit)
    key = "recompile_limit" if hasattr(cfg, "recompile_limit") else "cache_size_limit"
    before = getattr(cfg, key)
    with cfg.patch(**{key: 1}):
        shared = [torch.compile(step, fullgraph=True, dynamic=False) for _ in range(2)]
        shared[0](torch.ones(3))
        with pytest.raises(Exception) as e:  # FailOnRecompileLimitHit (CacheLimit before)
            shared[1](torch.ones(4))
        assert re.search("RecompileLimit|CacheLimit", type(e.value).__name__), e.value
        own = [torch.compile(own_code(step), fullgraph=True, dynamic=False) for _ in range(2)]
        for n, fn in zip((3, 4), own):
            assert torch.equal(fn(torch.ones(n)), torch.full((n,), 3.0))
    assert getattr(cfg, key) == before  # restored


@pytest.mark.compiler
def test_shared_code_rotates_before_the_recompile_limit():
    """Calls of ``shared_code`` with one key share a code object (a second compile of the
    same shape traces nothing) until it holds ``SHARED_GRAPHS`` graphs; then the next
    gets a fresh copy, so twelve shapes under one key (dynamo's limit is 8 graphs per
    code object) all compile."""
    from torch._dynamo.utils import counters

    from ftadp_torch import graphs

    def step(x):
        return x * 2 + 1

    codes = []
    for n in range(1, 13):
        fn = graphs.shared_code(step, ("test", 1))
        codes.append(fn.__code__)
        assert torch.equal(torch.compile(fn, fullgraph=True, dynamic=False)(torch.ones(n)),
                           torch.full((n,), 3.0))  # fmt: skip
    per = graphs.SHARED_GRAPHS
    assert all(codes[i] is codes[i - i % per] for i in range(12))
    assert len({id(c) for c in codes}) == -(-12 // per)
    traced = []
    for _ in range(2):  # another key: its own code; the second compile traces nothing
        fn = torch.compile(graphs.shared_code(step, ("test", 2)), fullgraph=True, dynamic=False)
        fn(torch.ones(3))
        traced.append(counters["stats"]["unique_graphs"])
    assert traced[1] == traced[0]


def test_shared_code_forgets_the_oldest_shape(monkeypatch):
    """At most ``SHARED_KEYS`` shapes keep a shared code object: a new one forgets the
    oldest (whose graphs then go with the last loop that runs them), and the others stay
    shared."""
    from ftadp_torch import graphs

    def step(x):
        return x + 1

    monkeypatch.setattr(graphs, "SHARED_KEYS", 2)
    monkeypatch.setattr(graphs, "_shared", {})
    first = [graphs.shared_code(step, (k,)).__code__ for k in ("a", "b")]
    assert graphs.shared_code(step, ("b",)).__code__ is first[1]
    graphs.shared_code(step, ("c",))
    assert [k for _, k in graphs._shared] == [("b",), ("c",)]
    assert graphs.shared_code(step, ("a",)).__code__ is not first[0]


def test_a_machine_without_a_compiler_warns_once_and_runs_the_eager_step(monkeypatch):
    """compiler_missing finds no C++ compiler when inductor's search list names none that
    exists (and no Python.h where the headers are missing); FusedLoop(compile=True) then
    warns once per process and runs the fused step eagerly, equal to the generic loop."""
    import torch._inductor.config as inductor_config

    from ftadp_torch import toolchain

    assert toolchain.compiler_missing("cpu") is None  # this machine has both
    no_headers = {"include": "/no"}
    for patch, says in (
        (inductor_config.patch({"cpp.cxx": ("no-such-compiler++",)}), "no C++ compiler for"),
        (pytest.MonkeyPatch.context(), "Python's headers"),
    ):
        toolchain.compiler_missing.cache_clear()
        with patch as m:
            if m is not None:
                m.setattr(toolchain.sysconfig, "get_paths", lambda: no_headers)
            try:
                reason = toolchain.compiler_missing("cpu")
            finally:
                toolchain.compiler_missing.cache_clear()
        assert reason is not None and reason.startswith(says), reason

    import ftadp_torch.fused as F

    monkeypatch.setattr(F, "compiler_missing", lambda device: "no C++ compiler (test)")
    monkeypatch.setattr(toolchain, "_warned", set())
    with pytest.warns(RuntimeWarning, match="running the fused step eagerly") as caught:
        a, b = _pair(b=1.0)
        fused = FusedLoop(b, compile=True, layout="rows")
        FusedLoop(_pair(b=1.0)[1], compile=True)  # a second loop: no second warning
    assert len(caught) == 1
    assert not fused.compile and fused.layout == "batch"
    for _ in range(50):
        a.step()
    fused.advance(50)
    assert_same_run(b, a, 1e-12)


def _set_rates(sim, alpha_c, alpha_a, eta):
    ctrl = sim.controller
    ctrl.critic_opt.param_groups[0]["lr"] = alpha_c
    ctrl.actor_opt.param_groups[0]["lr"] = alpha_a
    ctrl.actor_opt.param_groups[0]["eta"] = eta


@pytest.mark.compiler
@pytest.mark.filterwarnings("error:the compiled loop of steps failed")
@pytest.mark.parametrize("layout", ["rows", "batch"])
def test_changed_rates_need_no_recompilation(layout):
    """A schedule of the laws' rates and leakage (what a scheduler does to param_groups
    between calls) runs on the compiled graphs of the first call: the steps read the
    rates as a tensor.  The run equals the generic loop under the same schedule
    (tolerance as in test_rows_layout_equals_the_generic_loop)."""
    a, b = _pair(batch=3, b=1.0)
    fused = FusedLoop(b, compile=True, layout=layout, chunk=2)
    schedule = [(0.13, 0.12, 0.0), (1.3, 0.5, 0.2), (0.02, 2.0, 1.0), (0.5, 0.0, 0.0)]
    for i, rates in enumerate(schedule):
        _set_rates(a, *rates)
        _set_rates(b, *rates)
        for _ in range(50):
            a.step()
        if i == 0:
            fused.advance(50)  # compiles
            continue
        with torch._dynamo.config.patch(error_on_recompile=True):
            fused.advance(50)
    assert torch.equal(fused.hyper[:3], torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64))
    assert_same_run(a, b, 1e-10)


@pytest.mark.compiler
@pytest.mark.filterwarnings("error:the compiled loop of steps failed")
@pytest.mark.parametrize("layout", ["rows", "batch"])
def test_a_sweep_in_one_process_compiles_once(layout):
    """Jobs of a sweep in one process (new controllers of the same shapes with other
    eps, b, l1, Q1, R, chi, kappa and rates) run the graph the first job compiled: the
    steps read these as tensors (``step.HYPER``, the controller's matrices) and the
    loops of one shape share a code object (``graphs.shared_code``).  Each job equals
    its generic loop (tolerance as in test_rows_layout_equals_the_generic_loop).
    Dynamo's count of the graphs it traced stays where the first job left it (a copy of
    the code per loop, as before, would trace each job anew, from the disk cache or
    not)."""
    from torch._dynamo.utils import counters

    jobs = [
        dict(eps=10.0, b=0.75, l1=[100.0, 5.0], Q=1.0, R=1.0, chi=0.1, alpha_c=0.13),
        dict(eps=6.0, b=0.8, l1=[30.0, 2.0], Q=[[3.0, 0.5], [0.5, 2.0]], R=[0.5, 2.0],
             chi=0.3, t0=4.0, alpha_c=2.0, alpha_a=0.5, eta=0.1),
        dict(eps=20.0, b=0.9, l1=7.0, Q=50.0, R=0.2, chi=0.0, kappa=1.0, alpha_a=3.0),
    ]  # fmt: skip
    for i, job in enumerate(jobs):
        a, b = _pair(batch=3, **job)
        fused = FusedLoop(b, compile=True, layout=layout, chunk=2)
        for _ in range(100):
            a.step()
        if i == 0:
            fused.advance(100)  # compiles (or loads) the shape's graph
            traced = counters["stats"]["unique_graphs"]
        else:
            with torch._dynamo.config.patch(error_on_recompile=True):
                fused.advance(100)
            assert counters["stats"]["unique_graphs"] == traced, f"job {i} traced a graph"
        assert_same_run(a, b, 1e-10)


def test_restart_is_a_new_run():
    """``FusedLoop.restart(x0)`` after 700 steps (past the delay and the critic's window:
    every ring full of the first run) leaves a run that steps as a new one from ``x0``
    with the weights it has: the next 600 steps equal a new run's (built with those
    weights) bit for bit, state, weights, accumulators and outputs."""
    a, _ = _pair(batch=2)
    fa = FusedLoop(a)
    fa.advance(700)
    x1 = torch.rand(2, 2, generator=torch.Generator().manual_seed(3)) * 0.4
    plant, ctrl = wmr_controller(batch=2, delay=0.5)
    b = Simulator(plant, 1e-3, history=x1.clone(), controller=ctrl)
    with torch.no_grad():
        for mine, theirs in ((ctrl.critic, a.controller.critic), (ctrl.actor, a.controller.actor)):
            mine.weight.copy_(theirs.weight)
    fa.restart(x1)
    assert a.n == a.controller.count == 0 and torch.equal(a.x, b.x)
    fb = FusedLoop(b)
    accs = [torch.zeros(2, 2, dtype=torch.float64) for _ in range(2)]
    for f, acc in zip((fa, fb), accs):
        f.advance(600, acc, torch.zeros(2, dtype=torch.float64))
    assert torch.equal(a.x, b.x) and torch.equal(accs[0], accs[1])
    for w, v in ((a.controller.critic, ctrl.critic), (a.controller.actor, ctrl.actor)):
        assert torch.equal(w.weight, v.weight)
    for key in ("u", "z", "r", "z_B", "z_u", "value"):
        assert torch.equal(a.controller.last[key], ctrl.last[key]), key
    with pytest.raises(ValueError, match=r"x0 must be \[2, 2\]"):
        fa.restart(torch.zeros(3, 2))


def test_the_eager_loop_runs_in_inference_mode_and_restarts_there():
    """The eager fused loop steps in inference mode (:func:`~ftadp_torch.graphs.
    loop_mode`): the state it makes is made of inference tensors, a restart changes it
    in place in that mode, and the loop steps on from there; a compiled loop's mode is
    ``no_grad`` (its graphs' guards would see inference tensors as new inputs), and so is
    a step's that forms a gradient inside (a trained basis)."""
    a, _ = _pair(batch=2)
    fa = FusedLoop(a)
    fa.advance(60)
    assert torch.is_inference(a.x) and not torch.is_inference(a.controller.critic.weight)
    fa.restart(torch.full((2, 2), 0.1, dtype=torch.float64))
    fa.advance(60)
    assert torch.is_inference(a.x) and bool(torch.isfinite(a.x).all())
    modes = ((False, False, True), (True, False, False), (False, True, False))
    for compiled, inside, infer in modes:
        with graphs_mod.loop_mode(compiled, inside):
            assert torch.is_inference_mode_enabled() is infer and not torch.is_grad_enabled()


def _trainer_run(overrides: list[str]):
    """A run built as ``ftadp-train`` builds it, its recorder and accumulators."""
    from hydra import compose, initialize_config_module

    from ftadp_torch.build import build
    from ftadp_torch.config import validate
    from ftadp_torch.train import weights_of

    with initialize_config_module("ftadp_torch.conf", version_base=None):
        cfg = validate(compose("config", overrides=overrides))
    run = build(cfg)
    sim, c = run.sim, run.controller
    B, (N, n, m) = sim.batch, (sim.x.shape[1], c.n, c.m)
    ls = [w.shape[1] for w in weights_of(c, sim.x)]
    rec = Recorder(10, run.steps // 10 + 1, B, 1, N, n, m, *ls, sim.x.dtype, sim.x.device)
    rec.record(sim.t, sim.x, c.reference(sim.t), sim.u, *weights_of(c, sim.x), n)
    return cfg, run, rec


@pytest.mark.compiler
@needs_loop
@pytest.mark.filterwarnings("error:the compiled loop of steps failed")
def test_value_check_runs_on_the_runs_compiled_graph():
    """On a compiled run the value check steps the run's own graph: 3 samples on 2
    robots (two restarts, one robot spare), a horizon of 500 steps past the run's 200
    (the scratch recorder's slots wrap), and no graph compiled for it; its values equal
    those of the eager check of 3 robots (b = 1: no chattering band) to 1e-9; the run's
    initial state is left as it was."""
    from torch._dynamo.utils import counters

    from ftadp_torch.build import build
    from ftadp_torch.value_check import value_check

    overrides = ["trainer.t_final=0.2", "trainer.batch_size=2", "trainer.x0_spread=0.1",
                 "controller.b=1.0", "trainer.value_check.samples=3",
                 "trainer.value_check.horizon=0.5"]  # fmt: skip
    cfg, run, rec = _trainer_run(overrides)
    loop = FusedLoop(run.sim, compile=True)
    acc, max_u = torch.zeros(2, 2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)
    for _ in range(2):
        loop.advance(100, acc, max_u, rec)
    w0 = [w.weight[:1].clone() for w in (run.controller.critic, run.controller.actor)]
    graphs = counters["stats"]["unique_graphs"]
    x0 = run.x0.clone()
    got = value_check(cfg, run.controller, build, loop, rec)
    # the run's initial state (its constant history, what J* starts from) is left as it was
    assert torch.equal(run.x0, x0) and torch.equal(run.sim.buffer.history, x0)
    assert counters["stats"]["unique_graphs"] == graphs  # no compilation for the check
    assert got["value_check"]["backend"] == "compiled"
    for w, w_0 in zip((run.controller.critic, run.controller.actor), w0):  # robot 0's, frozen
        assert torch.equal(w.weight, w_0.expand_as(w.weight))
    ref = value_check(cfg, run.controller, build)  # a new run of 3 robots, eager steps
    assert ref["value_check"]["backend"] == "fused"
    for key in ("critic_value", "monte_carlo_value"):
        a, b = got["value_check"][key], ref["value_check"][key]
        assert len(a) == 3 and a == pytest.approx(b, rel=1e-9), key
    assert got["value_error"] == pytest.approx(ref["value_error"], rel=1e-9)


def test_value_check_leaves_a_probed_runs_graph():
    """A run with probing noise: its compiled graph adds the noise, so the check does not
    roll out on it (that would charge the frozen policy with the noise's cost) but on a
    run of its own with the noise off. Its figures are, to the last bit, those of the
    same run without probing (the loop is never advanced: nothing compiles)."""
    from ftadp_torch.build import build
    from ftadp_torch.value_check import value_check

    overrides = ["trainer.t_final=0.2", "controller.b=1.0", "trainer.value_check.samples=3",
                 "trainer.value_check.horizon=0.5"]  # fmt: skip
    probed = [*overrides, "controller.probing.amplitude=2.0"]
    cfg, run, rec = _trainer_run(probed)
    loop = FusedLoop(run.sim, compile=True)
    assert loop.step.probing is not None
    got = value_check(cfg, run.controller, build, loop, rec)
    assert got["value_check"]["backend"] != "compiled"
    cfg0, run0, _ = _trainer_run(overrides)
    ref = value_check(cfg0, run0.controller, build)
    for key in ("critic_value", "monte_carlo_value"):
        assert got["value_check"][key] == ref["value_check"][key], key
