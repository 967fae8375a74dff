r"""Activation bases ``phi : R^d -> R^l`` of the critic and actor, eq. (44), with their
Jacobians ``d phi / d Gamma`` (``[B, l, d]``) used by the control (62) and the law (68)."""

from __future__ import annotations

from .base import BASES, Basis
from .mlp import MLPBasis
from .polynomial import PolynomialBasis
from .rbf import RBFBasis

__all__ = ["BASES", "Basis", "MLPBasis", "PolynomialBasis", "RBFBasis", "make_basis"]


def make_basis(name: str, in_features: int, **kwargs) -> Basis:
    """A basis from the registry by name."""
    return BASES[name](in_features, **kwargs)
