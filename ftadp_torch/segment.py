r"""The realised cost along a straight line of actor weights: where a learning law's
direction leads.

For a run config, initial actor weights ``w_0`` (the config's ``controller.actor_init``)
and a target ``w_1``, the realised cost (8)-(9) of the control (62) with the actor's
weights held at

.. math:: w(s) = w_0 + s\,(w_1 - w_0), \qquad s \in \text{fractions},

each ``s`` one robot of a batch on the run's fused or compiled loop, learning off
(:class:`~ftadp_torch.class_optimum.Population`, the evaluator of the class search).

Two uses.  With ``w_1`` the weights of a critic learned for the policy ``w_0`` (a
run with the actor frozen, ``controller.learn_actor=false``), the line is the direction of
one step of policy iteration, the step that the actor law (68) takes in small pieces
(it moves ``w_a`` towards ``w_c``): the least cost on it for small ``s`` is what a
conservative improvement from ``w_0`` can reach (Kakade and Langford 2002).  With
``w_1`` the class optimum (``ftadp-class-optimum``), the line shows whether the class's
best policy is reached from ``w_0`` by a monotone descent.

``ftadp-segment --to FILE --fractions 0,0.001,0.01 [-- overrides]`` prints one JSON line
per fraction; ``FILE`` is a run's ``metrics.json`` (robot 0's ``critic_weights``, or
``actor_weights`` with ``--weights actor``), a ``class_optimum.json`` (its ``weights``) or
a JSON list.  An extension beyond the paper.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch
from omegaconf import DictConfig

from .config import ConfigError


def segment(
    cfg: DictConfig,
    w_to: list[float] | torch.Tensor,
    fractions: list[float],
    w_from: list[float] | torch.Tensor | None = None,
    x0: list | None = None,
) -> list[float]:
    """The cost of ``w_from + s (w_to - w_from)`` for each ``s`` of ``fractions``, one
    robot each, on the (validated) run config ``cfg`` from ``x0`` (default
    ``trainer.x0``); ``w_from`` defaults to the config's initial actor weights.  Costs in
    the units of (8)-(9); a diverged robot's is ``inf``."""
    from .class_optimum import Population

    s = [float(v) for v in fractions]
    if not s or not all(math.isfinite(v) for v in s):
        raise ConfigError("fractions", fractions, "must be one or more finite numbers")
    pop = Population(cfg, len(s), x0)
    w0 = pop.initial_weights
    l = w0.numel()  # noqa: E741
    ends = []
    for name, w in (("w_to", w_to), ("w_from", w_from)):
        if w is None:
            ends.append(w0)
            continue
        t = torch.as_tensor(w, dtype=w0.dtype).to(w0.device).reshape(-1)
        if t.numel() != l:
            raise ConfigError(name, f"{t.numel()} weights", f"must have the actor's {l}")
        ends.append(t)
    w1, wf = ends
    S = torch.tensor(s, dtype=w0.dtype, device=w0.device)[:, None]
    return pop.costs(wf + S * (w1 - wf)).tolist()


def read_weights(path: str, which: str = "critic") -> list[float]:
    """Weights from a run's ``metrics.json`` (robot 0's ``{which}_weights``), a
    ``class_optimum.json`` (``weights``) or a JSON list of numbers."""
    p = Path(path)
    if p.is_dir():
        p = p / "metrics.json"
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError("--to", path, f"must be a readable JSON file ({e})") from None
    if isinstance(data, dict):
        key = "weights" if "weights" in data else f"{which}_weights"
        if key not in data:
            raise ConfigError("--to", path, f"has no {key!r}")
        data = data[key]
        if data and isinstance(data[0], list):
            data = data[0]
    if not (isinstance(data, list) and data and all(isinstance(v, int | float) for v in data)):
        raise ConfigError("--to", path, "must hold a list of weights")
    return [float(v) for v in data]


def main(argv: list[str] | None = None) -> None:
    """``ftadp-segment``: the costs along the line, one JSON line per fraction."""
    ap = argparse.ArgumentParser(
        prog="ftadp-segment",
        description="The realised cost along the line from the config's initial actor "
        "weights to the weights of FILE (ftadp_torch.segment).",
    )
    ap.add_argument("--to", required=True, help="metrics.json, class_optimum.json or a list")
    ap.add_argument("--fractions", required=True, help="comma-separated s, e.g. 0,0.01,0.1,1")
    ap.add_argument("--weights", choices=("critic", "actor"), default="critic")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides of the run config")
    args = ap.parse_args(argv)
    from hydra import compose, initialize_config_module
    from hydra.errors import HydraException

    from .config import validate

    try:
        try:
            fractions = [float(v) for v in args.fractions.split(",")]
        except ValueError:
            raise ConfigError("--fractions", args.fractions, "must be numbers") from None
        w_to = read_weights(args.to, args.weights)
        with initialize_config_module("ftadp_torch.conf", version_base="1.3"):
            cfg = validate(compose("config", overrides=["logger=none", *args.overrides]))
        costs = segment(cfg, w_to, fractions)
    except (ConfigError, HydraException) as e:
        print(str(e).splitlines()[0], file=sys.stderr)
        raise SystemExit(2) from None
    for s, c in zip(fractions, costs, strict=True):
        print(json.dumps({"fraction": s, "cost": c if math.isfinite(c) else None}))


if __name__ == "__main__":
    main()
