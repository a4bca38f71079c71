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


def test_a_pcper_py_beside_the_example_is_the_one_it_uses(tmp_path):
    import shutil
    import subprocess
    import sys
    (tmp_path / "pcper.py").write_text("raise ImportError('the parent folder copy')\n")
    (tmp_path / "x").mkdir()
    shutil.copy(os.path.join(HERE, "examples", "sac_pendulum.py"), tmp_path / "x")
    (tmp_path / "x" / "pcper.py").write_text("raise ImportError('the copy beside the script')\n")
    out = subprocess.run([sys.executable, str(tmp_path / "x" / "sac_pendulum.py"), "--help"], capture_output=True,
                         text=True, timeout=120)
    assert "the copy beside the script" in out.stderr  # not the parent folder's, and not the repository's


def test_the_installed_package_imports_every_module_outside_the_repository(tmp_path):
    import re
    import subprocess
    import sys
    wheels, site = tmp_path / "wheels", tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheels),
                    HERE], check=True, timeout=600, capture_output=True)
    (wheel,) = wheels.glob("*.whl")
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
                   check=True, timeout=600, capture_output=True)
    listed = re.search(r"py-modules = \[(.*?)\]", open(os.path.join(HERE, "pyproject.toml")).read()).group(1)
    modules = [m.strip().strip('"') for m in listed.split(",")]
    expected = {f[:-3] for f in os.listdir(HERE) if f.endswith(".py") and not f.startswith("test_")} - {"bench"}
    assert set(modules) == expected
    env = {**os.environ, "PYTHONPATH": str(site)}
    code = "import " + ", ".join(modules) + "; import run; print(run.__file__)"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip().startswith(str(site)), out.stderr
