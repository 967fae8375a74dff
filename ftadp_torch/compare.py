"""Compare controllers on the same plant: ``ftadp-compare [options] [overrides]``.

Runs ``ftadp-train -m experiment=compare`` (the controllers x seeds of
``conf/experiment/compare.yaml``, or those given; ``--experiment compare_tracking``: the
same on the default run's weights) into one sweep directory, then writes
``comparison.md`` and ``comparison.csv`` (each metric as mean +- std over seeds, one row
per controller, among them the realised cost of (8) under the ADP's weights and the
optimality gap ``(cost - J*) / J*`` against the numerical optimum of each seed's initial
state) and ``comparison.png`` (the tracking-error norm over time, mean over seeds
with the min-max band, and the tail RMS per controller).  ``--table-only`` redoes the
table and plot of an existing sweep.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from .config import int_at_least
from .sweep import tabulate, to_csv, to_markdown

METRICS = (
    "rms_error_tail",
    "max_error_tail",
    "settling_time.0.05",
    "settling_time.0.01",
    "control_energy",
    "max_abs_u",
    "cost",
    "optimality_gap",
    "ms_per_step",
)


def run_sweep(
    out: Path,
    controllers: str | None,
    seeds: str | None,
    jobs: int,
    extra: list[str],
    experiment: str = "compare",
):
    cmd = [sys.executable, "-m", "ftadp_torch.cli", "-m", f"experiment={experiment}"]
    if controllers:
        cmd.append(f"controller={controllers}")
    if seeds:
        cmd.append(f"trainer.seed={seeds}")
    if jobs > 1:
        cmd += ["hydra/launcher=joblib", f"hydra.launcher.n_jobs={jobs}"]
    cmd += [f"hydra.sweep.dir={out}", "trainer.progress=false", *extra]
    print("running:", " ".join(cmd), file=sys.stderr)
    rc = subprocess.call(cmd)
    if rc != 0:
        raise SystemExit(f"the sweep failed with exit status {rc}")


def _curves(sweep: Path) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """``controller -> [(t [K], mean error norm over the job's robots [K])]``."""
    out: dict[str, list] = {}
    for traj in sorted(sweep.rglob("trajectory.npz")):
        ov_file = traj.parent / ".hydra" / "overrides.yaml"
        ov = yaml.safe_load(ov_file.read_text()) if ov_file.exists() else []
        name = dict(o.split("=", 1) for o in ov if "=" in o).get("controller", "default")
        d = np.load(traj)
        out.setdefault(name, []).append((d["t"], np.nanmean(d["err"], axis=1)))
    return out


def plot(sweep: Path, rows, path: Path) -> None:
    from .plots import comparison_figure

    comparison_figure(_curves(sweep), rows).savefig(path, dpi=110)


def write(sweep: Path, metrics=None) -> str:
    """Table (md, csv) and plot of a comparison sweep; returns the markdown.  ``metrics``:
    ``metrics.json`` keys (each must be in some job); ``None``: those of :data:`METRICS`
    the jobs have (``optimality_gap`` only where the optimum was computed)."""
    if metrics is None:
        from .sweep import _number_keys, collect

        known = {k for _, m in collect(sweep) for k in _number_keys(m)}
        metrics = tuple(k for k in METRICS if k in known)
    # (the plot's right panel is the tail RMS, whichever metrics the table shows)
    rows = tabulate(sweep, tuple(dict.fromkeys((*metrics, "rms_error_tail"))), ["controller"])
    md = to_markdown(rows, metrics)
    (sweep / "comparison.md").write_text(md)
    to_csv(rows, sweep / "comparison.csv", metrics)
    plot(sweep, rows, sweep / "comparison.png")
    return md


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("overrides", nargs="*", help="Hydra overrides for every job")
    p.add_argument(
        "--out", type=Path, default=None, help="the sweep directory (default runs/compare/<time>)"
    )
    p.add_argument(
        "--controllers", default=None, help="e.g. ftadp,pi,lqr (default: the experiment's seven)"
    )
    p.add_argument("--seeds", default=None, help="e.g. 0,1,2 (default: the experiment's)")
    p.add_argument(
        "--jobs", type=int_at_least(1), default=1, help="parallel jobs (joblib launcher)"
    )
    p.add_argument(
        "--experiment",
        default="compare",
        help="the sweep's experiment: compare (the paper's weights) or compare_tracking "
        "(the default run's)",
    )
    p.add_argument("--table-only", action="store_true", help="only tabulate an existing sweep")
    p.add_argument(
        "--metrics",
        nargs="+",
        default=None,
        help="metrics.json keys (dotted for nested); default: those of METRICS the jobs have",
    )
    a = p.parse_args(argv)
    if a.out is None:
        if a.table_only:
            p.error("--table-only needs --out")
        a.out = Path("runs/compare") / time.strftime("%Y-%m-%d_%H-%M-%S")
    out = a.out.resolve()
    if not a.table_only:
        run_sweep(out, a.controllers, a.seeds, a.jobs, a.overrides, a.experiment)
    try:
        md = write(out, None if a.metrics is None else tuple(a.metrics))
    except (FileNotFoundError, ValueError) as e:
        p.error(str(e))
    print(md, end="")
    print(f"wrote {out / 'comparison.md'}, comparison.csv and comparison.png")


if __name__ == "__main__":
    main()
