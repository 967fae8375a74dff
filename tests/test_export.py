import pytest
import torch
from helpers import wmr_controller

from ftadp_torch.bases import MLPBasis, RBFBasis
from ftadp_torch.export import export
from ftadp_torch.networks import Actor
from ftadp_torch.sim import simulate


@pytest.mark.filterwarnings("error::DeprecationWarning")  # no TorchScript (deprecated)
@pytest.mark.parametrize("basis", ["poly", "rbf", "mlp"])
def test_export_round_trip_equals_the_controller(tmp_path, basis):
    plant, ctrl = wmr_controller(batch=2, seed=4)
    if basis != "poly":
        b = RBFBasis(4, per_dim=2, width=0.8) if basis == "rbf" else MLPBasis(4, hidden=(6, 5))
        ctrl.actor = Actor(b, 2, inputs=("z", "z_delayed"), batch_size=2, seed=9)
        ctrl.share_basis = False
        ctrl.actor_opt.param_groups[0]["params"] = [ctrl.actor.weight]
    simulate(plant, 0.2, 1e-3, history=torch.tensor([[0.3, 0.0], [1.0, 0.2]]), controller=ctrl)
    path = tmp_path / "ctrl.pt2"
    export(ctrl, path, robot=1)
    loaded = torch.export.load(str(path)).module()
    # the trainer's controller on the same inputs, learning frozen
    ctrl.learn_critic = ctrl.learn_actor = False
    t = 0.2
    y = torch.tensor([[0.9, 0.3], [1.1, 0.45]])
    u_ctrl = ctrl(t, y)
    G = ctrl.gamma_buf.lag(0)
    xd = ctrl.reference(t).expand(2, 2)
    u_exp = loaded(y, xd, G[:, 4:8])
    assert torch.allclose(u_exp[1], u_ctrl[1], rtol=1e-12, atol=1e-13)
    # the batch is free: robot 1's inputs alone, and repeated five times
    one = loaded(y[1:], xd[1:], G[1:, 4:8])
    five = loaded(y[1:].expand(5, 2), xd[1:].expand(5, 2), G[1:, 4:8].expand(5, 4))
    assert one.shape == (1, 2) and five.shape == (5, 2)
    assert torch.allclose(one[0], u_ctrl[1], rtol=1e-12, atol=1e-13)
    assert torch.allclose(five, u_ctrl[1].expand(5, 2), rtol=1e-12, atol=1e-13)
