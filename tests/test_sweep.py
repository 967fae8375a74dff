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
