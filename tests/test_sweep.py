"""``ftadp-table`` on hand-written sweeps: exact means and spreads, and its refusals."""

import json
import math

import pytest
import yaml

from ftadp_torch.sweep import main, tabulate, to_markdown


def _job(root, name, overrides, metrics):
    job = root / name
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    (job / "metrics.json").write_text(json.dumps(metrics))


@pytest.fixture
def sweep(tmp_path):
    # two delays x two seeds; one job never settles (null), as metrics.json writes it
    vals = {("0.0", 0): 1.0, ("0.0", 1): 3.0, ("0.5", 0): 2.0, ("0.5", 1): 6.0}
    for i, ((d, s), v) in enumerate(vals.items()):
        settle = None if (d, s) == ("0.5", 1) else 0.1 * (i + 1)
        _job(
            tmp_path,
            str(i),
            [f"system.delay={d}", f"trainer.seed={s}"],
            {"rms_error_tail": v, "settling_time": {"0.05": settle}, "status": "ok"},
        )
    return tmp_path


def test_means_and_sample_spreads_per_setting(sweep):
    rows = tabulate(sweep, ["rms_error_tail", "settling_time.0.05"])
    assert [r[0] for r in rows] == [{"system.delay": "0.0"}, {"system.delay": "0.5"}]
    (mu0, sd0, n0), (mu1, sd1, n1) = (r[2]["rms_error_tail"] for r in rows)
    assert (mu0, n0, mu1, n1) == (2.0, 2, 4.0, 2)
    assert sd0 == pytest.approx(math.sqrt(2.0)) and sd1 == pytest.approx(math.sqrt(8.0))
    # the job that never settled is left out of its setting's mean, and said so
    assert rows[1][2]["settling_time.0.05"] == (pytest.approx(0.3), 0.0, 1)
    md = to_markdown(rows, ["rms_error_tail", "settling_time.0.05"])
    assert "| 0.5 | 2 | 4 ± 2.8 | 0.3 ± 0 (1/2 jobs) |" in md


def test_grouping_by_a_chosen_key(sweep):
    rows = tabulate(sweep, ["rms_error_tail"], ["trainer.seed"])
    assert [(r[0]["trainer.seed"], r[2]["rms_error_tail"][0]) for r in rows] == [
        ("0", 1.5),
        ("1", 4.5),
    ]


@pytest.mark.parametrize(
    "args, says",
    [
        (["--metrics", "rms_eror_tail"], "rms_error_tail, settling_time.0.05"),
        (["--metrics", "status"], "no job's metrics.json has the number status"),
        (["--group-by", "system.dleay"], "the jobs override: system.delay, trainer.seed"),
    ],
)
def test_a_typo_is_refused_with_what_there_is(sweep, capsys, args, says):
    with pytest.raises(SystemExit) as e:
        main([str(sweep), *args])
    err = capsys.readouterr().err
    assert e.value.code == 2 and says in err
    assert not (sweep / "summary.md").exists()


def test_an_empty_folder_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main([str(tmp_path)])
    assert e.value.code == 2 and "no metrics.json" in capsys.readouterr().err


def test_comparison_tables_any_metrics_and_still_plots_the_tail_rms(tmp_path):
    # ftadp-compare's table with a metric list that leaves out the tail RMS (its plot's
    # right panel): the table holds what was asked, the plot still draws
    import numpy as np

    from ftadp_torch.compare import write

    for i, (c, e) in enumerate([("ftadp", 1.0), ("ftadp", 3.0), ("pi", 5.0)]):
        metrics = {"rms_error_tail": e, "control_energy": 10.0 * e}
        _job(tmp_path, str(i), [f"controller={c}", f"trainer.seed={i}"], metrics)
        t = np.linspace(0.0, 1.0, 11)
        np.savez(tmp_path / str(i) / "trajectory.npz", t=t, err=np.full((11, 2), e))
    md = write(tmp_path, ("control_energy",))
    assert md.splitlines()[0] == "| controller | jobs | control_energy |"
    assert "| ftadp | 2 | 20 ± 14 |" in md and "| pi | 1 | 50 ± 0 |" in md
    assert (tmp_path / "comparison.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_numeric_settings_sort_as_numbers(tmp_path):
    # as text 1024 < 16 < 256 < 2e-1 < 64; as numbers 2e-1 < 16 < 64 < 256 < 1024, then words
    for i, b in enumerate(["1024", "16", "256", "2e-1", "64", "auto"]):
        _job(tmp_path, str(i), [f"trainer.batch_size={b}"], {"rms_error_tail": float(i)})
    rows = tabulate(tmp_path)
    assert [r[0]["trainer.batch_size"] for r in rows] == ["2e-1", "16", "64", "256", "1024", "auto"]
    assert [r[2]["rms_error_tail"][0] for r in rows] == [3.0, 1.0, 4.0, 2.0, 0.0, 5.0]


def test_a_metric_missing_in_a_whole_group_a_job_without_overrides_and_the_csv(tmp_path):
    """``cost`` exists for the ftadp jobs only (a baseline without a cost): the pi row
    says n/a, its CSV cells are empty numbers (nan); a job run without overrides (no
    .hydra folder) is its own setting, "-"."""
    import csv

    from ftadp_torch.sweep import to_csv

    _job(tmp_path, "0", ["controller=ftadp"], {"rms_error_tail": 1.0, "cost": 10.0})
    _job(tmp_path, "1", ["controller=ftadp"], {"rms_error_tail": 3.0, "cost": 14.0})
    _job(tmp_path, "2", ["controller=pi"], {"rms_error_tail": 5.0})
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "metrics.json").write_text(json.dumps({"rms_error_tail": 7.0}))
    rows = tabulate(tmp_path, ["rms_error_tail", "cost"])
    by = {r[0]["controller"]: r for r in rows}
    assert set(by) == {"-", "ftadp", "pi"}
    assert by["-"][1] == 1 and by["-"][2]["rms_error_tail"] == (7.0, 0.0, 1)
    assert by["ftadp"][2]["cost"] == (12.0, pytest.approx(math.sqrt(8.0)), 2)
    mu, sd, n = by["pi"][2]["cost"]
    assert n == 0 and math.isnan(mu) and math.isnan(sd)
    md = to_markdown(rows, ["rms_error_tail", "cost"])
    assert "| pi | 1 | 5 ± 0 | n/a |" in md
    to_csv(rows, tmp_path / "t.csv", ["rms_error_tail", "cost"])
    table = list(csv.reader((tmp_path / "t.csv").open()))
    assert table[0] == ["controller", "jobs", "rms_error_tail_mean", "rms_error_tail_std",
                        "cost_mean", "cost_std"]  # fmt: skip
    cells = {row[0]: row[1:] for row in table[1:]}
    assert cells["ftadp"][:3] == ["2", "2.0", str(math.sqrt(2.0))]
    assert float(cells["ftadp"][3]) == 12.0 and float(cells["ftadp"][4]) == pytest.approx(
        2.828, abs=1e-3
    )
    assert cells["pi"][0] == "1" and math.isnan(float(cells["pi"][3]))
