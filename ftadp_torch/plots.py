"""Figures of a run, after the paper's Figs. 3-7, and ``ftadp-plot RUN_DIR`` to redraw them."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def subplots(*args, figsize=(7, 3), **kwargs):
    """``(Figure, axes)`` through matplotlib's object-oriented API: no pyplot, no backend
    switch (a notebook's backend is left alone) and no figure registry to close; a
    figure is freed when its last reference goes."""
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)  # (its renderer keeps the last drawing: figure_image)
    return fig, fig.subplots(*args, **kwargs)


def figure_image(fig: Figure) -> np.ndarray:
    """The figure's pixels as last drawn (by ``savefig``; drawn now if never), ``[H, W, 3]``
    uint8: what TensorBoard's ``add_figure`` would draw again."""
    canvas = fig.canvas
    if not isinstance(canvas, FigureCanvasAgg) or getattr(canvas, "renderer", None) is None:
        canvas = FigureCanvasAgg(fig)
        canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def desired_path(t: np.ndarray, xd: np.ndarray, phi0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Integrate the desired speeds ``[v_d, omega_d]`` into a path (X, Y), trapezoid rule."""
    dt = np.diff(t)
    phi = phi0 + np.concatenate([[0.0], np.cumsum(0.5 * (xd[1:, 1] + xd[:-1, 1]) * dt)])
    vx, vy = xd[:, 0] * np.cos(phi), xd[:, 0] * np.sin(phi)
    X = np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * dt)])
    Y = np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * dt)])
    return X, Y


def make_figures(traj: dict, names, units, eps: float | None = None) -> dict:
    t, x, xd, u = traj["t"], traj["x"], traj["xd"], traj["u"]
    n = xd.shape[1]
    names, units = [str(s) for s in names], [str(s) for s in units]
    figs = {}
    R = x.shape[1]

    fig, axes = subplots(n, 1, figsize=(7, 2.4 * n), sharex=True, squeeze=False)
    for i in range(n):
        ax = axes[i, 0]
        labels = [names[i]] if R == 1 else [f"robot {r}" for r in range(R)]
        if R > 5:  # one entry for the batch, so that the legend fits
            labels = [f"{R} robots"] + [None] * (R - 1)
        for r in range(R):
            ax.plot(t, x[:, r, i], lw=1.2, label=labels[r])
        ax.plot(t, xd[:, i], "k--", lw=1.0, label=f"{names[i]}_d")
        ax.set_ylabel(f"{names[i]} [{units[i]}]")
        ax.legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle("Fig. 3 - states and references")
    figs["fig3_states"] = fig

    fig, ax = subplots(figsize=(7, 3))
    for i in range(n):
        ax.plot(t, x[:, 0, i] - xd[:, i], label=f"z_{names[i]} [{units[i]}]")
    ax.plot(t, traj["err"].mean(axis=1), "k", lw=0.8, label="|z| (batch mean)")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tracking error")
    ax.legend(fontsize=8)
    ax.set_title("Fig. 4 - tracking errors")
    figs["fig4_errors"] = fig

    for key, title, name in (
        ("w_a", "Fig. 5 - actor weights", "fig5_actor"),
        ("w_c", "Fig. 6 - critic weights", "fig6_critic"),
    ):
        if key not in traj or traj[key].shape[-1] == 0:
            continue  # a controller that does not learn
        fig, ax = subplots(figsize=(7, 3))
        w = traj[key][:, 0]
        ax.plot(t, w, lw=1.0)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"{key} (robot 0)")
        ax.set_title(title)
        figs[name] = fig

    if "X" in names and "Y" in names:
        iX, iY = names.index("X"), names.index("Y")
        fig, ax = subplots(figsize=(5, 5))
        Xd, Yd = desired_path(t, xd)
        ax.plot(Xd, Yd, "k--", label="desired")
        for r in range(R):
            ax.plot(x[:, r, iX], x[:, r, iY], lw=1.2, label=f"robot {r}")
        ax.set_xlabel("X [m]")
        ax.set_ylabel("Y [m]")
        ax.axis("equal")
        ax.legend(fontsize=8)
        ax.set_title("Fig. 7 - position")
        figs["fig7_path"] = fig

    fig, ax = subplots(figsize=(7, 3))
    for j in range(u.shape[2]):
        ax.plot(t, u[:, 0, j], lw=1.0, label=f"u{j + 1}")
    if eps is not None:
        for s in (-1, 1):
            ax.axhline(s * eps, color="r", ls=":", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("u (robot 0)")
    ax.legend(fontsize=8)
    ax.set_title("control input and its bound")
    figs["control"] = fig
    for f in figs.values():
        f.tight_layout()
    return figs


def comparison_figure(curves: dict, rows):
    """The comparison of controllers (``ftadp-compare``): the tracking-error norm over
    time (mean over seeds, min-max band) and the tail RMS per controller (mean +- std).
    ``curves``: ``name -> [(t [K], |z| [K])]`` per job; ``rows``: from
    :func:`ftadp_torch.sweep.tabulate` grouped by ``controller``."""
    fig, (ax, bx) = subplots(1, 2, figsize=(12, 4), gridspec_kw={"width_ratios": [2, 1]})
    for name, runs in sorted(curves.items()):
        k = min(len(t) for t, _ in runs)
        t = runs[0][0][:k]
        e = np.stack([r[1][:k] for r in runs])
        (line,) = ax.semilogy(t, e.mean(0), lw=1.2, label=name)
        ax.fill_between(t, e.min(0), e.max(0), color=line.get_color(), alpha=0.2, lw=0)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|z| (mean over seeds, min-max band)")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", lw=0.3)
    names = [str(s.get("controller", "-")) for s, _, _ in rows]
    mu = [st["rms_error_tail"][0] for _, _, st in rows]
    sd = [st["rms_error_tail"][1] for _, _, st in rows]
    bx.bar(range(len(names)), mu, yerr=sd, color="C0", capsize=3)
    bx.set_yscale("log")
    bx.set_xticks(range(len(names)), names, rotation=35, ha="right", fontsize=8)
    bx.set_ylabel("tail RMS of |z| (mean +- std)")
    fig.suptitle("controllers on the delayed WMR")
    fig.tight_layout()
    return fig


def policy_panel(
    ax,
    cost: list,
    move: list,
    optimum: float | None,
    noise: list | None = None,
    cost_x0: list | None = None,
    tail: float | None = None,
) -> None:
    """Policy iteration's curves on ``ax``: ``cost[k]`` (``policy_cost``, ``None`` for a
    diverged policy: left out) against the policy's index, where given ``cost_x0[k]``
    (``policy_cost_x0``, from ``trainer.x0`` itself), ``J*`` as a line where given,
    and on a twin log axis ``move[k - 1]`` (``policy_move``), the move that made policy
    ``k``, and where given its greedy step's standard error ``noise[k - 1]``
    (``policy_move_noise``); ``tail``, the last policy's tail RMS of ``|z|``
    (``policy_rms_error_tail[_x0][-1]``), in the title."""
    k = [i for i, v in enumerate(cost) if v is not None]
    ax.plot(k, [cost[i] for i in k], "o-", color="C0", ms=4, label="policy_cost")
    k0 = [i for i, v in enumerate(cost_x0 or []) if v is not None]
    if k0:
        ax.plot(k0, [cost_x0[i] for i in k0], "d-", color="C1", ms=4, label="policy_cost_x0")
    if optimum is not None:
        ax.axhline(optimum, color="C2", ls="--", lw=1.0, label="J*")
    ax.set_xlabel("policy (improvements)")
    ax.set_ylabel("cost (8) from x0, policy alone")
    ax.legend(fontsize=8, loc="upper left")
    steps = [(i + 1, v) for i, v in enumerate(move) if v is not None and v > 0]
    if steps:
        tx = ax.twinx()
        tx.semilogy(*zip(*steps), "s:", color="C3", ms=3, label="policy_move")
        errs = [(i + 1, v) for i, v in enumerate(noise or []) if v is not None and v > 0]
        if errs:
            tx.semilogy(*zip(*errs), "v--", color="C7", ms=3, label="its standard error")
        tx.set_ylabel("policy_move |w_k - w_{k-1}| / |w_{k-1}|", color="C3")
        tx.legend(fontsize=8, loc="upper right")
    title = "policy iteration"
    if tail is not None:
        title += f" (last policy's tail RMS of |z|: {tail:.3g})"
    ax.set_title(title, fontsize=9)


def last_tail(metrics: dict) -> float | None:
    """The last policy's tail RMS of ``|z|`` from ``trainer.x0`` (``_x0`` where the robots
    start spread about it), ``None`` where not measured or diverged."""
    tails = metrics.get("policy_rms_error_tail_x0") or metrics.get("policy_rms_error_tail")
    return tails[-1] if tails else None


def learning_figure(metrics: dict):
    """The measures of learning of a run (``metrics.json``): the final critic's value
    ``L_hat / kappa`` against the Monte Carlo cost-to-go of its frozen policy at the
    check's initial states (on the diagonal where the critic knows its policy's value),
    and the realised cost against ``J_class`` and ``J*`` (where computed) with the gaps;
    with policy iteration (``policy_cost``) a third panel: each policy's cost from ``x0``
    (the run's ``J*`` beside it, the same start; ``policy_cost_x0`` from ``trainer.x0``
    where the robots start spread about it) and each improvement's ``policy_move``.
    None without a value check."""
    vc = metrics.get("value_check")
    if not vc:
        return None
    pc = metrics.get("policy_cost")
    fig, axes = subplots(1, 3 if pc else 2, figsize=(15 if pc else 10, 4))
    ax, bx = axes[:2]
    if pc:
        policy_panel(
            axes[2],
            pc,
            metrics.get("policy_move") or [],
            metrics.get("optimal_cost"),
            metrics.get("policy_move_noise"),
            metrics.get("policy_cost_x0"),
            last_tail(metrics),
        )
    pairs = [(a, b) for a, b in zip(vc["monte_carlo_value"], vc["critic_value"])
             if a is not None and b is not None]  # fmt: skip
    if pairs:
        mc, cv = np.array(pairs).T
        ax.plot(mc, cv, "o", ms=5, label="samples")
        lo, hi = min(mc.min(), cv.min()), max(mc.max(), cv.max())
        ax.plot([lo, hi], [lo, hi], "k--", lw=1.0, label="L_hat / kappa = V_mc")
        ax.legend(fontsize=8)
    err = metrics.get("value_error")
    ax.set_title(f"value_error = {err:.3g}" if err is not None else "value_error: n/a")
    ax.set_xlabel("Monte Carlo cost-to-go of the frozen policy")
    ax.set_ylabel("critic L_hat / kappa")
    bars = [
        ("cost", metrics.get("cost"), "C0"),
        ("J_class", metrics.get("class_optimum"), "C1"),
        ("J*", metrics.get("optimal_cost"), "C2"),
    ]
    bars = [(k, v, c) for k, v, c in bars if v is not None]
    bx.bar([k for k, _, _ in bars], [v for _, v, _ in bars], color=[c for _, _, c in bars])
    finite = [v for _, v, _ in bars if np.isfinite(v) and v > 0]
    if finite:  # room above the bars for the text
        bx.set_ylim(0, 1.4 * max(finite))
    lines = []
    keys = (
        "optimality_gap",
        "class_gap",
        "actor_critic_gap",
        "greedy_gap",
        "greedy_gap_noise",
        "critic_drift",
        "actor_drift",
    )
    for key in keys:
        v = metrics.get(key)
        if v is not None:
            lines.append(f"{key} = {v:.3g}")
    bx.set_title("; ".join(lines[:2]), fontsize=9)
    bx.text(0.02, 0.95, "\n".join(lines[2:]), transform=bx.transAxes, va="top", fontsize=8)
    bx.set_ylabel("discounted cost (8)")
    fig.tight_layout()
    return fig


def save_figures(
    run_dir: Path | str, traj: dict, names, units, eps=None, metrics: dict | None = None
) -> dict:
    """The run's figures into ``run_dir/figures``: the paper's Figs. 3-7 and the input
    from the trajectory, and ``learning`` (:func:`learning_figure`) from its metrics."""
    out = Path(run_dir) / "figures"
    out.mkdir(parents=True, exist_ok=True)
    figs = make_figures(traj, names, units, eps)
    learn = learning_figure(metrics) if metrics else None
    if learn is not None:
        figs["learning"] = learn
    for name, fig in figs.items():
        fig.savefig(out / f"{name}.png", dpi=110)
    return figs


def main(argv=None) -> None:
    """``ftadp-plot RUN_DIR``: redraw a run's figures from its trajectory file."""
    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("run_dir", type=Path)
    a = p.parse_args(argv)
    path = a.run_dir / "trajectory.npz"
    if not path.exists():
        p.error(f"{path} not found")
    data = dict(np.load(path))
    import json

    eps, metrics = None, None
    if (a.run_dir / "metrics.json").exists():
        metrics = json.loads((a.run_dir / "metrics.json").read_text())
        eps = metrics.get("eps")
    figs = save_figures(a.run_dir, data, data["state_names"], data["state_units"], eps, metrics)
    print(f"wrote {len(figs)} figures to {a.run_dir / 'figures'}")


if __name__ == "__main__":
    main()
