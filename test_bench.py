"""bench.py's command line: the one-agent step against another copy of pcper.py."""

import subprocess
import sys

import pytest


def bench(*args):
    return subprocess.run([sys.executable, "bench.py", *args], capture_output=True, text=True)


def test_one_agent_bench_times_a_baseline_pcper_beside_this_one():
    out = bench("--only", "one-agent", "--quick", "--baseline", "pcper.py")
    assert out.returncode == 0, out.stderr
    assert "| baseline pcper.py pcper |" in out.stdout
    assert "The baseline is " in out.stdout and "pcper.py pcper / the baseline's: " in out.stdout
    assert "| pcper.py pcper, its core calls alone |" in out.stdout
    assert "core calls alone / the baseline's: " in out.stdout


def test_a_baseline_that_is_not_a_pcper_py_is_one_line_and_status_2(tmp_path):
    (tmp_path / "other.py").write_text("x = 1\n")
    for path, why in ((tmp_path / "missing.py", "no file"), (tmp_path / "other.py", "no ReplayBuffer")):
        out = bench("--only", "one-agent", "--quick", "--baseline", str(path))
        assert out.returncode == 2 and why in out.stderr and "Traceback" not in out.stderr, out.stderr
    out = bench("--only", "replay", "--quick", "--baseline", "pcper.py")
    assert out.returncode == 2 and "--baseline needs --only one-agent" in out.stderr


def test_one_agent_bench_uses_a_pcper_py_without_the_one_agent_form_as_it_was_used(tmp_path):
    # pcper.py as it was before it took sizes as ints (one-element lists, a state) from this repository's history
    old = subprocess.run(["git", "show", "c382855:pcper.py"], capture_output=True, text=True)
    if old.returncode:
        pytest.skip("this checkout has no history to take the older pcper.py from")
    (tmp_path / "pcper.py").write_text(old.stdout)
    out = bench("--only", "one-agent", "--quick", "--baseline", str(tmp_path / "pcper.py"))
    assert out.returncode == 0, out.stderr
    assert "| baseline pcper.py pcper |" in out.stdout


def test_one_agent_bench_times_this_pcper_against_itself_without_its_one_row_paths():
    out = bench("--only", "one-agent", "--quick", "--baseline", "general")
    assert out.returncode == 0, out.stderr
    assert "The baseline is this pcper.py with its one-row paths off; pcper.py pcper / the baseline's: " in out.stdout


def test_the_general_paths_store_and_draw_what_the_one_row_paths_do():
    import numpy as np
    import bench as bench_module
    import pcper

    def run(module):
        buf, rng, drawn = module.ReplayBuffer(3, 1, None, 300, strategy="pcper", seed=0), np.random.default_rng(1), []
        for _ in range(250):
            buf.add(rng.normal(size=3).astype(np.float32), np.tanh(rng.normal(size=1)).astype(np.float32),
                    float(rng.normal()), rng.normal(size=3).astype(np.float32),
                    psi=dict(mean=rng.normal(size=1), log_std=np.zeros(1), u=np.zeros(1)))
        for _ in range(20):
            batch = buf.sample(8)
            buf.update(batch.idx, td_error=np.abs(rng.normal(size=8)),
                       psi_new=dict(mean=rng.normal(size=(8, 1)), log_std=np.zeros((8, 1))))
            drawn.append(batch.idx)
        return np.array(drawn), buf.record.copy(), buf.priority.copy()
    general = bench_module.general_pcper()
    assert general._pack_one(None, None, None, None, None, None) is None
    for a, b in zip(run(pcper), run(general)):
        np.testing.assert_array_equal(a, b)
