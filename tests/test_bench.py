import json

import numpy as np
import pytest
import torch

from ftadp_torch.bench import main, torch_loop
from ftadp_torch.bench_numpy import NumpyLoop


def test_numpy_baseline_is_the_same_workload():
    # the baseline integrates the same closed loop: states and weights agree to rounding
    sim, ref = torch_loop(1, "cpu", torch.float64), NumpyLoop()
    for _ in range(600):  # past the IRL window and the 0.5 s delay
        sim.step()
        ref.step()
    np.testing.assert_allclose(sim.x[0].numpy(), ref.x, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(
        sim.controller.critic.weight[0].numpy(), ref.wc, rtol=1e-9, atol=1e-12
    )
    np.testing.assert_allclose(
        sim.controller.actor.weight[0].numpy(), ref.wa, rtol=1e-9, atol=1e-12
    )


def test_bench_writes_its_table(tmp_path, capsys):
    out = tmp_path / "b.json"
    main(
        ["--sizes", "4", "--steps", "20", "--batch-steps", "10", "--json", str(out)]
        + ["--backends", "eager", "fused", "--repeats", "2", "--record-every", "5"]
    )
    res = json.loads(out.read_text())
    assert res["complete"] is True
    for r in [res["numpy_B1"], *res["torch"]]:  # the best of two timed runs
        assert len(r["walls_s"]) == 2 and r["wall_s"] == min(r["walls_s"])
    rows = [(r["backend"], r["batch"]) for r in res["torch"]]
    assert rows == [("eager", 1), ("eager", 4), ("fused", 1), ("fused", 4)]
    calls = [(r["shards"], r["steps_per_call"], r["record_every"]) for r in res["torch"]]
    assert calls == [(1, 1, 0)] * 2 + [(1, 100, 5)] * 2  # the fused loops record
    assert res["numpy_B1"]["steps_per_s"] > 0 and all(r["finite"] for r in res["torch"])
    # the generic step's operations: counted, the same for one robot and four (no
    # operation per robot); the recording fused rows are not counted
    ops = [r["ops_per_step"] for r in res["torch"]]
    assert ops[0] > 50 and ops[1] == ops[0] and ops[2:] == [None, None]
    assert "robot-steps/s" in capsys.readouterr().out


def test_count_ops_counts_the_dispatched_operations():
    """An addition, ``F.linear`` (a composite: it dispatches a transpose and an
    ``addmm``) and a ``cat``: exactly 4 (a count of the Python calls would say 3), then
    4 again for a second call (nothing carried over); nothing for a function without
    tensor work; and operations after it run as before."""
    from ftadp_torch.bench import count_ops

    x, m, b = torch.ones(3), torch.ones(2, 2), torch.ones(2)

    def four():
        y = x + 1.0
        torch.nn.functional.linear(m, m, b)
        return torch.cat((y, y))

    assert count_ops(four) == 4 and count_ops(four) == 4
    assert count_ops(lambda: None) == 0
    assert torch.equal(x + 1.0, torch.full((3,), 2.0))  # after it, ops run as before


def test_bench_times_the_other_workloads(tmp_path, capsys):
    """``--workloads``: the RBF and MLP bases, the linear plant and that plant with a replay
    stack, each on the eager and the fused loop (the fused step takes all four, eagerly
    in the batch layout)."""
    out = tmp_path / "w.json"
    main(
        ["--sizes", "3", "--steps", "20", "--batch-steps", "10", "--json", str(out)]
        + ["--backends", "eager", "fused", "--repeats", "1", "--workloads", "rbf", "mlp"]
        + ["linear", "replay"]
    )
    res = json.loads(out.read_text())
    rows = [(r["workload"], r["backend"], r["batch"], r["layout"]) for r in res["torch"]]
    assert rows == [
        (w, b, n, "batch")
        for w in ("rbf", "mlp", "linear", "replay")
        for b in ("eager", "fused")
        for n in (1, 3)
    ]
    assert all(r["finite"] and r["steps_per_s"] > 0 for r in res["torch"])
    text = capsys.readouterr().out
    assert "torch fused rbf" in text and "torch eager linear" in text
    with pytest.raises(ValueError, match="workload must be one of"):
        torch_loop(1, "cpu", torch.float64, "quadratic")


def test_each_workload_is_the_run_it_names():
    """Each workload changes one part of the default and keeps the rest: the basis (RBF,
    MLP: the robot), the plant (linear: no replay stack), the replay stack (on the linear
    plant, ``experiment=lqr_check``'s settings)."""
    from ftadp_torch.bases import MLPBasis, PolynomialBasis, RBFBasis
    from ftadp_torch.systems import LinearSystem, WheeledMobileRobot

    want = {
        "wmr": (WheeledMobileRobot, PolynomialBasis, 0),
        "rbf": (WheeledMobileRobot, RBFBasis, 0),
        "mlp": (WheeledMobileRobot, MLPBasis, 0),
        "linear": (LinearSystem, PolynomialBasis, 0),
        "replay": (LinearSystem, PolynomialBasis, 50),
    }
    for workload, (plant, basis, slots) in want.items():
        sim = torch_loop(1, "cpu", torch.float64, workload)
        ctrl = sim.controller
        assert type(sim.system) is plant and type(ctrl.nominal) is plant, workload
        assert type(ctrl.critic.basis) is basis and ctrl.replay_size == slots, workload
    ctrl = torch_loop(1, "cpu", torch.float64, "replay").controller
    assert (ctrl.replay_every, ctrl.replay_keep, ctrl.replay_solver) == (
        10,
        "largest",
        "least_squares",
    )
    assert ctrl.replay_actor_waits


@pytest.mark.compiler
def test_compiled_call_floor_is_a_positive_time():
    from ftadp_torch.bench import compiled_call_floor

    us = compiled_call_floor("cpu", torch.float64, calls=20)
    assert 0 < us < 1e6


BAD = [["--repeats", "0"], ["--call-steps", "0"], ["--shards", "0"], ["--record-every", "-1"]]
BAD += [["--sizes", "16", "0"], ["--sizes", "x"], ["--steps", "0"], ["--batch-steps", "-2"]]
BAD += [["--threads", "0"], ["--compile-chunk", "-1"], ["--json", "/proc/none/b.json"]]
BAD += [["--shards", "3", "--sizes", "16", "256"], ["--device", "tpu"], ["--workloads", "x"]]
if torch.cuda.is_available():  # (else "--device cuda" is refused as a device)
    BAD += [["--shards", "2", "--device", "cuda"]]
else:
    BAD += [["--device", "cuda"]]


@pytest.mark.parametrize("bad", BAD)
def test_bench_refuses_bad_counts(bad, capsys):
    with pytest.raises(SystemExit) as e:
        main(bad)
    assert e.value.code == 2 and bad[0] in capsys.readouterr().err


def test_bench_refuses_a_folder_for_its_json(tmp_path, capsys):
    # refused before any timing (a path that cannot be written fails at once)
    with pytest.raises(SystemExit) as e:
        main(["--json", str(tmp_path), "--backends", "eager", "--sizes", "2"])
    assert e.value.code == 2 and "--json" in capsys.readouterr().err


def test_bench_keeps_the_rows_measured_before_a_crash(tmp_path, monkeypatch, capsys):
    import ftadp_torch.bench as bench

    real, calls = bench.time_torch, []

    def dies_on_the_third(*args):
        calls.append(args)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(bench, "time_torch", dies_on_the_third)
    out = tmp_path / "b.json"
    argv = ["--sizes", "4", "--steps", "20", "--batch-steps", "10", "--repeats", "1"]
    with pytest.raises(KeyboardInterrupt):
        main(argv + ["--backends", "eager", "fused", "--json", str(out)])
    res = json.loads(out.read_text())
    assert res["complete"] is False
    assert [(r["backend"], r["batch"]) for r in res["torch"]] == [("eager", 1), ("eager", 4)]
    assert res["numpy_B1"]["steps_per_s"] > 0
    printed = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("torch eager")]
    assert len(printed) == 2  # each row printed as it was measured
