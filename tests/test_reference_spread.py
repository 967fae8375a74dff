"""The batch spread over the reference's course (``trainer.reference_spread``): robot
``b`` tracks ``x_d(t + T_b)``, and is in every respect (its step, its recorded Gamma, its
off-policy solve) a robot of its own run whose reference is shifted by ``T_b``; the runs
made from a spread run's config (the value check's, the policy costs') track ``x_d(t)``."""

from __future__ import annotations

import math

import pytest
import torch
from test_off_policy import _config

from ftadp_torch.build import build
from ftadp_torch.fused import FusedLoop
from ftadp_torch.off_policy import episode_data, improve_off_policy
from ftadp_torch.run_metrics import weights_of
from ftadp_torch.samples import Recorder
from ftadp_torch.systems import SinusoidReference, spread_times

SPAN = 20.0  # s: two robots, robot 1 at T_1 = 10 s


def test_a_shifted_reference_is_the_reference_later():
    """``shift`` gives robot ``b`` the reference at ``t + T_b`` (closed form, to rounding
    of the phase's sum), at a float time and at a tensor of times ``[K, 1, 1]``; a second
    shift starts from the configured phase, not the first's."""
    ref, plain = SinusoidReference(), SinusoidReference()
    T = spread_times(4, 30.0)
    torch.testing.assert_close(T.flatten(), torch.tensor([0.0, 7.5, 15.0, 22.5], dtype=T.dtype))
    ref.shift(spread_times(3, 99.0))
    ref.shift(T)
    assert ref.robots == 4 and plain.robots == 1
    for t in (0.0, 3.3, 140.0):
        want = torch.cat([plain(t + float(Tb)) for Tb in T])
        torch.testing.assert_close(ref(t), want, rtol=0, atol=1e-14)
    ts = torch.tensor([0.0, 3.3, 140.0], dtype=torch.float64)
    torch.testing.assert_close(
        ref(ts[:, None, None]), torch.stack([ref(float(t)) for t in ts]), rtol=0, atol=1e-15
    )


def _pair(*overrides):
    """A batch of two robots spread over ``SPAN`` (no spread of their starts) and one robot
    whose reference is shifted by robot 1's ``T_1`` in its config (its phase), with robot
    1's initial weights and probing phases (robot ``b``'s are drawn from the seed ``+ 7919
    b``): ``(batch run, single run)``."""
    common = ["trainer.t_final=1.0", "trainer.record_every=1", *overrides]
    two = build(_config(*common, "trainer.batch_size=2", f"trainer.reference_spread={SPAN}"))
    shift = 0.05 * SPAN / 2  # frequency * T_1
    one = build(
        _config(
            *common,
            f"reference.phase=[{shift},{math.pi / 2 + shift}]",
            f"controller.probing.seed={7919}",
        )
    )
    with torch.no_grad():
        for a, b in ((two.controller.critic, one.controller.critic),
                     (two.controller.actor, one.controller.actor)):  # fmt: skip
            b.weight.copy_(a.weight[1:2])
    return two, one


def _episode(run, fused: bool) -> Recorder:
    """One episode of ``run`` recorded at every step, on the fused loop or the generic
    step."""
    sim, ctrl, n = run.sim, run.controller, run.plant.state_dim
    B, m, N = sim.batch, run.plant.input_dim, run.plant.integrated_dim
    lc, la = (w.shape[1] for w in weights_of(ctrl, sim.x))
    rec = Recorder(1, run.steps + 1, B, B, N, n, m, lc, la, sim.x.dtype, sim.x.device)
    rec.record(sim.t, sim.x, ctrl.reference(sim.t), sim.u, *weights_of(ctrl, sim.x), n)
    if fused:
        FusedLoop(sim).advance(run.steps, None, torch.zeros(B, dtype=sim.x.dtype), rec)
    else:
        for _ in range(run.steps):
            u = sim.step()
            rec.record(sim.t, sim.x, ctrl.reference(sim.t), u, *weights_of(ctrl, sim.x), n)
    return rec


# float64 rounding: the two runs do the same operations on robot 1's numbers but in
# batches of 2 and 1 (reductions may pair differently), a few ulps (2.2e-16 relative) per
# step on states and weights of order 1, over 100 steps
ROUNDING = 1e-12


@pytest.mark.parametrize("fused", [False, True])
def test_a_shifted_robot_is_a_robot_of_its_own(fused):
    """With learning (the default laws) and probing noise, robot 1 of the spread batch
    steps as the single run with the shifted reference: the same states, weights and
    inputs; its Gamma rebuilt from the recording (:func:`episode_data`, each robot's
    reference at the recorded times) is the single run's; and one off-policy step (a policy
    per robot) from the batch's episode gives robot 1 the single run's weights.  Robot 0
    tracks the unshifted reference, which the recorder keeps."""
    two, one = _pair("controller.probing.amplitude=2.0", "controller.replay.size=0")
    rec2, rec1 = _episode(two, fused), _episode(one, fused)
    for key in ("x", "u", "w_c", "w_a"):
        torch.testing.assert_close(
            rec2.data[key][: rec2.k, 1], rec1.data[key][: rec1.k, 0], rtol=0, atol=ROUNDING
        )
    torch.testing.assert_close(
        rec2.data["err"][: rec2.k, 1], rec1.data["err"][: rec1.k, 0], rtol=0, atol=ROUNDING
    )
    ctrl2, ctrl1 = two.controller, one.controller
    G2, u2 = episode_data(ctrl2, rec2)
    G1, u1 = episode_data(ctrl1, rec1)
    torch.testing.assert_close(G2[:, 1], G1[:, 0], rtol=0, atol=ROUNDING)
    torch.testing.assert_close(u2[:, 1], u1[:, 0], rtol=0, atol=ROUNDING)
    n = two.plant.state_dim
    xd0 = G2[:, 0, n : 2 * n]  # robot 0's reference block: the recorded x_d(t)
    torch.testing.assert_close(xd0, rec2.data["xd"][: rec2.k], rtol=0, atol=ROUNDING)
    assert not torch.allclose(G2[:, 1, n : 2 * n], xd0)  # (robot 1's is another)
    keep = torch.ones(2, dtype=torch.bool)
    improve_off_policy(ctrl2, [(G2, u2, keep)], 10, 1e-6)
    improve_off_policy(ctrl1, [(G1, u1, keep[:1])], 10, 1e-6)
    for a, b in ((ctrl2.critic, ctrl1.critic), (ctrl2.actor, ctrl1.actor)):
        torch.testing.assert_close(a.weight[1], b.weight[0], rtol=1e-9, atol=1e-9)


def test_the_runs_made_from_a_spread_run_track_the_reference():
    """The value check's and the class search's (policy costs, line search) configs are
    one policy's: their reference is ``x_d(t)`` for every robot, and the compiled
    robots-innermost step (one reference row) refuses a spread batch with the reason."""
    from ftadp_torch.class_optimum import search_config
    from ftadp_torch.value_check import frozen_config

    cfg = _config("trainer.batch_size=4", f"trainer.reference_spread={SPAN}")
    run = build(cfg)
    assert run.controller.reference.robots == 4
    why = FusedLoop.rows_supports(run.sim)
    assert "references of their own" in why
    with pytest.raises(ValueError, match="references of their own"):
        FusedLoop(run.sim, compile=True, layout="rows")
    for c in (frozen_config(cfg, 8, 1.0, 0.1), search_config(cfg, 3)):
        assert c.trainer.reference_spread == 0.0
        assert build(c).controller.reference.robots == 1


@pytest.mark.parametrize("spread", [0.0, SPAN])
def test_the_value_check_does_not_reuse_a_spread_runs_loop(monkeypatch, spread):
    """The value check reuses a run's compiled loop (unprobed) only where its robots
    share one reference: on a spread run's loop the rollouts would track shifted
    references, so it builds a run of its own (which tracks ``x_d(t)``)."""
    from types import SimpleNamespace

    import ftadp_torch.value_check as vc

    class Reused(Exception):
        pass

    def reused(*args):
        raise Reused

    monkeypatch.setattr(vc, "_on_the_run_loop", reused)
    cfg = _config(
        "trainer.batch_size=2", f"trainer.reference_spread={spread}",
        "trainer.value_check.samples=2", "trainer.value_check.horizon=0.05",
    )  # fmt: skip
    ctrl = build(cfg).controller
    loop = SimpleNamespace(compile=True, ctrl=ctrl, step=SimpleNamespace(probing=None))
    if spread == 0.0:
        with pytest.raises(Reused):
            vc.value_check(cfg, ctrl, build, loop)
    else:
        out = vc.value_check(cfg, ctrl, build, loop)
        assert math.isfinite(out["value_error"])
