import pytest
import torch
from helpers import wmr_controller

from ftadp_torch.bases import MLPBasis, RBFBasis
from ftadp_torch.export import export
from ftadp_torch.networks import Actor
from ftadp_torch.sim import simulate


@pytest.mark.filterwarnings("error::DeprecationWarning")  # no TorchScript (deprecated)
@pytest.mark.parametrize("basis", ["poly", "rbf", "mlp", "mlp-sigmoid", "cubic"])
def test_export_round_trip_equals_the_controller(tmp_path, basis):
    """The exported law (the actor basis's closed-form products, any activation; a
    cubic polynomial through its Jacobian) equals the controller's on the same inputs."""
    from ftadp_torch.bases import PolynomialBasis

    plant, ctrl = wmr_controller(batch=2, seed=4)
    if basis != "poly":
        b = {
            "rbf": lambda: RBFBasis(4, per_dim=2, width=0.8),
            "mlp": lambda: MLPBasis(4, hidden=(6, 5)),
            "mlp-sigmoid": lambda: MLPBasis(4, hidden=(5,), activation="sigmoid"),
            "cubic": lambda: PolynomialBasis(4, 3, 1),
        }[basis]()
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


def test_export_with_the_reference_in_gamma(tmp_path):
    """The paper's Gamma [z, x_d, z(t - t1), x_d(t - t1)] (SPEC section 3): the export
    reads x_d from its input and the delayed psi whole."""
    from ftadp_torch.bases import PolynomialBasis
    from ftadp_torch.networks import Critic

    plant, ctrl = wmr_controller(batch=2, seed=4)
    inputs = ("z", "xd", "z_delayed", "xd_delayed")
    basis = PolynomialBasis(8, 2)
    ctrl.critic = Critic(basis, 2, inputs=inputs, batch_size=2, seed=1)
    ctrl.actor = Actor(basis, 2, inputs=inputs, batch_size=2, seed=2)
    ctrl.critic_opt.param_groups[0]["params"] = [ctrl.critic.weight]
    ctrl.actor_opt.param_groups[0]["params"] = [ctrl.actor.weight]
    simulate(plant, 0.2, 1e-3, history=torch.tensor([[0.3, 0.0], [1.0, 0.2]]), controller=ctrl)
    export(ctrl, tmp_path / "ctrl.pt2", robot=0)
    loaded = torch.export.load(str(tmp_path / "ctrl.pt2")).module()
    ctrl.learn_critic = ctrl.learn_actor = False
    y = torch.tensor([[0.9, 0.3], [1.1, 0.45]])
    u_ctrl = ctrl(0.2, y)
    G = ctrl.gamma_buf.lag(0)  # [z, x_d, z_del, x_d_del]
    xd = ctrl.reference(0.2).expand(2, 2)
    assert not torch.equal(G[:, 6:8], torch.zeros(2, 2))  # the delayed reference is in it
    u_exp = loaded(y, xd, G[:, 4:8])
    assert torch.allclose(u_exp[0], u_ctrl[0], rtol=1e-12, atol=1e-13)
    # another reference: the exported law follows its x_d input
    assert not torch.allclose(loaded(y, xd + 0.1, G[:, 4:8])[0], u_exp[0])


def test_export_refuses_what_it_cannot_fold(tmp_path):
    from ftadp_torch.controller import FTADPController
    from ftadp_torch.networks import Critic
    from ftadp_torch.systems import ConstantReference, VamvoudakisLewis2010

    # a state-dependent input matrix (g = cos 2 x1 + 2): Xi cannot be folded in
    plant = VamvoudakisLewis2010()
    from ftadp_torch.bases import PolynomialBasis

    basis = PolynomialBasis(2, 2)
    ctrl = FTADPController(
        plant, ConstantReference([0.0, 0.0]), Critic(basis, 2, inputs=("z",)),
        Actor(basis, 2, inputs=("z",)), dt=1e-3, eps=10.0,
    )  # fmt: skip
    ctrl.reset(1, 0.0)
    with pytest.raises(ValueError, match="constant input matrix"):
        export(ctrl, tmp_path / "a.pt2")
    assert not (tmp_path / "a.pt2").exists()
