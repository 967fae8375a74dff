"""Tabulate a sweep: ``ftadp-table SWEEP_DIR`` reads every ``*/metrics.json`` below it,
groups the jobs by their overrides (the seed left out) and writes the mean +- std of each
metric per setting as markdown and CSV."""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections import defaultdict
from pathlib import Path

import yaml

DEFAULT_METRICS = (
    "rms_error_tail",
    "max_error_tail",
    "settling_time.0.05",
    "control_energy",
    "max_abs_u",
    "steps_per_s",
)
IGNORED = ("trainer.seed", "hydra.", "trainer.progress", "logger")


def _get(m: dict, key: str):
    if key in m:
        return m[key]
    head, _, tail = key.partition(".")
    if head in m and isinstance(m[head], dict):
        return m[head].get(tail)
    return None


def _number_keys(m: dict) -> list[str]:
    """The keys of a ``metrics.json`` that hold a number (or ``null``: a settling time
    never reached), nested ones dotted (``settling_time.0.05``)."""
    keys = []
    for k, v in m.items():
        if isinstance(v, dict):
            keys += [f"{k}.{s}" for s, w in v.items() if w is None or _is_number(w)]
        elif v is None or _is_number(v):
            keys.append(k)
    return keys


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def collect(sweep_dir: Path) -> list[tuple[dict, dict]]:
    """``(overrides, metrics)`` of every job below ``sweep_dir``."""
    jobs = []
    for mfile in sorted(sweep_dir.rglob("metrics.json")):
        job = mfile.parent
        ov_file = job / ".hydra" / "overrides.yaml"
        overrides = yaml.safe_load(ov_file.read_text()) if ov_file.exists() else []
        ov = dict(o.split("=", 1) for o in overrides if "=" in o)
        jobs.append((ov, json.loads(mfile.read_text())))
    return jobs


def _natural(value: str) -> tuple:
    """Sort key of an override's value: numbers as numbers (16 < 256 < 1024), before
    the words, which sort as text."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return (1, 0.0, str(value))
    return (0, number, "") if math.isfinite(number) or math.isinf(number) else (1, 0.0, value)


def _setting_key(setting: tuple) -> tuple:
    return tuple((k, _natural(v)) for k, v in setting)


def _mean_std(vals: list[float]) -> tuple[float, float]:
    n = len(vals)
    mu = sum(vals) / n
    sd = math.sqrt(sum((v - mu) ** 2 for v in vals) / (n - 1)) if n > 1 else 0.0
    return mu, sd


def tabulate(sweep_dir: Path, metrics=None, group_by: list[str] | None = None):
    """Rows ``(setting, n_jobs, {metric: (mean, std, n)})``, one per distinct setting:
    the mean and sample standard deviation of the ``n`` jobs with a finite value.

    ``metrics``: ``metrics.json`` keys (nested ones dotted); each must be a number in
    some job (a typo is an error that lists the keys there are).  ``None``: those of
    :data:`DEFAULT_METRICS` that the jobs have.  ``group_by``: override keys (``None``:
    those that vary across the jobs, the seed left out); each must be overridden in some
    job.  A sweep whose every job was refused or failed is a ``ValueError`` with their
    reasons."""
    jobs = collect(sweep_dir)
    if not jobs:
        raise FileNotFoundError(f"no metrics.json below {sweep_dir}")
    ended = [m for _, m in jobs if m.get("status") in ("refused", "failed")]
    if len(ended) == len(jobs):  # nothing to tabulate: say why, once per reason
        reasons = sorted({str(m.get("reason", m["status"])) for m in ended})
        raise ValueError(
            f"every job of the sweep ({len(jobs)}) was refused or failed: " + "; ".join(reasons)
        )
    # a key that no job has is a typo, not a column of n/a (a job may lack one: n/a)
    known = sorted({k for _, m in jobs for k in _number_keys(m)})
    if metrics is None:
        metrics = [k for k in DEFAULT_METRICS if k in known]
    unknown = [k for k in metrics if k not in known]
    if unknown:
        raise ValueError(
            f"no job's metrics.json has the number {', '.join(unknown)}; "
            f"the numbers the jobs hold: {', '.join(known)}"
        )
    values: dict[str, set] = defaultdict(set)
    for ov, _ in jobs:
        for k, v in ov.items():
            values[k].add(v)
    if group_by is None:  # the override keys that vary across jobs, the seed left out
        group_by = sorted(
            k for k, v in values.items() if len(v) > 1 and not any(k.startswith(p) for p in IGNORED)
        )
    elif bad := [k for k in group_by if k not in values]:
        raise ValueError(
            f"no job overrides {', '.join(bad)}; the jobs override: "
            f"{', '.join(sorted(values)) or 'nothing'}"
        )
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for ov, m in jobs:
        groups[tuple((k, ov.get(k, "-")) for k in group_by)].append(m)
    rows = []
    for setting, ms in sorted(groups.items(), key=lambda kv: _setting_key(kv[0])):
        stats = {}
        for key in metrics:
            vals = [
                v
                for v in (_get(m, key) for m in ms)
                if isinstance(v, int | float) and math.isfinite(v)
            ]
            stats[key] = (*_mean_std(vals), len(vals)) if vals else (math.nan, math.nan, 0)
        rows.append((dict(setting), len(ms), stats))
    return rows


def columns(rows) -> list[str]:
    """The metrics of :func:`tabulate`'s rows, in order."""
    return list(rows[0][2]) if rows else []


def to_markdown(rows, metrics=None) -> str:
    metrics = columns(rows) if metrics is None else metrics
    setting_keys = list(rows[0][0]) if rows else []
    head = setting_keys + ["jobs"] + list(metrics)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for setting, n, stats in rows:
        cells = [str(setting[k]) for k in setting_keys] + [str(n)]
        for key in metrics:
            mu, sd, k = stats[key]
            cell = "n/a" if k == 0 else f"{mu:.4g} ± {sd:.2g}"
            cells.append(cell if k in (0, n) else f"{cell} ({k}/{n} jobs)")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def to_csv(rows, path: Path, metrics=None) -> None:
    metrics = columns(rows) if metrics is None else metrics
    setting_keys = list(rows[0][0]) if rows else []
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(setting_keys + ["jobs"] + [f"{k}_{s}" for k in metrics for s in ("mean", "std")])
        for setting, n, stats in rows:
            w.writerow(
                [setting[k] for k in setting_keys]
                + [n]
                + [v for k in metrics for v in stats[k][:2]]
            )


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("sweep_dir", type=Path)
    p.add_argument(
        "--metrics",
        nargs="+",
        default=None,
        help="metrics.json keys, nested ones dotted (default: those of "
        + ", ".join(DEFAULT_METRICS)
        + " that the jobs have)",
    )
    p.add_argument(
        "--group-by",
        nargs="+",
        default=None,
        help="override keys to group by (default: those that vary, but the seed)",
    )
    p.add_argument("--out", type=Path, default=None, help="basename of the .md and .csv files")
    a = p.parse_args(argv)
    try:
        rows = tabulate(a.sweep_dir, a.metrics, a.group_by)
    except (FileNotFoundError, ValueError) as e:
        p.error(str(e))
    md = to_markdown(rows)
    out = a.out or (a.sweep_dir / "summary")
    Path(f"{out}.md").write_text(md)
    to_csv(rows, Path(f"{out}.csv"))
    print(md, end="")
    print(f"wrote {out}.md and {out}.csv")


if __name__ == "__main__":
    main()
