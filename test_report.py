"""Grids and reports: expansion of --replay/--seeds, skipping and resuming, aggregation on synthetic
progress.csv files with known means and stds, the improvement metric, the plots, and every committed
report recomputed from the committed runs."""

import csv
import glob
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats as sp_stats

import report
import studies
import run
import stats
from test_run import HERE, TINY, once, rows


def test_grid_expansion():
    assert run.replay_list("all") == list(run.STRATEGIES)
    assert run.replay_list("pcper,uniform") == ["pcper", "uniform"]
    assert run.seed_list("5") == [0, 1, 2, 3, 4]
    assert run.seed_list("0,3,7") == [0, 3, 7]
    assert run.seed_list("5-7") == [5, 6, 7] and run.seed_list("4-4") == [4]
    for bad in ("pcper,prioritized", ""):
        with pytest.raises(Exception, match="invalid choice"):
            run.replay_list(bad)
    for bad in ("x", "1,1", "-2,3", "0", "3-1", "1-x", "-1-2"):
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


def test_a_grid_resumes_an_interrupted_run_with_its_own_stop_at_and_no_progress_bar(tmp_path, capsys):
    flags = [*TINY, "--runs-dir", str(tmp_path), "--steps", "200", "--replay", "uniform"]
    stopped = run.main([*flags, "--seed", "1", "--stop-at", "60"])
    capsys.readouterr()
    run.main([*flags, "--seeds", "1,2", "--stop-at", "150"])
    assert rows(stopped)[-1]["step"] == "150"  # the resumed run stops where the grid says, too
    assert "step/s" not in capsys.readouterr().err  # --no-progress reaches the resumed run


def test_a_finished_run_kept_without_its_checkpoint_is_complete_never_started_over(tmp_path, capsys):
    # results are committed as config.json, progress.csv and timing.csv: no checkpoint, no buffer
    flags = [*TINY, "--runs-dir", str(tmp_path), "--steps", "60", "--replay", "uniform", "--seeds", "1"]
    run.main(flags)
    (folder,) = [p for p in tmp_path.iterdir() if p.name != "report"]
    for p in folder.iterdir():
        if p.name not in ("config.json", "progress.csv", "timing.csv"):
            p.unlink()
    kept = {p.name: p.read_bytes() for p in folder.iterdir()}
    run.main(flags)  # the same grid again: complete, so skipped
    assert "complete (60 steps)" in capsys.readouterr().err
    for argv in ([*flags[:-6], "--steps", "100", "--replay", "uniform", "--seeds", "1"],  # a longer grid
                 ["--resume", str(folder), "--steps", "100"], ["--resume", str(folder)]):
        with pytest.raises(SystemExit) as e:
            run.main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and "has no checkpoint.pt to continue from" in err and len(err.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == kept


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


def fake_run(root, env, replay, seed, evals, steps=None, name=None, zeta_target=0.04, window=1.0, age=40,
             occupied=None, **config):
    """A run folder whose evaluations (mean over agents) are `evals`, every 100 steps, with a budget
    of `steps` (default: the steps its evaluations reach, so that it is finished); its rows log the
    window fraction `window` (with a window_violation of 0.03 for pc and pcper) and replay age `age`,
    and with `occupied` an eval_occupied column of that value."""
    folder = root / (name or f"{env}__{replay}__{seed}__x" + "".join(f"_{v}" for v in config.values()))
    folder.mkdir(parents=True)
    steps = 100 * len(evals) if steps is None else steps
    (folder / "config.json").write_text(json.dumps(dict(env=env, replay=replay, seed=seed, steps=steps,
                                                        zeta_target=zeta_target, **config)))
    violation = 0.03 if replay in ("pc", "pcper") else ""
    with open(folder / "progress.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "eval_step", "eval_return_mean", "eval_return_sum", "zeta", "zeta_eff",
                    "window_frac", "median_drift", "replay_age", "window_violation"]
                   + ["eval_occupied"] * (occupied is not None))
        for k, value in enumerate(evals):
            for step in (100 * k + 50, 100 * (k + 1)):  # two rows per evaluation, as with --log-every
                w.writerow([step, 100 * (k + 1), value, 3 * value, 0.1, 0.2, window, 0.05, age, violation]
                           + [occupied] * (occupied is not None))
    return folder


def test_final_return_is_the_last_tenth_of_the_steps_and_curve_mean_the_whole(tmp_path):
    fake_run(tmp_path, "spread", "pcper", 0, [-40, -30, -20, -10] + [-8] * 16)  # 20 evaluations, 2000 steps
    (run_,) = report.load_runs(tmp_path)
    assert report.final_return(run_, "mean") == -8.0  # the evaluations at 1800, 1900 and 2000
    assert report.final_return(run_, "mean", fraction=0.9) == pytest.approx((-30 - 20 - 10 - 8 * 16) / 19)
    assert report.curve_mean(run_, "mean") == pytest.approx((-100 - 8 * 16) / 20)
    sparse = fake_run(tmp_path, "spread", "per", 0, [-20, -15, -12], steps=300)
    assert report.final_return(report.load_runs(sparse)[0], "mean") == -12.0  # at least one: the last


def test_multiwalker_uses_the_sum_over_agents(tmp_path):
    fake_run(tmp_path, "multiwalker", "pcper", 0, [10] * 5)
    table, _, _ = report.cells(report.load_runs(tmp_path))
    assert table["multiwalker", 500]["pcper"][0]["final"] == 30.0


def test_the_unit_is_the_seed_and_a_cell_holds_one_budget(tmp_path):
    for seed in range(3):
        fake_run(tmp_path, "spread", "pcper", seed, [-20, -10 - seed])
    fake_run(tmp_path, "spread", "pcper", 0, [-20, -5], name="spread__pcper__0__again")  # seed 0 twice
    fake_run(tmp_path, "spread", "pcper", 3, [-20, -9], steps=5000)  # unfinished
    fake_run(tmp_path, "spread", "pcper", 0, [-20, -15, -14], name="spread__pcper__0__long")  # a 300-step budget
    table, unfinished, duplicates = report.cells(report.load_runs(tmp_path))
    assert sorted(table) == [("spread", 200), ("spread", 300)]  # two budgets, two rows
    assert sorted(table["spread", 200]["pcper"]) == [0, 1, 2]
    assert [os.path.basename(r["dir"]) for r in unfinished] == ["spread__pcper__3__x"]
    assert [tuple(map(os.path.basename, d)) for d in duplicates] == [("spread__pcper__0__again", "spread__pcper__0__x")]
    text = report.table_markdown(report.load_runs(tmp_path))
    assert "| spread | 200 |" in text and "| spread | 300 |" in text and "(n=3)" in text
    assert "Set aside: unfinished runs" in text and "spread__pcper__3__x (200 of 5000)" in text
    assert "Duplicated seeds, reported once: spread__pcper__0__x (the same seed as spread__pcper__0__again)" in text


def grid(tmp_path, ours, theirs, baseline="uniform"):
    for seed, value in enumerate(ours):
        fake_run(tmp_path, "spread", "pcper", seed, [-30, value])
    for seed, value in enumerate(theirs):
        fake_run(tmp_path, "spread", baseline, seed, [-30, value])
    return report.table_markdown(report.load_runs(tmp_path), random_dir=str(tmp_path / "none"))


def test_words_follow_the_corrected_interval_and_five_seeds(tmp_path):
    ours, theirs = [-10, -11, -12, -10.5, -11.5], [-20, -21, -22, -20.5, -21.5]
    assert "vs uniform: +10.00" in grid(tmp_path / "a", ours, theirs) and ": better" in grid(tmp_path / "b", ours, theirs)
    assert ": worse" in grid(tmp_path / "c", theirs, ours)
    four = grid(tmp_path / "d", ours[:4], theirs[:4])  # as clear, but four seeds a side
    assert ": better" not in four and "too few seeds for an interval (n = 4 vs 4)" in four
    assert "Welch" not in four.split("too few seeds")[0].split("- vs")[-1]
    noisy = grid(tmp_path / "e", [-10, -30, -12, -25, -11], [-20, -9, -22, -14, -21])
    assert "no detectable difference (n = 5 vs 5)" in noisy and ": better" not in noisy
    one = grid(tmp_path / "f", [-10], [-12])
    assert "too few seeds for an interval (n = 1 vs 1)" in one and ": better" not in one


def test_headline_is_the_papers_average_over_tasks(tmp_path):
    for seed in range(2):
        fake_run(tmp_path, "spread", "pcper", seed, [-30, -11 + 2 * seed])   # mean -10
        fake_run(tmp_path, "spread", "uniform", seed, [-30, -21 + 2 * seed])  # mean -20: +50 %
        fake_run(tmp_path, "spread", "is", seed, [-30, -26 + 2 * seed])       # weaker: not the strongest
        fake_run(tmp_path, "hopper", "pcper", seed, [100, 110 + 20 * seed])   # mean 120
        fake_run(tmp_path, "hopper", "refer", seed, [100, 140 + 20 * seed])   # mean 150: -20 %
    text = report.table_markdown(report.load_runs(tmp_path))
    assert "strongest baseline by mean final return: uniform (-20.00)" in text
    assert "over 2 task(s): +15.0 %" in text and "the paper reports +14.6 %" in text


def test_configurations_are_labelled_apart():
    assert report.label(dict(replay="pcper")) == "pcper"
    assert report.label(dict(replay="pcper", controller="quantile", window_frac=0.2)) == "pcper quantile f=0.2"
    assert report.label(dict(replay="pc", controller="consistency", age_refresh=False)) == \
        "pc consistency round-robin refresh"
    assert report.label(dict(replay="uniform", age_refresh=False)) == "uniform"  # it reads no drift


def test_random_play_is_measured_and_read_by_the_report(tmp_path):
    path = run.main(["random", "--env", "spread", "--episodes", "3", "--out", str(tmp_path / "random")])
    with open(path) as f:
        measured = json.load(f)
    assert measured["episodes"] == 3 and measured["return"]["mean"]["mean"] < -5  # about -27 per agent
    fake_run(tmp_path / "runs", "spread", "pcper", 0, [-20, -15])
    text = report.table_markdown(report.load_runs(tmp_path / "runs"), random_dir=str(tmp_path / "random"))
    se = measured["return"]["mean"]["std"] / 3 ** 0.5  # a standard error beside the other cells' ones, not a std
    assert f"{measured['return']['mean']['mean']:.2f} (s.e. {se:.2f}, 3 episodes)" in text


def test_report_writes_every_figure(tmp_path):
    for replay in ("pcper", "pc", "per", "uniform"):
        for seed in range(2):
            fake_run(tmp_path / "runs", "spread", replay, seed, list(np.linspace(-25, -10, 8) + seed))
    out = run.main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "out")])
    assert "| spread |" in open(os.path.join(out, "table.md")).read()
    for name in ("curves.png", "ablation.png", "diagnostics.png"):
        with open(os.path.join(out, name), "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n" and os.path.getsize(os.path.join(out, name)) > 10_000


def window_study(root):
    """uniform and per, and pcper with a quantile window of 0.2, 3 seeds each; the window's runs
    replay younger rows (age 10 against 40)."""
    for seed in range(3):
        fake_run(root, "spread", "uniform", seed, [-30, -20 - seed])
        fake_run(root, "spread", "per", seed, [-30, -18 - seed])
        fake_run(root, "spread", "pcper", seed, [-30, [-12, -14, -19][seed]], window=0.2, age=10,
                 controller="quantile", window_frac=0.2)


def test_every_windowed_configuration_is_compared_with_uniform_and_per(tmp_path):
    window_study(tmp_path)
    text = report.table_markdown(report.load_runs(tmp_path), random_dir=str(tmp_path / "none"))
    assert "window 0.20 (below 0.6 in 100 % of rows), violation 0.030" in text
    block = text.split("Each configuration with a consistency window")[1]
    assert "uniform -21.00 (n=3), per -19.00 (n=3)" in block
    assert "  - pcper quantile f=0.2: -15.00 (n=3)" in block
    assert "vs uniform: +6.00, too few seeds for an interval (n = 3 vs 3)" in block and "vs per: +4.00" in block
    assert "<br>IQM" not in text and "P(" not in block  # 3 seeds: no IQM, no interval


def test_tradeoff_points_by_hand_and_the_figure_only_when_a_window_binds(tmp_path):
    window_study(tmp_path / "runs")
    points = {p[0]: p for p in report.tradeoff_points(report.load_runs(tmp_path / "runs"), "spread")}
    name, fraction, value, (low, high), age, violation = points["pcper quantile f=0.2"]
    assert fraction == pytest.approx(0.2) and age == 10 and violation == pytest.approx(0.03)
    finals = np.array([-12, -14, -19])
    half = sp_stats.t.ppf(0.975, 2) * finals.std(ddof=1) / np.sqrt(3)  # the mean's 95 % t interval
    assert value == pytest.approx(finals.mean()) and (low, high) == pytest.approx((finals.mean() - half, finals.mean() + half))
    assert points["per"][1] == 1.0 and np.isnan(points["per"][5]) and points["per"][4] == 40
    out = report.write_report(str(tmp_path / "runs"), str(tmp_path / "out"))
    assert "tradeoff.png" in os.listdir(out)
    for seed in range(2):  # a window that holds every row: nothing to trade off
        fake_run(tmp_path / "open", "spread", "pcper", seed, [-30, -20])
        fake_run(tmp_path / "open", "spread", "per", seed, [-30, -20])
    assert "tradeoff.png" not in os.listdir(report.write_report(str(tmp_path / "open"), str(tmp_path / "out2")))


def test_no_ablation_figure_with_fewer_than_two_parts(tmp_path):
    for replay in ("pcper", "uniform", "is"):
        fake_run(tmp_path / "runs", "spread", replay, 0, [-20, -15])
    out = report.write_report(str(tmp_path / "runs"), str(tmp_path / "out"))
    assert sorted(os.listdir(out)) == ["curves.png", "diagnostics.png", "table.md"]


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
    pcper = "pcper (paper's controller) (n=1)"
    assert fig2[pcper] == fig3[pcper] and fig2["uniform (n=1)"] == fig3["uniform (n=1)"]
    assert len({c for label, c in fig2.items() if "(n=" in label}) == 3
    # Simple Spread's scripted references, as committed, are drawn as labelled lines
    assert {label.split(" (")[0] for label in fig2 if label.startswith("scripted")} == {
        "scripted: each agent to its nearest landmark", "scripted: agents matched to landmarks"}


def test_every_configuration_gets_a_colour_of_its_own():
    names = list(run.STRATEGIES) + [f"pcper quantile f={f}" for f in (0.05, 0.1, 0.2, 0.3, 0.5, 0.7)] + [
        "pcper consistency", "pc quantile f=0.2", "pcper zeta_target=2"]
    colours = [report.colour(n, names) for n in names]
    assert len(set(colours)) == len(names)


def test_bad_final_fraction_is_one_line(capsys, tmp_path):
    with pytest.raises(SystemExit) as stop:
        run.main(["report", str(tmp_path), "--final-fraction", "0"])
    assert stop.value.code == 2 and "--final-fraction must be in (0, 1]" in capsys.readouterr().err


def test_report_of_an_empty_folder_says_so(tmp_path):
    proc = subprocess.run([sys.executable, os.path.join(HERE, "run.py"), "report", str(tmp_path)], cwd=HERE,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "no runs" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_a_damaged_progress_csv_is_named_as_damaged(tmp_path):
    for seed in range(2):
        fake_run(tmp_path, "spread", "pcper", seed, [-20, -15])
    bad = fake_run(tmp_path, "spread", "uniform", 0, [-20, -15])
    with open(bad / "progress.csv", "a") as f:
        f.write("250,200,-14,-42,0.1,0.2,1.0,0.05,40,,7,8\n")
    text = report.table_markdown(report.load_runs(tmp_path), random_dir=str(tmp_path / "none"))
    assert "damaged: spread__uniform__0__x (line 6 has 12 fields, the header 10)" in text
    assert "unfinished" not in text and "| uniform" not in text
    header, separator = [line for line in text.splitlines() if line.startswith("|")][:2]
    assert header.count("|") == separator.count("|")


def test_confirm_tests_the_primary_alone_and_holm_among_the_secondary(tmp_path):
    for seed in range(6):
        fake_run(tmp_path, "spread", "pcper", seed, [-30, -15 - 0.5 * seed])
        fake_run(tmp_path, "spread", "per", seed, [-30, -18 - 0.5 * seed])
        fake_run(tmp_path, "spread", "uniform", seed, [-30, -15.5 - 0.5 * seed])
    text = studies.confirm_markdown(report.load_runs(tmp_path), "pcper", "per", ["uniform"], curve=True)
    assert "**H1**, pcper against per, final return: +3.00" in text and "(two-sided, alone): better (n = 6 vs 6)" in text
    assert "- pcper against uniform, final return: +0.50" in text and "- pcper against per, curve mean: +1.50" in text
    assert text.count("Holm") >= 3
    out = tmp_path / "new" / "confirm.md"
    run.main(["report", "confirm", str(tmp_path), "--ours", "pcper", "--primary", "per", "--out", str(out)])
    assert "**H1**" in out.read_text()
    with pytest.raises(SystemExit) as e:
        run.main(["report", "confirm", str(tmp_path), "--ours", "pcper", "--primary", "is", "--out", str(tmp_path / "c.md")])
    assert e.value.code == 2 and not (tmp_path / "c.md").exists()
    alone = studies.confirm_markdown(report.load_runs(tmp_path), "pcper", "per", [], curve=False)
    assert "**H1**" in alone and "Secondary" not in alone


def test_noise_sets_the_evaluation_s_spread_beside_the_pooled_seed_sd(tmp_path):
    study = tmp_path / "study"
    for seed, (a, b) in enumerate([(-10, -20), (-12, -21), (-14, -22)]):  # seed variances 4 and 1
        fake_run(study, "spread", "per", seed, [a] * 20)
        fake_run(study, "spread", "uniform", seed, [b] * 20)
    returns = [0.0] * 10 + [2.0] * 10  # two 10-episode blocks, means 0 and 2
    std = float(np.std(returns, ddof=1))
    evaluation = dict(run_dir="runs/spread__per__9__x", step=2000, env="spread", episodes=20, seed=9,
                      mean=dict(mean=1.0, std=std, returns=returns), sum=dict(mean=3.0, std=3 * std, returns=returns))
    (tmp_path / "e.json").write_text(json.dumps(evaluation))
    out = tmp_path / "new" / "noise.md"
    run.main(["report", "noise", str(tmp_path / "e.json"), "--seeds-from", str(study), "--out", str(out)])
    row = next(line for line in out.read_text().splitlines() if "spread__per__9__x" in line)
    se, pooled = std / np.sqrt(10), np.sqrt((2 * 4 + 2 * 1) / 4)
    assert (f"| 2000 | 20 | 9 | 1.00 | {std:.2f} | {se:.2f} | {np.sqrt(2):.2f} (2 blocks, 0.0 to 2.0) | "
            f"{pooled:.2f} (4) | {se ** 2 / pooled ** 2:.3g} [") in row
    share, (low, high) = se ** 2 / pooled ** 2, [float(c) for c in row.split("[")[1].split("]")[0].split(", ")]
    # the pooled variance has 4 dof: 4 s^2 / sigma^2 is chi-square(4), whose 2.5 % and 97.5 % points are
    # 0.4844 and 11.143
    assert (low, high) == pytest.approx((share * 0.4844 / 4, share * 11.143 / 4), rel=5e-3)  # 3 digits printed


def test_long_finds_each_plateau_and_the_order_at_each_budget(tmp_path, capsys):
    # evaluations every 100 steps to 4000: pcper ramps to -10 by its 15th evaluation and stays; per is
    # flat at -12 from the start and overtakes nobody; at 1000 steps pcper is still below per
    ramp = [-10 - 0.5 * max(0, 15 - k) for k in range(40)]
    for seed in range(3):
        fake_run(tmp_path, "spread", "pcper", seed, [v + 0.1 * seed for v in ramp])
        fake_run(tmp_path, "spread", "per", seed, [-12 + 0.1 * seed] * 40)
    out = tmp_path / "new" / "long.md"  # a folder that does not exist yet is made
    run.main(["report", "long", str(tmp_path), "--ours", "pcper", "--other", "per", "--budgets", "1000,2000,4000",
              "--out", str(out)])
    text = out.read_text()
    mean = np.array(ramp) + 0.1
    at = stats.plateau_step(np.arange(1, 41) * 100, mean, 10, 0.5)
    assert at is not None and f"| pcper | {at:,} |" in text and "| per | 1,000 |" in text  # per: the first full window
    # at 1000 steps the evaluations at 900 and 1000 (-13.5 and -13, plus 0.1 on average) against -11.9;
    # from 1800 on, -9.9 against -11.9
    assert "1k -1.25 (per above); 2k +2.00 (pcper above); 4k +2.00 (pcper above)" in text
    assert "does not hold at every later budget" in text and (tmp_path / "new" / "long.png").exists()
    assert "descriptive" in text and "tests nothing" in text


@pytest.mark.parametrize("flags, message", [
    (["--budgets", "2000,1000"], "--budgets must be positive and ascending"),
    (["--budgets", "1k"], "--budgets must be comma-separated whole steps"),
    (["--budgets", "9000"], "is beyond the 4000 steps"),
    (["--budgets", "1000", "--window", "0"], "--window must be >= 1"),
    (["--budgets", "1000", "--ours", "pcper"], "--ours, --other: no finished runs of ['pcper'] (present: ['per', "
                                                "'uniform'])"),
    (["--budgets", "1000", "--other", "per"], "--ours and --other name the same configuration ('per')"),
])
def test_long_refuses_bad_input_in_one_line(tmp_path, capsys, flags, message):
    fake_run(tmp_path, "spread", "per", 0, [-12] * 40)
    fake_run(tmp_path, "spread", "uniform", 0, [-12] * 40)
    with pytest.raises(SystemExit) as e:
        run.main(["report", "long", str(tmp_path), *once("--ours", "per", "--other", "uniform", "--out",
                                                          str(tmp_path / "x.md"), *flags)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and message in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "x.md").exists()


# --- the committed results: every report recomputes, byte for byte, from the committed runs ----

STUDIES = sorted(d for d in os.listdir(os.path.join(HERE, "results"))
                 if os.path.isfile(os.path.join(HERE, "results", d, "table.md")))


@pytest.mark.parametrize("study", STUDIES)
def test_every_committed_table_recomputes_from_the_committed_runs(study, monkeypatch):
    monkeypatch.chdir(HERE)
    with open(f"results/{study}/table.md") as f:
        assert report.table_markdown(report.load_runs(f"results/{study}/runs")) == f.read()


@pytest.mark.parametrize("committed, argv", [
    ("results/eval_noise/noise.md", ["noise", *sorted(glob.glob(os.path.join(HERE, "results/eval_noise/*.json"))),
                                     "--seeds-from", "results/spread_window/runs"]),
    ("results/hopper_noise/noise.md", ["noise", *sorted(glob.glob(os.path.join(HERE, "results/hopper_noise/*.json"))),
                                       "--seeds-from", "results/hopper_window/runs"]),
    ("results/eval_noise/noise_confirm.md", ["noise", *sorted(glob.glob(os.path.join(HERE, "results/eval_noise/*.json"))),
                                             "--seeds-from", "results/spread_confirm/runs", "--block", "100"]),
    ("results/spread_confirm/confirm.md", ["confirm", "results/spread_confirm/runs", "--ours", "pcper quantile f=0.2",
                                           "--primary", "per", "--secondary", "uniform", "--curve"]),
    ("results/spread_long/long.md", ["long", "results/spread_long/runs", "--ours", "pcper quantile f=0.2", "--other",
                                     "per", "--budgets", "25000,50000,75000,100000"]),
    ("results/spread_settings/coordinate.md", ["coordinate", "results/spread_settings/runs", "--control", "uniform"]),
    ("results/spread_settings_100k/coordinate.md", ["coordinate", "results/spread_settings_100k/runs", "--control",
                                                    "uniform gamma=0.95"]),
    ("results/spread_settings_100k/curves.md", [
        "curves", "results/spread_settings_100k/runs", "--configurations", "uniform gamma=0.95,uniform actor_lr=0.0003",
        "--budgets", "25000,50000,75000,100000",
        "--title", "spread: the two best settings to 100k steps (seeds 20, 21), descriptive"]),
    ("results/spread_peer/side.md", [
        "curves", "results/spread_peer/runs", "results/spread_long/runs", "--configurations", "uniform,per",
        "--peer", "BenchMARL MASAC=results/spread_peer/benchmarl", "--budgets", "25000,50000,75000,100000",
        "--title", "spread: our MASAC (uniform, per) beside BenchMARL's MASAC, descriptive"]),
    ("results/spread_coordinate/coordinate.md", ["coordinate", "results/spread_coordinate/runs", "--control",
                                                 "uniform gamma=0.95"]),
    ("results/spread_coordinate/coordinate_400k.md", ["coordinate", "results/spread_coordinate/runs_400k", "--control",
                                                      "uniform gamma=0.95 train_frequency=4"]),
    ("results/spread_coordinate/curves.md", [
        "curves", "results/spread_coordinate/runs", "--configurations", "uniform gamma=0.95,uniform gamma=0.95 "
        "train_frequency=4,uniform gamma=0.95 target_entropy=-2,uniform gamma=0.95 n_step=5,uniform gamma=0.95 critic "
        "LayerNorm,uniform gamma=0.9", "--budgets", "25000,50000,75000,100000"]),
    ("results/spread_coordinate/curves_400k.md", [
        "curves", "results/spread_coordinate/runs_400k", "--configurations",
        "uniform gamma=0.95 train_frequency=4,uniform gamma=0.9 train_frequency=4",
        "--budgets", "25000,50000,75000,100000,200000,300000,400000"]),
    ("results/spread_coordinate/preset.md", [
        "curves", "results/spread_peer/runs", "results/spread_coordinate/runs_400k", "--configurations",
        "uniform,uniform gamma=0.9 train_frequency=4", "--budgets", "25000,50000,75000,100000",
        "--title", "Simple Spread: the paper's settings and --preset coordinate (uniform replay)"]),
    ("results/preset_noise/noise.md", ["noise", *sorted(glob.glob(os.path.join(HERE, "results/preset_noise/*.json"))),
                                       "--seeds-from", "results/spread_coordinate/runs_400k", "--block", "100"]),
])
def test_the_committed_reports_recompute_by_their_commands(committed, argv, tmp_path,
                                                            monkeypatch, capsys):
    monkeypatch.chdir(HERE)  # the commands of results/README.md, run from the repository's root
    out = tmp_path / os.path.basename(committed)
    run.main(["report", *argv, "--out", str(out)])
    with open(committed) as f:
        assert out.read_text() == f.read()


# --- Simple Spread's references and report curves ----------------------------------------------

def write_reference(folder, policy, value, occupied):
    folder.mkdir(exist_ok=True)
    (folder / f"spread_{policy}.json").write_text(json.dumps(
        {"episodes": 500, "return": {"mean": {"mean": value, "std": 5.0, "se": 0.2}},
         "coordination": {"occupied": {"mean": occupied}}}))


def test_each_spread_cell_is_placed_among_random_and_the_scripted_references(tmp_path, monkeypatch):
    refs = tmp_path / "reference"
    write_reference(refs, "nearest", -15.0, 1.9)
    write_reference(refs, "assignment", -6.0, 3.0)
    monkeypatch.setattr(report, "REFERENCE_DIR", str(refs))
    (tmp_path / "random").mkdir()
    (tmp_path / "random" / "spread.json").write_text(json.dumps({"episodes": 200, "return": {"mean": {"mean": -25.0}}}))
    for replay, value in (("uniform", -17.0), ("per", -10.0), ("pcper", -5.0), ("pc", -26.0)):
        fake_run(tmp_path / "runs", "spread", replay, 0, [value])
    table, _, _ = report.cells(report.load_runs(tmp_path / "runs"))
    lines = report.reference_lines(table, random_dir=str(tmp_path / "random"), reference_dir=str(refs))
    placed = lines[-1]
    assert "uniform -17.00, between random and nearest" in placed
    assert "per -10.00, between nearest and assignment" in placed
    assert "pcper -5.00, above assignment" in placed and "pc -26.00, below random" in placed
    assert report.reference_lines(table, reference_dir=str(tmp_path / "none")) == []


def test_report_curves_gives_each_arm_its_return_at_each_budget(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(report, "REFERENCE_DIR", str(tmp_path / "none"))
    for seed, late in ((0, -10.0), (1, -12.0)):  # evaluations every 100 steps to 1000
        fake_run(tmp_path / "ours", "spread", "uniform", seed, [-20.0] * 4 + [late] * 6)
    peer = tmp_path / "peer" / "seed0"
    peer.mkdir(parents=True)
    (peer / "evaluations.csv").write_text("frames,eval_return_mean,eval_return_std,episodes\n"
                                          "500,-19,1,10\n1000,-15,1,10\n")
    out = tmp_path / "side.md"
    run.main(["report", "curves", str(tmp_path / "ours"), "--configurations", "uniform", "--peer",
              f"peer={tmp_path / 'peer'}", "--budgets", "500,1000", "--out", str(out)])
    text = out.read_text()
    # at 500: [450, 500] holds the evaluation at 500 (-10 and -12); at 1000: [900, 1000]
    assert "| uniform | 2 | -11.00 ± 1.41 | -11.00 ± 1.41 | – |" in text
    assert "| peer | 1 | -19.00 (n=1) | -15.00 (n=1) | – |" in text
    assert (tmp_path / "side.png").exists()
    capsys.readouterr()
    fake_run(tmp_path / "theirs", "spread", "uniform", 0, [-20.0] * 10)
    for flags, message in ((["--peer", "x=/nowhere"], "--peer x=/nowhere"),
                           (["--configurations", "per"], "no finished runs of 'per'"),
                           (["--budgets", "1000,500"], "--budgets must be positive and ascending"),
                           (["--budgets", "500,2000"], "--budgets 2000 is beyond the 1000 steps of 'uniform'"),
                           ([str(tmp_path / "ours")], "a folder is given twice"),
                           ([str(tmp_path / "theirs")], "'uniform' has runs in"),
                           (["--peer", f"uniform={tmp_path / 'peer'}"], "'uniform' is a configuration or peer already")):
        folders = [f for f in flags if not f.startswith("-")] if not flags[0].startswith("-") else []
        argv = ["report", "curves", str(tmp_path / "ours"), *folders, *once("--configurations", "uniform", "--budgets",
                "500,1000", "--out", str(tmp_path / "other.md"), *flags[len(folders):])]
        with pytest.raises(SystemExit) as e:
            run.main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and message in err and len(err.strip().splitlines()) == 1
        assert not (tmp_path / "other.md").exists()


def test_the_peer_script_reads_benchmarls_evaluation_returns(tmp_path):
    sys.path.insert(0, os.path.join(HERE, "peers"))
    try:
        import benchmarl_spread
    finally:
        sys.path.pop(0)
    seed = {"absolute_metrics": {"return": [-1.0]}, "step_2": {"step_count": 2000, "return": [-18.0, -20.0]},
            "step_1": {"step_count": 1000, "return": [-24.0, -26.0, -25.0]}}
    (tmp_path / "bm" / "x").mkdir(parents=True)
    (tmp_path / "bm" / "x" / "x.json").write_text(json.dumps({"pettingzoo": {"simple_spread": {"masac": {"seed_5": seed}}}}))
    (tmp_path / "seed5").mkdir()
    benchmarl_spread.write_evaluations(str(tmp_path / "bm"), str(tmp_path / "seed5"))
    rows = list(csv.DictReader(open(tmp_path / "seed5" / "evaluations.csv")))
    assert [(r["frames"], float(r["eval_return_mean"]), r["episodes"]) for r in rows] == [("1000", -25.0, "3"),
                                                                                            ("2000", -19.0, "2")]
    assert float(rows[1]["eval_return_std"]) == pytest.approx(np.sqrt(2), rel=1e-5)  # 6 digits
    ((steps, returns),) = studies.peer_curves(str(tmp_path))
    assert steps.tolist() == [1000, 2000] and returns.tolist() == [-25.0, -19.0]


def test_a_learner_setting_away_from_the_papers_names_its_configuration(tmp_path):
    fake_run(tmp_path, "spread", "uniform", 0, [-20, -15])
    fake_run(tmp_path, "spread", "uniform", 0, [-20, -12], gamma=0.95)
    fake_run(tmp_path, "spread", "uniform", 0, [-20, -11], alpha0=0.01, autotune=False)
    fake_run(tmp_path, "spread", "uniform", 0, [-20, -10], shared_actor=True, critic_layernorm=True)
    table, _, duplicates = report.cells(report.load_runs(tmp_path))
    assert sorted(table["spread", 200]) == ["uniform", "uniform alpha=0.01 fixed", "uniform critic LayerNorm shared actor",
                                            "uniform gamma=0.95"]
    assert not duplicates  # four configurations, seed 0 once each
    assert report.label(dict(replay="per", gamma=0.99, batch_size=128, actor_lr=None)) == "per"


def test_runs_that_share_one_learner_departure_are_named_by_their_strategy_in_table_i_and_confirm(tmp_path, capsys):
    preset = dict(gamma=0.9, train_frequency=4)  # --preset coordinate's kind of study: one learner, every arm
    for seed in range(2):
        for replay, final in (("pcper", -9.0), ("refer", -10.0), ("uniform", -11.0)):
            fake_run(tmp_path / "runs", "spread", replay, seed, [-20, final - seed], **preset)
    learner, runs = report.shared_learner(report.load_runs(tmp_path / "runs"))
    assert learner == "gamma=0.9 train_frequency=4" and sorted({r["replay"] for r in runs}) == ["pcper", "refer", "uniform"]
    report.write_report(str(tmp_path / "runs"), str(tmp_path / "out"))
    text = (tmp_path / "out" / "table.md").read_text()
    assert text.startswith("Learner: masac, every run at gamma=0.9 train_frequency=4 (the paper's settings otherwise)")
    assert "| uniform | pcper | refer |" in text and "paper: -8.4 ± 2.1" in text and "paper: -10.1 ± 2.4" in text
    assert "spread, 200 steps: pcper -9.50; strongest baseline by mean final return: refer (-10.50)" in text
    run.main(["report", "confirm", str(tmp_path / "runs"), "--ours", "pcper", "--primary", "refer",
              "--secondary", "uniform", "--out", str(tmp_path / "confirm.md")])
    assert "; every run at gamma=0.9 train_frequency=4, which the configurations' names leave out." in \
        (tmp_path / "confirm.md").read_text()
    # a departure that not every run shares stays in the names, and a folder at the paper's learner is as it was
    fake_run(tmp_path / "runs", "spread", "pcper", 5, [-20, -9], gamma=0.9)
    assert report.shared_learner(report.load_runs(tmp_path / "runs"))[0] == ""
    fake_run(tmp_path / "plain", "spread", "pcper", 0, [-20, -9])
    learner, runs = report.shared_learner(report.load_runs(tmp_path / "plain"))
    assert learner == "" and runs[0]["replay"] == "pcper"
    capsys.readouterr()


def test_the_coordination_rule_needs_both_the_return_and_the_landmarks(tmp_path, monkeypatch, capsys):
    refs = tmp_path / "reference"
    write_reference(refs, "nearest", -15.0, 1.9)
    monkeypatch.setattr(report, "REFERENCE_DIR", str(refs))
    runs = tmp_path / "runs"
    for seed in (20, 21):
        fake_run(runs, "spread", "uniform", seed, [-20, -17], occupied=1.5)  # the control
        fake_run(runs, "spread", "uniform", seed, [-20, -13.5 - seed % 2], occupied=2.5, gamma=0.95)  # -14.0: yes
        fake_run(runs, "spread", "uniform", seed, [-20, -14.5], occupied=2.5, shared_actor=True,
                 name=f"shared{seed}")  # 0.5 above: no
        fake_run(runs, "spread", "uniform", seed, [-20, -13.0], occupied=1.8, critic_layernorm=True,
                 name=f"norm{seed}")  # too few landmarks: no
    out = tmp_path / "rule.md"
    run.main(["report", "coordinate", str(runs), "--control", "uniform", "--out", str(out)])
    rows = {line.split(" | ")[0][2:]: line.split(" | ") for line in out.read_text().splitlines() if line.startswith("| uniform")}
    assert rows["uniform"][2:] == ["-17.00 ± 0.00", "1.50", "+0.00", "no |"]
    assert rows["uniform gamma=0.95"][2:] == ["-14.00 ± 0.71", "2.50", "+3.00", "yes |"]
    assert rows["uniform shared actor"][-1] == "no |" and rows["uniform critic LayerNorm"][-1] == "no |"
    assert (tmp_path / "rule.png").exists()
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        run.main(["report", "coordinate", str(runs), "--control", "per", "--out", str(tmp_path / "x.md")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--control: no finished spread runs of 'per'" in err and not (tmp_path / "x.md").exists()


def test_h1_is_judged_at_its_own_p(tmp_path):
    for seed in range(6):  # a difference of 1.3 over the same spread: Welch p = 0.037, between 0.025 and 0.05
        fake_run(tmp_path, "spread", "pcper", seed, [-30, -15 - 0.5 * seed])
        fake_run(tmp_path, "spread", "per", seed, [-30, -16.3 - 0.5 * seed])
    text = studies.confirm_markdown(report.load_runs(tmp_path), "pcper", "per", [], curve=False)
    assert "p = 0.0369 (two-sided, alone): better" in text


def test_the_mean_curve_stops_where_the_shortest_seed_does(tmp_path):
    fake_run(tmp_path, "spread", "per", 0, [-20, -18, -16])
    fake_run(tmp_path, "spread", "per", 1, [-22, -20, -18, -10, -10])
    steps, mean = studies.mean_curve(report.load_runs(tmp_path), "mean")
    assert steps.tolist() == [100, 200, 300] and mean.tolist() == [-21.0, -19.0, -17.0]


def test_noise_compares_with_the_seed_sd_of_the_longest_budget(tmp_path):
    study = tmp_path / "study"
    for seed, (short, long) in enumerate([(-10, -20), (-14, -21), (-18, -22)]):  # seed SDs 4 and 1
        fake_run(study, "spread", "per", seed, [short] * 2)
        fake_run(study, "spread", "per", seed, [long] * 3, name=f"long{seed}")
    e = dict(env="spread", run_dir="x", step=300, episodes=20, seed=0,
             mean=dict(mean=1.0, std=1.0, returns=[0.0] * 10 + [2.0] * 10))
    row = [line for line in studies.noise_markdown([e], str(study)).splitlines() if line.startswith("| `x`")][0]
    assert "| 1.00 (2) |" in row  # the 300-step runs' seed SD, 1, with 2 degrees of freedom


def test_report_long_with_fewer_evaluations_than_its_window_draws_no_running_mean(tmp_path, capsys):
    for seed in range(2):
        fake_run(tmp_path / "runs", "spread", "per", seed, [-20, -18, -17])
        fake_run(tmp_path / "runs", "spread", "pcper", seed, [-21, -19, -16])
    out = tmp_path / "long.md"
    run.main(["report", "long", str(tmp_path / "runs"), "--ours", "pcper", "--other", "per", "--budgets", "300",
              "--out", str(out)])
    assert "| pcper | none |" in out.read_text() and (tmp_path / "long.png").exists()


def test_damaged_run_folders_are_named_and_set_aside(tmp_path, capsys):
    runs = tmp_path / "runs"
    fake_run(runs, "spread", "per", 0, [-20, -15])
    for name, config, progress in (("empty-config", "{}", "step\n100\n"), ("garbage-config", "{ not json", "step\n"),
                                   ("empty-progress", json.dumps(dict(env="spread", replay="per", seed=1, steps=200)), "")):
        (runs / name).mkdir()
        (runs / name / "config.json").write_text(config)
        (runs / name / "progress.csv").write_text(progress)
    out = run.main(["report", str(runs), "--out", str(tmp_path / "rep")])
    text = open(os.path.join(out, "table.md")).read()
    assert "| spread | 200 | mean | -15.00 (n=1)" in text  # the finished run is still reported
    for name in ("empty-config", "garbage-config", "empty-progress"):
        assert name in text.split("Set aside: runs whose files are damaged:")[1]


def test_a_table_of_unfinished_runs_only_has_matching_columns(tmp_path):
    fake_run(tmp_path, "spread", "per", 0, [-20], steps=5000)
    text = report.table_markdown(report.load_runs(tmp_path))
    header, separator = [line for line in text.splitlines() if line.startswith("|")][:2]
    assert header.count("|") == separator.count("|")


def test_confirm_and_noise_refuse_what_cannot_make_their_test(tmp_path, capsys):
    for seed in range(3):
        fake_run(tmp_path / "runs", "spread", "per", seed, [-20, -15 - seed])
    fake_run(tmp_path / "runs", "spread", "pcper", 0, [-20, -14])  # one seed
    for argv, message in ((["confirm", str(tmp_path / "runs"), "--ours", "pcper", "--primary", "per"],
                           "fewer than 2 finished seeds"),
                          (["confirm", str(tmp_path / "runs"), "--ours", "per", "--primary", "per"],
                           "must name different configurations"),
                          (["noise", str(tmp_path / "empty.json"), "--seeds-from", str(tmp_path / "runs")],
                           "empty.json cannot be read"),
                          (["noise", str(tmp_path / "e.json"), "--seeds-from", str(tmp_path / "runs"), "--block", "20"],
                           "--block 20 is more than the 12 episodes"),
                          (["noise", str(tmp_path / "e.json"), str(tmp_path / "e.json"), "--seeds-from",
                            str(tmp_path / "runs")], "a file is given twice"),
                          (["noise", str(tmp_path / "e.json"), "--seeds-from", str(tmp_path / "none")],
                           "holds no runs"),
                          (["noise", str(tmp_path / "hopper.json"), "--seeds-from", str(tmp_path / "runs")],
                           "evaluations of hopper, but --seeds-from"),
                          (["coordinate", str(tmp_path / "runs"), "--control", "per", "--margin", "nan"],
                           "--margin must be a finite number >= 0"),
                          (["coordinate", str(tmp_path / "runs"), "--control", "per", "--margin", "-100"],
                           "--margin must be a finite number >= 0")):
        (tmp_path / "none").mkdir(exist_ok=True)
        evaluation = dict(env="spread", run_dir="r", step=1, episodes=12, seed=0,
                          mean=dict(mean=-1.0, std=1.0, returns=[-1.0] * 12))
        (tmp_path / "e.json").write_text(json.dumps(evaluation))
        (tmp_path / "hopper.json").write_text(json.dumps(dict(evaluation, env="hopper", sum=evaluation["mean"])))
        (tmp_path / "empty.json").write_text("{}")
        with pytest.raises(SystemExit) as e:
            run.main(["report", *argv, "--out", str(tmp_path / "x.md")])
        err = capsys.readouterr().err
        assert e.value.code == 2 and message in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "x.md").exists()


def test_every_headline_interval_the_readmes_quote_is_in_a_committed_table():
    import re
    tables = "".join(open(p).read() for p in glob.glob(os.path.join(HERE, "results", "*", "table.md")))
    pattern = re.compile(r"([+−-]?\d+\.\d) % \[([+−-]?\d+\.\d), ([+−-]?\d+\.\d)\]")
    quoted = [m.groups() for path in ("README.md", "results/README.md")
              for m in pattern.finditer(open(os.path.join(HERE, path)).read())]
    assert len(quoted) >= 3
    for gain, low, high in quoted:
        text = f"{gain} % [{low}, {high}]".replace("−", "-")
        assert text in tables, text


def test_every_signed_interval_the_readmes_quote_is_in_a_committed_report():
    # a difference's interval is printed with both signs, [-0.83, +0.40]: each one quoted must be in a
    # committed report, so that regenerating a report cannot leave a stale number in the prose
    import re
    reports = "".join(open(p).read() for p in glob.glob(os.path.join(HERE, "results", "**", "*.md"), recursive=True)
                      if not p.endswith("README.md"))
    pattern = re.compile(r"\[[+−-]\d+\.\d+, [+−-]\d+\.\d+\]")
    quoted = {m.group().replace("−", "-") for path in ("README.md", "results/README.md")
              for m in pattern.finditer(open(os.path.join(HERE, path)).read())}
    assert len(quoted) >= 10
    assert sorted(q for q in quoted if q not in reports) == []


def saved_figures(monkeypatch):
    """Every figure savefig is called on, kept open for the test to read (nothing is written)."""
    import matplotlib.figure
    figures = []
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda fig, path, **kw: figures.append(fig))
    return figures


def test_a_configuration_has_one_colour_in_every_figure_and_none_is_a_references():
    windows = ["pcper quantile f=0.2", "pc quantile f=0.2", "pcper consistency", "pcper quantile f=0.05"]
    for name in list(run.STRATEGIES) + windows:
        assert report.colour(name, {name}) == report.colour(name, set(run.STRATEGIES) | set(windows))
        assert report.colour(name, {name}) not in ("black", "grey", "#000000", "#808080")
    # names the palette does not know still differ within a figure, and keep their colour where
    # no other configuration of the figure asks for it
    assert not set(report.OTHER_COLOURS) & set(report.PALETTE.values())
    assert len(set(report.PALETTE.values())) == len(report.PALETTE)
    arms = [f"uniform arm {k}" for k in range(len(report.OTHER_COLOURS))]
    assert len({report.colour(a, set(arms)) for a in arms}) == len(arms)
    assert report.colour("uniform gamma=0.95", {"uniform gamma=0.95", "uniform"}) == \
        report.colour("uniform gamma=0.95", {"uniform gamma=0.95"})


def test_many_configurations_get_a_panel_each_beside_the_baselines(tmp_path, monkeypatch):
    figures = saved_figures(monkeypatch)
    names = ["uniform", "per"] + [f"pcper quantile f={f}" for f in (0.05, 0.1, 0.2, 0.3, 0.5)]
    for name in names:
        for seed in range(2):
            fake_run(tmp_path, "spread", "pcper" if "f=" in name else name, seed, [-30, -20 - seed],
                     name=f"{name}__{seed}".replace(" ", "_"), **({"controller": "quantile",
                     "window_frac": float(name.split("f=")[1])} if "f=" in name else {}))
    runs = report.load_runs(tmp_path)
    present = sorted({r["replay"] for r in runs})
    report.plot_curves(runs, "spread", present, tmp_path / "c.png", "many")
    panels = [ax for ax in figures[-1].axes if ax.axison]
    assert len(panels) == 5  # one per window; uniform and per thin in each
    for ax in panels:
        labels = [l.get_label() for l in ax.lines]
        assert "uniform (n=2)" in labels and "per (n=2)" in labels
        assert any(t.get_visible() for t in ax.get_xticklabels())  # a panel with none below keeps its steps


def test_a_one_seed_figure_does_not_promise_a_band(tmp_path, monkeypatch):
    figures = saved_figures(monkeypatch)
    fake_run(tmp_path, "spread", "uniform", 0, [-30, -20])
    fake_run(tmp_path, "spread", "pcper", 0, [-30, -20], window=0.2)
    runs = report.load_runs(tmp_path)
    report.plot_curves(runs, "spread", ["uniform", "pcper"], tmp_path / "c.png", "one seed")
    assert figures[-1].axes[0].get_legend().get_title().get_text() == "one seed: no band"
    report.plot_diagnostics(runs, "spread", tmp_path / "d.png")
    assert "one seed a configuration" in figures[-1]._suptitle.get_text()
    # every data panel keeps its step labels, the drift panel among them
    data = [ax for ax in figures[-1].axes if ax.axison]
    assert len(data) == 6 and all(ax.get_xlabel() == "environment steps" or ax in data[:3] for ax in data)
    assert all(any(t.get_visible() for t in ax.get_xticklabels()) for ax in data)


def test_configurations_at_one_window_fraction_are_drawn_apart():
    xs = report.spread_apart([1.0, 1.0, 1.0, 0.2, 0.5])
    assert len(set(np.round(xs, 6))) == 5 and xs[3] == 0.2 and xs[4] == 0.5
    assert np.mean(xs[:3]) == pytest.approx(1.0)  # the group stays centred on its fraction


def test_the_long_figure_marks_plateaus_budgets_and_references(tmp_path, monkeypatch):
    figures = saved_figures(monkeypatch)
    for seed in range(2):
        fake_run(tmp_path, "spread", "per", seed, list(np.minimum(np.arange(40), 20) * 0.5 - 30 + seed))
        fake_run(tmp_path, "spread", "uniform", seed, list(np.minimum(np.arange(40), 10) * 0.5 - 30 + seed))
    runs = report.load_runs(tmp_path)
    studies.plot_long(runs, ["per", "uniform"], tmp_path / "l.png", 5, 0.5, [2000, 4000])
    whole, zoom = figures[-1].axes
    labels = [l.get_label() for l in zoom.lines]
    assert sum("plateau" in l for l in labels) == 2
    plateau = studies.plateau_step(*studies.mean_curve([r for r in runs if r["replay"] == "per"], "mean"), 5, 0.5)
    assert plateau is not None and f"per: plateau {plateau:,}" in labels
    assert any(l.startswith("random play") or l.startswith("scripted") for l in [x.get_label() for x in whole.lines])
    assert len(zoom.collections) == 2  # a band per configuration


def test_the_cost_figure_is_drawn_from_the_committed_table():
    import bench
    curves = bench.overhead_curves(open(os.path.join(HERE, "results", "cost.md")).read())
    assert sorted(curves) == [3, 6] and dict(curves[3]["pcper"])[1e6] == pytest.approx(0.086)
    assert [x for x, _ in curves[6]["uniform"]] == [1e4, 1e5, 1e6]  # 5e6 rows at 6 agents were skipped


def test_a_report_names_the_commits_of_runs_made_from_different_code(tmp_path):
    import training
    first = run.main([*TINY, "--runs-dir", str(tmp_path), "--steps", "60", "--seed", "0"])
    config = training.read_config(os.path.join(first, "config.json"))
    assert (config["commit"], config["dirty"]) == tuple(training.code_version().values())
    out = report.write_report(str(tmp_path), str(tmp_path / "one"))
    assert "different code" not in open(os.path.join(out, "table.md")).read()  # one commit (or none)
    second = run.main([*TINY, "--runs-dir", str(tmp_path), "--steps", "60", "--seed", "1"])
    edited = training.read_config(os.path.join(second, "config.json"))
    training.write_json(os.path.join(second, "config.json"), dict(edited, commit="0123456789abcdef", dirty=True))
    text = open(os.path.join(report.write_report(str(tmp_path), str(tmp_path / "two")), "table.md")).read()
    assert "Made from different code: " in text and "0123456789+dirty (1 run)" in text
    import grid
    assert grid.same_experiment(config, edited) is False  # another seed
    assert grid.same_experiment(config, dict(config, commit="0123456789abcdef", dirty=True))  # the same run


def test_a_budget_column_names_its_steps():
    assert [studies.kilo(b) for b in (1500, 2500, 25000, 100000, 400000)] == ["1.5k", "2.5k", "25k", "100k", "400k"]


def test_a_report_sets_aside_a_progress_csv_that_is_not_a_runs(tmp_path):
    good = run.main([*TINY, "--runs-dir", str(tmp_path), "--steps", "60", "--seed", "0"])
    bad = run.main([*TINY, "--runs-dir", str(tmp_path), "--steps", "60", "--seed", "1"])
    open(os.path.join(bad, "progress.csv"), "w").write("\x00\x01 garbage\nmore,garbage\n")
    runs = {r["dir"]: r for r in report.load_runs(str(tmp_path))}
    assert runs[bad]["damaged"] == "progress.csv has no step column (not a run's rows)" and not runs[good]["damaged"]
    report.write_report(str(tmp_path), str(tmp_path / "report"))  # the good run's report, no KeyError


def test_a_report_of_a_folder_that_cannot_be_written_is_one_line(tmp_path, capsys, monkeypatch):
    run.main([*TINY, "--runs-dir", str(tmp_path), "--steps", "60"])
    real = report._can_write_under

    def read_only(folder):
        if (os.path.abspath(folder) + os.sep).startswith(str(tmp_path) + os.sep):
            raise report.argparse.ArgumentTypeError(f"{folder} cannot be written (read-only)")
        real(folder)
    monkeypatch.setattr(report, "_can_write_under", read_only)
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        run.main(["report", str(tmp_path)])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "the report's default folder" in err and "give --out elsewhere" in err
    assert run.main(["report", str(tmp_path), "--out", str(tmp_path.parent / f"{tmp_path.name}-elsewhere")])


@pytest.mark.parametrize("command", [["noise", "e.json", "--seeds-from", "runs"], ["confirm", "runs", "--ours", "a",
                                     "--primary", "b"], ["long", "runs", "--ours", "a", "--other", "b", "--budgets", "1"],
                                     ["curves", "runs", "--configurations", "a", "--budgets", "1"],
                                     ["coordinate", "runs", "--control", "a"]])
def test_every_study_command_writes_markdown_only(command, capsys):
    with pytest.raises(SystemExit) as stop:
        run.main(["report", *command, "--out", "x.txt"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "--out: must name a .md file" in err and len(err.strip().splitlines()) == 1
