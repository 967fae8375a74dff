"""The checks of :class:`~ftadp_torch.controller.FTADPController`'s arguments: each bad
value raises a ``ValueError`` that names the argument and its valid range (the config
layer turns it into a one-line error naming the key)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from .systems.base import as_matrix


def check_scalars(n: int, ref_dim: int, eps, b, mode, dt, window) -> int:
    """The shape of the reference, ``eps > 0``, ``1/2 < b <= 1``, the mode, ``dt > 0``
    and the window ``T`` a positive multiple of ``dt``; returns ``T / dt``."""
    if ref_dim != n:
        raise ValueError(f"reference has {ref_dim} states, the plant {n}")
    if not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps}")
    if not 0.5 < b <= 1.0:
        raise ValueError(f"b must be in (1/2, 1], got {b}")
    if mode not in ("sliding", "sampled"):
        raise ValueError(f"mode must be 'sliding' or 'sampled', got {mode!r}")
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    steps = round(window / dt)
    if steps < 1 or abs(steps * dt - window) > 1e-9 * max(1.0, window):
        raise ValueError(f"window T={window} must be a positive multiple of dt={dt} (s)")
    return steps


def check_l1(l1, n: int) -> Tensor:
    """``l1 >= 0``, a scalar or one gain per state; ``[n]`` float64."""
    l1_t = torch.as_tensor(l1, dtype=torch.float64).reshape(-1)
    if l1_t.numel() not in (1, n) or not bool((l1_t >= 0).all() and torch.isfinite(l1_t).all()):
        raise ValueError(f"l1 must be >= 0, a scalar or one value per state ({n}), got {l1}")
    return l1_t.expand(n).clone()


def check_weights(
    Q: float | Sequence, Q_delay: float | Sequence, R: float | Sequence, n: int, m: int
) -> tuple[Tensor, Tensor, Tensor]:
    """``(Q1 [n, n], Q2 [n, n], R [m, m])`` of (8)-(9): Q1 and Q2 symmetric positive
    semidefinite, R diagonal and positive (the closed form of (9) is per input)."""
    R_m = as_matrix(R, m, m, "R")
    if not torch.equal(R_m, torch.diag(torch.diagonal(R_m))) or bool(
        (torch.diagonal(R_m) <= 0).any()
    ):
        raise ValueError(
            "R must be diagonal with positive entries (the closed form of (9) is per "
            f"input), got {R_m.tolist()}"
        )
    Q1, Q2 = as_matrix(Q, n, n, "Q"), as_matrix(Q_delay, n, n, "Q_delay")
    for name, M_ in (("Q", Q1), ("Q_delay", Q2)):
        if not torch.allclose(M_, M_.T) or float(torch.linalg.eigvalsh(M_).min()) < -1e-12:
            raise ValueError(f"{name} must be symmetric positive semidefinite, got {M_.tolist()}")
    return Q1, Q2, R_m


def check_options(delay_estimate, n_lkf, Q3, actor_leak_target) -> None:
    """``t1hat >= 0``, ``n_lkf`` an integer ``>= 1``, ``Q3 >= 0``, the leak's target."""
    if not delay_estimate >= 0 or math.isinf(delay_estimate):  # (NaN fails the first)
        raise ValueError(f"delay_estimate must be a finite number >= 0, got {delay_estimate}")
    if isinstance(n_lkf, bool) or int(n_lkf) != n_lkf or n_lkf < 1:
        raise ValueError(f"n_lkf must be an integer >= 1, got {n_lkf}")
    if not float(Q3) >= 0:
        raise ValueError(f"Q3 must be >= 0, got {Q3}")
    if actor_leak_target not in ("zero", "critic"):
        raise ValueError(f"actor_leak_target must be 'zero' or 'critic', got {actor_leak_target!r}")


def check_ft_value(ft_value: bool, replay_size: int, probing, probing_correction: bool) -> None:
    """``ft_value=True`` (the finite-time value in the critic's) is implemented without
    replay and without the probing correction; either is refused by name."""
    if not ft_value:
        return
    if replay_size:
        raise ValueError(
            "ft_value (true) is not implemented with replay (the stack's targets hold no "
            "finite-time value); set replay_size=0"
        )
    if probing is not None and probing.amplitude > 0 and probing_correction:
        raise ValueError(
            "ft_value (true) is not implemented with the probing correction (its regressor "
            "has no finite-time term); set probing_correction=False or probing off"
        )
