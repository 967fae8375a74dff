import itertools

import pytest
import torch

from ftadp_torch.bases import BASES, MLPBasis, PolynomialBasis, RBFBasis, make_basis
from ftadp_torch.networks import Actor, Critic, gamma_columns

CASES = [
    ("poly2", lambda: PolynomialBasis(4, 2)),
    ("poly1-3", lambda: PolynomialBasis(3, 3, min_degree=1)),
    ("poly2-3-required", lambda: PolynomialBasis(4, 3, min_degree=2, required=[0, 2])),
    ("poly-level", lambda: PolynomialBasis(4, 3, min_degree=2, required=[0, 2], level=True)),
    ("rbf-grid", lambda: RBFBasis(2, centers="grid", per_dim=3, width=0.7)),
    ("rbf-sample", lambda: RBFBasis(3, centers="sample", n_centers=7, width=[0.5] * 7)),
    ("mlp-tanh", lambda: MLPBasis(3, hidden=(5, 4), activation="tanh")),
    ("mlp-softplus", lambda: MLPBasis(3, hidden=(6,), activation="softplus")),
    ("mlp-sigmoid", lambda: MLPBasis(2, hidden=(3, 3), activation="sigmoid")),
]


@pytest.mark.parametrize("name,make", CASES, ids=[c[0] for c in CASES])
def test_jacobian_matches_autograd(name, make):
    basis = make()
    G = torch.randn(5, basis.in_features, dtype=torch.float64, requires_grad=True)
    phi, J = basis.features_and_jacobian(G)
    assert phi.shape == (5, basis.n_features) and J.shape == (
        5,
        basis.n_features,
        basis.in_features,
    )
    assert torch.allclose(phi, basis(G), rtol=1e-14, atol=1e-15)
    # gradcheck of the forward map (float64) and of the analytic Jacobian itself
    assert torch.autograd.gradcheck(basis, (G,))
    auto = torch.func.vmap(torch.func.jacrev(lambda g: basis(g.unsqueeze(0))[0]))(G.detach())
    assert torch.allclose(J, auto, rtol=1e-12, atol=1e-12)
    assert torch.autograd.gradcheck(lambda g: basis.features_and_jacobian(g)[1], (G,))


def test_polynomial_order_and_matrix_map():
    basis = PolynomialBasis(3, 2)
    assert basis.monomials == list(itertools.combinations_with_replacement(range(3), 2))
    x = torch.tensor([[2.0, 3.0, 5.0]])
    assert basis(x).tolist() == [[4.0, 6.0, 10.0, 9.0, 15.0, 25.0]]
    w = torch.randn(2, 6)
    P = basis.weights_to_matrix(w)
    xs = torch.randn(2, 3)
    assert torch.allclose(
        (w * basis(xs)).sum(-1), torch.einsum("bi,bij,bj->b", xs, P, xs), rtol=1e-13, atol=1e-14
    )
    assert torch.allclose(basis.matrix_to_weights(P), w, rtol=1e-15, atol=0)


def test_polynomial_with_a_required_factor():
    """``required``: the monomials of the full basis with a factor among the positions,
    in the same order; with ``z_factor`` on the paper's Gamma (z first of 8 inputs) the
    quadratic basis keeps the 3 + 2 * 6 = 15 monomials with a factor of ``z`` (of 36;
    the cubic 79 of 156), and the control (62), which reads only the z-gradient, is the
    full basis's with the same weights on the kept monomials, whatever the others'."""
    full, req = PolynomialBasis(8, 3, min_degree=2), PolynomialBasis(8, 3, 2, required=[0, 1])
    kept = [c for c in full.monomials if 0 in c or 1 in c]
    assert req.monomials == kept and req.n_features == len(kept) == 79
    assert PolynomialBasis(8, 2, required=[0, 1]).n_features == 15
    G = torch.randn(6, 8, dtype=torch.float64)
    pos = [full.monomials.index(c) for c in kept]
    phi_f, J_f = full.features_and_jacobian(G)
    phi_r, J_r = req.features_and_jacobian(G)
    assert torch.equal(phi_r, phi_f[:, pos]) and torch.equal(J_r, J_f[:, pos])
    dropped = [j for j in range(full.n_features) if j not in pos]
    assert torch.count_nonzero(J_f[:, dropped, :2]) == 0  # no z-gradient: no control
    w = torch.randn(full.n_features, dtype=torch.float64)
    grad_full = torch.einsum("l,blz->bz", w, J_f[..., :2])
    grad_req = torch.einsum("l,blz->bz", w[pos], J_r[..., :2])
    torch.testing.assert_close(grad_req, grad_full, rtol=1e-13, atol=1e-13)
    with pytest.raises(ValueError, match="required must be input positions"):
        PolynomialBasis(3, 2, required=[3])
    # x^T P x with P on the z block only is held (the LQR's initial weights); an entry
    # off it (x_d x_d) has no monomial here
    P = torch.zeros(8, 8, dtype=torch.float64)
    P[:2, :2] = torch.tensor([[2.0, 0.5], [0.5, 1.0]])
    quad = PolynomialBasis(8, 2, required=[0, 1])
    x = torch.randn(4, 8, dtype=torch.float64)
    torch.testing.assert_close(
        (quad.matrix_to_weights(P) * quad(x)).sum(-1), torch.einsum("bi,ij,bj->b", x, P, x)
    )
    P[2, 2] = 1.0
    with pytest.raises(ValueError, match="cannot hold"):
        quad.matrix_to_weights(P)


def test_polynomial_level_is_a_constant_first_feature():
    """``level``: the constant 1 before the monomials (kept with ``required`` too), with
    a zero gradient, so the control (62) is the basis's without it, whatever its weight;
    the LQR's ``x^T P x`` puts no weight on it; the quadratic closed forms do not apply
    (the generic products, from the Jacobian, equal the basis's without the level)."""
    plain, lev = PolynomialBasis(8, 3, 2, required=[0, 1]), PolynomialBasis(8, 3, 2, [0, 1], True)
    assert lev.monomials == [()] + plain.monomials and lev.n_features == 80
    G = torch.randn(6, 8, dtype=torch.float64)
    (phi_p, J_p), (phi_l, J_l) = plain.features_and_jacobian(G), lev.features_and_jacobian(G)
    assert torch.equal(phi_l[:, 0], torch.ones(6, dtype=torch.float64))
    assert torch.equal(phi_l[:, 1:], phi_p) and torch.equal(J_l[:, 1:], J_p)
    assert torch.count_nonzero(J_l[:, 0]) == 0
    P = torch.zeros(8, 8, dtype=torch.float64)
    P[:2, :2] = torch.tensor([[2.0, 0.5], [0.5, 1.0]])
    w = lev.matrix_to_weights(P)
    assert w[0] == 0 and torch.equal(w[1:], plain.matrix_to_weights(P))
    quad = PolynomialBasis(8, 2, level=True)
    assert not quad.quadratic and PolynomialBasis(8, 2).quadratic
    with pytest.raises(ValueError, match="purely quadratic"):
        quad.weights_to_matrix(torch.zeros(quad.n_features))
    phi, vjp, jvp = quad.products(G, quad.plan([0, 1], G.dtype, G.device))
    ref, rvjp, rjvp = PolynomialBasis(8, 2).products(
        G, PolynomialBasis(8, 2).plan([0, 1], G.dtype, G.device)
    )
    wq = torch.randn(quad.n_features, dtype=torch.float64)
    v = torch.randn(6, 2, dtype=torch.float64)
    torch.testing.assert_close(phi[:, 1:], ref, rtol=1e-15, atol=0)
    torch.testing.assert_close(vjp(wq.expand(6, -1)), rvjp(wq[1:].expand(6, -1)))
    torch.testing.assert_close(jvp(v)[:, 1:], rjvp(v))
    assert torch.count_nonzero(jvp(v)[:, 0]) == 0


def test_registry_lists_names():
    assert BASES.names() == ["mlp", "polynomial", "rbf"]
    assert isinstance(make_basis("rbf", 2, per_dim=2), RBFBasis)
    with pytest.raises(KeyError, match="valid: mlp, polynomial, rbf"):
        BASES["fourier"]


def test_network_blocks_and_gradients():
    n = 2
    basis = PolynomialBasis(4, 2)
    critic = Critic(basis, n, inputs=("z", "z_delayed"), batch_size=3, seed=5)
    assert gamma_columns(("z", "z_delayed"), n) == [0, 1, 4, 5]
    G = torch.randn(3, 4 * n, requires_grad=True)
    v = critic.value(G)
    (auto,) = torch.autograd.grad(v.sum(), G)
    assert torch.allclose(critic.grad(G), auto, rtol=1e-12, atol=1e-13)
    assert torch.allclose(critic.grad_z(G), auto[:, :n], rtol=1e-12, atol=1e-13)
    # robot i's initial weights depend only on seed + i
    single = Critic(basis, n, inputs=("z", "z_delayed"), batch_size=1, seed=7)
    assert torch.equal(critic.weight[2], single.weight[0])
    with pytest.raises(ValueError, match="must include 'z'"):
        Actor(PolynomialBasis(2, 2), n, inputs=("xd",))
    with pytest.raises(ValueError, match="unknown Gamma block"):
        Actor(PolynomialBasis(2, 2), n, inputs=("z", "y"))
    with pytest.raises(ValueError, match="basis takes 3 inputs"):
        Actor(PolynomialBasis(3, 2), n, inputs=("z",))
