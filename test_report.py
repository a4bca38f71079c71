"""Grids and reports: expansion of --replay/--seeds, skipping and resuming, aggregation on synthetic
progress.csv files with known means and stds, the improvement metric, and the plots."""

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import report
import run
from test_run import HERE, TINY, rows


def test_grid_expansion():
    assert run.replay_list("all") == list(run.STRATEGIES)
    assert run.replay_list("pcper,uniform") == ["pcper", "uniform"]
    assert run.seed_list("5") == [0, 1, 2, 3, 4]
    assert run.seed_list("0,3,7") == [0, 3, 7]
    for bad in ("pcper,prioritized", ""):
        with pytest.raises(Exception, match="invalid choice"):
            run.replay_list(bad)
    for bad in ("x", "1,1", "-2,3", "0"):
        with pytest.raises(Exception, match="seed"):
            run.seed_list(bad)


def test_strip_flags_removes_grid_flags_in_both_forms():
    argv = ["--env", "spread", "--replay", "all", "--seeds=3", "--seed", "1", "--workers", "2", "--steps", "9"]
    assert run.strip_flags(argv, ("--replay", "--seeds", "--seed", "--workers")) == ["--env", "spread", "--steps", "9"]


def test_grid_runs_skips_complete_and_resumes_interrupted(tmp_path):
    flags = [*TINY, "--runs-dir", str(tmp_path), "--steps", "100"]
    stopped = run.main([*flags, "--replay", "uniform", "--seed", "1", "--stop-at", "60"])  # interrupted
    run.main([*flags, "--replay", "pcper,uniform", "--seeds", "0,1"])
    folders = sorted(p.name for p in tmp_path.iterdir() if p.name != "report")
    assert [f.rsplit("__", 1)[0] for f in folders] == ["spread__pcper__0", "spread__pcper__1",
                                                        "spread__uniform__0", "spread__uniform__1"]
    assert rows(stopped)[-1]["step"] == "100"  # resumed in its own folder, not started again
    assert (tmp_path / "report" / "table.md").exists()
    mtimes = {f: os.path.getmtime(tmp_path / f / "progress.csv") for f in folders}
    run.main([*flags, "--replay", "pcper,uniform", "--seeds", "0,1"])  # everything complete: nothing runs
    assert mtimes == {f: os.path.getmtime(tmp_path / f / "progress.csv") for f in folders}


def test_grid_resumes_runs_whose_folder_was_moved(tmp_path):
    old, new = tmp_path / "old", tmp_path / "new"
    stopped = run.main([*TINY, "--runs-dir", str(old), "--steps", "100", "--replay", "uniform", "--stop-at", "60"])
    os.rename(old, new)
    run.main([*TINY, "--runs-dir", str(new), "--steps", "100", "--replay", "uniform", "--seeds", "1"])
    moved = new / os.path.basename(stopped)
    assert sorted(p.name for p in new.iterdir()) == sorted([moved.name, "report"])
    assert rows(str(moved))[-1]["step"] == "100"


def test_a_resumed_run_with_a_longer_budget_records_it(tmp_path):
    run_dir = run.main([*TINY, "--runs-dir", str(tmp_path), "--steps", "60"])
    run.main(["--resume", run_dir, "--steps", "100", "--no-progress"])
    with open(os.path.join(run_dir, "config.json")) as f:
        assert json.load(f)["steps"] == 100
    assert report.load_runs(str(tmp_path))[0]["steps"] == 100  # what the report's budget column reads


def test_grid_with_workers_runs_processes(tmp_path):
    proc = subprocess.run([sys.executable, os.path.join(HERE, "run.py"), *TINY, "--runs-dir", str(tmp_path),
                           "--steps", "60", "--replay", "uniform", "--seeds", "2", "--workers", "2"],
                          cwd=HERE, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert len([p for p in tmp_path.iterdir() if p.name.startswith("spread__uniform__")]) == 2


def test_grid_on_a_local_ray_instance(tmp_path):
    pytest.importorskip("ray")
    run_dirs = tmp_path / "runs"
    proc = subprocess.run([sys.executable, os.path.join(HERE, "run.py"), *TINY, "--runs-dir", str(run_dirs),
                           "--steps", "60", "--replay", "pcper,uniform", "--ray"],
                          cwd=HERE, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    names = sorted(p.name.rsplit("__", 1)[0] for p in run_dirs.iterdir() if p.name != "report")
    assert names == ["spread__pcper__0", "spread__uniform__0"]
    assert all(rows(run_dirs / p)[-1]["step"] == "60" for p in os.listdir(run_dirs) if p != "report")
    assert (run_dirs / "report" / "table.md").exists()


def fake_run(root, env, replay, seed, evals, steps=1000):
    """A run folder whose evaluations (mean over agents) are `evals`, every 100 steps."""
    folder = root / f"{env}__{replay}__{seed}__x"
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(dict(env=env, replay=replay, seed=seed, steps=steps)))
    with open(folder / "progress.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "eval_step", "eval_return_mean", "eval_return_sum", "zeta", "zeta_eff",
                    "window_frac", "median_drift", "replay_age"])
        for k, value in enumerate(evals):
            for step in (100 * k + 50, 100 * (k + 1)):  # two rows per evaluation, as with --log-every
                w.writerow([step, 100 * (k + 1), value, 3 * value, 0.1, 0.2, 0.5, 0.05, 40])


def test_report_aggregates_last_five_evaluations_over_seeds(tmp_path):
    # final return per run: the mean of its last 5 evaluations
    fake_run(tmp_path, "spread", "pcper", 0, [-30, -20, -10, -10, -10, -10, -10])  # final -10
    fake_run(tmp_path, "spread", "pcper", 1, [-30, -12, -12, -12, -12, -12])       # final -12
    fake_run(tmp_path, "spread", "uniform", 0, [-20] * 6)
    fake_run(tmp_path, "spread", "uniform", 1, [-16] * 6)
    fake_run(tmp_path, "spread", "is", 0, [-25] * 6)
    table = report.summarize(report.load_runs(tmp_path))
    assert sorted(table["spread"]["pcper"]) == [-12.0, -10.0]
    text = report.table_markdown(report.load_runs(tmp_path))
    assert f"-11.00 ± {np.std([-10, -12], ddof=1):.2f} (n=2)" in text
    assert "-18.00 ± 2.83 (n=2)" in text and "paper: -8.4 ± 2.1" in text
    # PC-PER -11 against the strongest baseline, uniform at -18: (-11 - -18) / 18 = +38.9%
    assert "vs uniform -18.00: +38.9%" in text and "average improvement over the strongest baseline: +38.9%" in text


def test_one_seed_gives_no_interval_and_no_std(tmp_path):
    fake_run(tmp_path, "spread", "pcper", 0, [-10] * 5)
    fake_run(tmp_path, "spread", "uniform", 0, [-12] * 5)
    text = report.table_markdown(report.load_runs(tmp_path))
    assert "-10.00 (n=1)" in text and "±" not in text.split("paper")[0].split("|")[-2]
    assert "no interval" in text and "clear difference" not in text


def test_a_task_without_a_baseline_says_there_is_no_comparison(tmp_path):
    fake_run(tmp_path, "spread", "pcper", 0, [-10] * 5)
    fake_run(tmp_path, "spread", "per", 0, [-12] * 5)  # an ablation, not a baseline
    text = report.table_markdown(report.load_runs(tmp_path))
    assert "- spread: no comparison" in text and "average improvement" not in text


def test_final_return_ignores_evaluations_before_learning_starts(tmp_path):
    fake_run(tmp_path, "spread", "pcper", 0, [-40, -30, -20, -10])  # evaluations at 100..400
    (run_dir,) = report.load_runs(tmp_path)
    run_dir["learning_starts"] = 250
    assert report.final_return(run_dir, "mean") == -15.0  # the evaluations at 300 and 400


def test_multiwalker_uses_the_sum_over_agents(tmp_path):
    fake_run(tmp_path, "multiwalker", "pcper", 0, [10] * 5)
    assert report.summarize(report.load_runs(tmp_path))["multiwalker"]["pcper"] == [30.0]


def test_improvement_metric_by_hand():
    assert report.improvement(-8.4, -10.1) == pytest.approx(1.7 / 10.1)
    assert report.improvement(4900, 4200) == pytest.approx(700 / 4200)
    assert report.improvement(90, 100) == pytest.approx(-0.1)


def test_bootstrap_interval_covers_the_true_difference():
    rng = np.random.default_rng(0)
    a, b = rng.normal(3, 1, 400), rng.normal(1, 1, 400)
    low, high = report.bootstrap_interval(a, b)
    assert low < 2 < high and high - low < 0.5
    low, high = report.bootstrap_interval([1.0, 2.0, 3.0], [1.5, 2.5, 2.0])
    assert low < 0 < high  # three noisy seeds each: not a clear difference


def test_report_writes_every_figure(tmp_path):
    for replay in ("pcper", "pc", "per", "uniform"):
        for seed in range(2):
            fake_run(tmp_path / "runs", "spread", replay, seed, list(np.linspace(-25, -10, 8) + seed))
    out = run.main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "out")])
    assert "| spread |" in open(os.path.join(out, "table.md")).read()
    for name in ("curves.png", "ablation.png", "diagnostics.png"):
        with open(os.path.join(out, name), "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n" and os.path.getsize(os.path.join(out, name)) > 10_000


def test_a_strategy_keeps_its_colour_in_both_figures(tmp_path, monkeypatch):
    import matplotlib.figure
    colours = []  # per saved figure: {label: colour}
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda fig, path, **kw: colours.append(
        {line.get_label(): line.get_color() for line in fig.axes[0].lines}))
    for replay in ("pcper", "uniform", "is"):
        fake_run(tmp_path, "spread", replay, 0, [-20, -15])
    runs = report.load_runs(tmp_path)
    report.plot_curves(runs, "spread", list(run.STRATEGIES), tmp_path / "a.png", "Fig. 2")
    report.plot_curves(runs, "spread", ["pcper", "pc", "per", "uniform"], tmp_path / "b.png", "Fig. 3")
    fig2, fig3 = colours
    assert fig2["pcper (n=1)"] == fig3["pcper (n=1)"] and fig2["uniform (n=1)"] == fig3["uniform (n=1)"]
    assert len(set(fig2.values())) == 3


def test_report_of_an_empty_folder_says_so(tmp_path):
    proc = subprocess.run([sys.executable, os.path.join(HERE, "run.py"), "report", str(tmp_path)], cwd=HERE,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "no runs" in proc.stderr and "Traceback" not in proc.stderr
