"""The base of every plant: a batched nonlinear system with a constant state delay, eq. (1)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from ..ops import math_of  # noqa: F401  (re-exported for the plants)


class DelaySystem(nn.Module):
    r"""A batched delay differential equation, the plant of eq. (1):

    .. math:: x'(t) = f(t, x(t), x(t - t_1), u(t))

    Shapes: the integrated state ``x`` is ``[B, N]`` with the ``state_dim = n`` controlled
    states first (what a controller sees, ``output(x)``, ``[B, n]``) and ``N - n`` auxiliary
    physical states after them (heading, position, wheel angles, ...), which the plant
    integrates but does not expose.  Only the controlled states are delayed:
    ``x_delayed`` is ``[B, n]``.  The input ``u`` is ``[B, m]``.

    A subclass sets ``state_names``/``state_units`` (length ``N``) and implements
    :meth:`f`; plants with an input-affine structure also implement
    :meth:`input_matrix` (``g(t, x)`` of eq. (1), ``[B, n, m]``) so that a controller can
    use them as its nominal model.  A plant whose :meth:`f` reads forms derived from its
    buffers (folded matrices, Python numbers for :meth:`f_rows`) makes them in
    :meth:`_fold`, calls it at the end of its ``__init__``, and the base class calls it
    again after every move or cast (``to``, ``double``, ...) and every
    ``load_state_dict``: one rule for the ways the library changes a plant's buffers.
    A buffer changed in place by hand (``plant.A[0, 0] = ...``) is not seen: call
    ``plant._fold()`` after it, or build the plant with the new values.

    Parameters
    ----------
    state_dim: n, the number of controlled (and delayed) states.
    input_dim: m, the number of inputs.
    delay: t1 >= 0 in seconds, the true state delay, known to the plant only.
    aux_dim: N - n, the number of extra integrated states (default 0).
    """

    state_names: tuple[str, ...] = ()
    state_units: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    input_units: tuple[str, ...] = ()

    def __init__(self, state_dim: int, input_dim: int, delay: float = 0.0, aux_dim: int = 0):
        super().__init__()
        if int(state_dim) < 1:
            raise ValueError(f"state_dim must be >= 1, got {state_dim}")
        if int(input_dim) < 1:
            raise ValueError(f"input_dim must be >= 1, got {input_dim}")
        if int(aux_dim) < 0:
            raise ValueError(f"aux_dim must be >= 0, got {aux_dim}")
        delay = float(delay)
        if not math.isfinite(delay) or delay < 0:
            raise ValueError(f"delay must be a finite number >= 0 (seconds), got {delay}")
        self.state_dim = int(state_dim)
        self.input_dim = int(input_dim)
        self.aux_dim = int(aux_dim)
        self.delay = delay
        if not self.state_names:
            self.state_names = tuple(f"x{i + 1}" for i in range(self.integrated_dim))
        if not self.state_units:
            self.state_units = ("",) * self.integrated_dim
        if not self.input_names:
            self.input_names = tuple(f"u{i + 1}" for i in range(self.input_dim))
        if not self.input_units:
            self.input_units = ("",) * self.input_dim
        self.register_load_state_dict_post_hook(_fold_after_load)

    def _fold(self) -> None:
        """Make the forms that :meth:`f` reads from the buffers (none here); see the class
        docstring for when it runs."""

    def _apply(self, fn, recurse=True):
        out = super()._apply(fn, recurse)
        self._fold()  # the derived forms of the moved or cast buffers
        return out

    @property
    def integrated_dim(self) -> int:
        """N = n + aux_dim, the width of the integrated state."""
        return self.state_dim + self.aux_dim

    def f(self, t: float, x: Tensor, x_delayed: Tensor, u: Tensor) -> Tensor:
        """Right-hand side ``x'`` of eq. (1): ``[B, N]`` from ``x [B, N]``,
        ``x_delayed [B, n]`` (the controlled states at ``t - delay``), ``u [B, m]``."""
        raise NotImplementedError

    def f_rows(self, t: float | Tensor, x: Sequence, x_delayed: Sequence, u: Sequence) -> list:
        """:meth:`f` on rows: each state, delayed state and input one element (a tensor of
        the robots' values ``[B]``, or a CasADi symbol), the ``N`` rates back as a list in
        the order and units of :meth:`f`'s columns.  The elementwise functions come from
        :func:`math_of`, so the one expression serves torch and the numerical optimum
        (:mod:`ftadp_torch.optimum`).  A plant without it cannot be given to the optimum."""
        raise NotImplementedError(f"{type(self).__name__} does not define f_rows")

    def input_matrix(self, t: float, x: Tensor) -> Tensor:
        """``g(t, x)`` of eq. (1), ``[B, n, m]``, for input-affine plants; ``x`` is ``[B, n]``."""
        raise NotImplementedError(f"{type(self).__name__} does not define an input matrix")

    #: whether :meth:`input_matrix` is independent of t and x (a controller may cache it)
    constant_input_matrix: bool = False

    def output(self, x: Tensor) -> Tensor:
        """The controlled states ``[B, n]`` of an integrated state ``[B, N]``."""
        return x[..., : self.state_dim]

    def initial_aux(self, batch: int, dtype: torch.dtype, device: torch.device) -> Tensor:
        """Initial auxiliary states ``[B, N - n]`` (zeros unless a plant says otherwise)."""
        return torch.zeros(batch, self.aux_dim, dtype=dtype, device=device)

    def zero_input(self, batch: int, dtype: torch.dtype, device: torch.device) -> Tensor:
        return torch.zeros(batch, self.input_dim, dtype=dtype, device=device)

    def extra_repr(self) -> str:
        n, m, N = self.state_dim, self.input_dim, self.integrated_dim
        return f"n={n}, m={m}, N={N}, delay={self.delay}"


def _fold_after_load(plant: DelaySystem, incompatible_keys) -> None:
    """``load_state_dict``'s post-hook: the derived forms of the loaded buffers."""
    plant._fold()


def as_matrix(value: float | Sequence | Tensor, rows: int, cols: int, name: str) -> Tensor:
    """A ``[rows, cols]`` float64 tensor from a scalar (times identity, square only), a
    flat list of the diagonal, or a nested list; a wrong shape raises ``ValueError``
    naming ``name``."""
    t = torch.as_tensor(value, dtype=torch.float64)
    if t.ndim == 0:
        if rows != cols:
            raise ValueError(f"{name}: a scalar needs a square matrix, got {rows}x{cols}")
        return t * torch.eye(rows, dtype=torch.float64)
    if t.ndim == 1 and rows == cols and t.numel() == rows and not (rows == 1 and cols == 1):
        return torch.diag(t)
    if t.ndim == 1 and t.numel() == rows * cols:
        return t.reshape(rows, cols)
    if tuple(t.shape) != (rows, cols):
        raise ValueError(f"{name} must be {rows}x{cols}, got shape {list(t.shape)}")
    return t


def small_matmul(a: Tensor, b: Tensor, dim: int = -1) -> Tensor:
    """``a @ b`` for a small constant ``b [k, j]``: ``a [..., k] -> [..., j]`` (``dim=-1``),
    or on robots-innermost rows ``a [k, B] -> b^T a [j, B]`` (``dim=0``).  Under
    :func:`torch.compile`, with ``k <= 8``, it is the unrolled sum ``sum_i a_i b[i]``:
    pointwise work that the compiler fuses with its neighbours (an external matmul kernel
    per tiny product dominates a compiled step); otherwise the matmul itself."""
    k = b.shape[0]
    if dim not in (-1, 0):
        raise ValueError(f"dim must be -1 ([..., k]) or 0 ([k, B]), got {dim}")
    if torch.compiler.is_compiling() and k <= 8:
        if dim == 0:
            out = a[0:1] * b[0].unsqueeze(-1)
            for i in range(1, k):
                out = out + a[i : i + 1] * b[i].unsqueeze(-1)
            return out
        out = a[..., 0:1] * b[0]
        for i in range(1, k):
            out = out + a[..., i : i + 1] * b[i]
        return out
    return b.T @ a if dim == 0 else a @ b


def rowsum(terms: Sequence[Tensor]) -> Tensor | float:
    """``terms[0] + terms[1] + ...`` (``0.0`` for none): a sum over rows ``[B]`` that the
    compiler fuses into one pointwise loop over the robots (a reduction over an ``[l, B]``
    tensor makes it write and re-read the whole tensor).  The robots-innermost form of a
    sum over a small axis (the rows step, :func:`linear_rows`)."""
    out: Tensor | float = 0.0
    for i, q in enumerate(terms):
        out = q if i == 0 else out + q
    return out


def linear_rows(a: Sequence[Tensor], b) -> list[Tensor]:
    """``b^T a`` on rows: ``out_j = sum_i a_i b[i][j]`` for ``a``, ``k`` rows ``[B]``, and a
    small ``b [k, j]`` (numbers, or a tensor whose entries the graph reads); ``j`` rows."""
    return [rowsum([a[i] * b[i][j] for i in range(len(a))]) for j in range(len(b[0]))]  # type: ignore[misc]
