"""examples/: the single-agent SAC on Pendulum runs with pcper.py as its buffer, for every strategy."""

import importlib.util
import os

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))


def example():
    spec = importlib.util.spec_from_file_location("sac_pendulum", os.path.join(HERE, "examples", "sac_pendulum.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("flags", [["--replay", "uniform"], ["--replay", "per"], ["--replay", "pcper"],
                                   ["--replay", "pcper", "--controller", "quantile", "--window-frac", "0.25"]])
def test_sac_pendulum_runs_a_few_hundred_steps(tmp_path, flags):
    out = tmp_path / "eval.csv"
    rows = example().main([*flags, "--total-timesteps", "300", "--learning-starts", "150", "--eval-every", "150",
                           "--eval-episodes", "1", "--out", str(out)])
    assert [r[0] for r in rows] == [150, 300] and all(-2000 < r[1] <= 0 for r in rows)
    assert out.read_text().splitlines()[0] == "step,eval_return,window_frac,zeta"
    if "--window-frac" in flags:
        assert rows[-1][2] < 0.6  # the quantile window binds


def test_an_existing_out_is_refused_in_one_line(tmp_path, capsys):
    out = tmp_path / "eval.csv"
    out.write_text("kept")
    with pytest.raises(SystemExit) as e:
        example().main(["--total-timesteps", "300", "--learning-starts", "150", "--out", str(out)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "exists already" in err and len(err.strip().splitlines()) == 1
    assert out.read_text() == "kept"
