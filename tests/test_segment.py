"""The cost along a line of actor weights (:mod:`ftadp_torch.segment`): each point is the
run of its own weights, and the command's input errors are one line."""

import json
import subprocess
import sys

import numpy as np
import pytest
from test_class_optimum import LINEAR, _cfg, _riccati_weights

from ftadp_torch.class_optimum import Population, search
from ftadp_torch.config import ConfigError
from ftadp_torch.segment import read_weights, segment


def _run_cost(w) -> float:
    """The learning-off cost of one run whose initial weights are ``w``."""
    init = f"{{init: {list(map(float, w))}}}"
    cfg = _cfg(f"controller.actor_init={init}", f"controller.critic_init={init}")
    return search(cfg, population=2, generations=1, elite=1).initial_cost


def test_each_point_of_the_line_is_the_run_of_its_weights():
    """On lqr_check's linear plant, from the LQR of 10 Q1 towards the Riccati weights: the
    costs at s = 0, 0.5, 1 (three robots of one batch) equal those of three separate runs
    whose weights are w0, the midpoint and w1, to rounding; s = 2 extrapolates."""
    w1 = np.array(_riccati_weights())
    w0 = Population(_cfg(), 2).initial_weights.numpy()
    got = segment(_cfg(), w1.tolist(), [0.0, 0.5, 1.0, 2.0])
    want = [_run_cost(w0), _run_cost((w0 + w1) / 2), _run_cost(w1), _run_cost(2 * w1 - w0)]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert got[2] < got[1] < got[0]  # the Riccati policy is the cheapest of the line
    # from another start: w_from given
    back = segment(_cfg(), w0.tolist(), [0.0, 1.0], w_from=w1.tolist())
    np.testing.assert_allclose(back, [want[2], want[0]], rtol=1e-12)


def test_bad_weights_and_fractions_are_named():
    with pytest.raises(ConfigError, match="w_to"):
        segment(_cfg(), [1.0, 2.0], [0.0])
    with pytest.raises(ConfigError, match="fractions"):
        segment(_cfg(), _riccati_weights(), [float("nan")])


def test_the_command_reads_run_and_search_files(tmp_path):
    w = _riccati_weights()
    (tmp_path / "metrics.json").write_text(json.dumps({"critic_weights": [w, w]}))
    (tmp_path / "co.json").write_text(json.dumps({"weights": w}))
    assert read_weights(str(tmp_path)) == w  # a run directory: its metrics.json
    assert read_weights(str(tmp_path / "co.json")) == w
    main = "from ftadp_torch.segment import main; main()"
    cmd = [sys.executable, "-c", main, "--to", str(tmp_path / "co.json"), "--fractions", "0,1"]
    proc = subprocess.run([*cmd, *LINEAR], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(s) for s in proc.stdout.splitlines()]
    assert [d["fraction"] for d in lines] == [0.0, 1.0]
    assert lines[1]["cost"] == pytest.approx(_run_cost(w), rel=1e-12)
    for bad, key in ((["--fractions", "0,x"], "--fractions"), (["--to", "/nonexistent"], "--to")):
        args = [*cmd, *bad, *LINEAR]
        proc = subprocess.run(args, capture_output=True, text=True)
        assert proc.returncode == 2 and len(proc.stderr.splitlines()) == 1, proc.stderr
        assert key in proc.stderr
