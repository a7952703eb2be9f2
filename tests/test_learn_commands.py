"""`cdec-sumo train` and `cdec-sumo evaluate` from the command line."""

import pandas as pd
import pytest

from cdec_sumo.cli import main
from cdec_sumo.learn import loop
from cdec_sumo.learn.checkpoint import read_checkpoint

from conftest import scenario_toml


@pytest.fixture
def scenario(write_scenario):
    return str(write_scenario(scenario_toml(horizon=4, extra="[learning]\nbatch = 4\ncritic_steps = 1\n")))


def _train(scenario, out, *extra):
    return main(["train", scenario, "--algo", "fafc", "--out", str(out), "--no-progress", *extra])


def test_train_writes_checkpoint_metrics_and_curve_then_resumes(scenario, tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(scenario, out, "--iters", "3", "--checkpoint-every", "2") == 0
    for name in ("checkpoint.pt", "metrics.parquet", "metrics.csv", "learning_curve.png", "run.json"):
        assert (out / name).stat().st_size > 0, name
    meta, _ = read_checkpoint(out / "checkpoint.pt")
    assert meta["iteration"] == 3 and meta["hparams"]["batch"] == 4  # from the [learning] table
    df = pd.read_parquet(out / "metrics.parquet")
    assert df["iteration"].tolist() == [1, 2, 3]
    assert {"objective", "critic_loss", "wall_s"} <= set(df.columns)
    assert "trained to iteration 3" in capsys.readouterr().out

    assert _train(scenario, out, "--iters", "3") == 2  # an existing run is not overwritten
    assert "--resume" in capsys.readouterr().err
    assert _train(scenario, out, "--iters", "5", "--resume") == 0
    assert pd.read_csv(out / "metrics.csv")["iteration"].tolist() == [1, 2, 3, 4, 5]
    assert main(["train", scenario, "--algo", "mcac", "--out", str(out), "--resume", "--iters", "6"]) == 2


def test_ctrl_c_keeps_the_last_finished_iteration(scenario, tmp_path, monkeypatch, capsys):
    step = loop.Learner.step

    def interrupted(self):
        if self.iteration == 2:
            raise KeyboardInterrupt
        return step(self)

    monkeypatch.setattr(loop.Learner, "step", interrupted)
    out = tmp_path / "run"
    assert _train(scenario, out, "--iters", "10") == 130
    meta, state = read_checkpoint(out / "checkpoint.pt")
    assert meta["iteration"] == 2
    assert pd.read_csv(out / "metrics.csv")["iteration"].tolist() == [1, 2]
    assert (out / "learning_curve.png").exists()
    assert "interrupted at iteration 2" in capsys.readouterr().out


@pytest.mark.parametrize("args, message", [
    (["--algo", "nope"], "--algo: unknown algorithm"),
    (["--algo", "fafc", "--hp", "bogus=1"], "--hp: bogus: unknown hyper-parameter"),
    (["--algo", "fafc", "--hp", "lr_actor=fast"], "--hp: lr_actor: must be float"),
    (["--algo", "fafc", "--iters", "0"], "--iters: must be positive"),
])
def test_bad_train_arguments_are_one_line_errors(scenario, tmp_path, capsys, args, message):
    assert main(["train", scenario, "--out", str(tmp_path / "x"), "--no-progress", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_bad_learning_table_names_the_scenario_field(write_scenario, tmp_path, capsys):
    path = write_scenario(scenario_toml(extra="[learning]\nbatch = -3\n"))
    assert main(["train", str(path), "--algo", "fafc", "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    assert f"{path}: learning.batch: must be positive" in capsys.readouterr().err


def test_evaluate_prints_confidence_intervals_for_heuristics_and_checkpoints(scenario, tmp_path, capsys):
    assert main(["evaluate", scenario, "--policy", "uniform", "--episodes", "6", "--batch", "4",
                 "--no-progress"]) == 0
    text = capsys.readouterr().out
    for kpi in ("objective", "revenue", "served_rate", "qos_penalty"):
        assert kpi in text and "±" in text.split(kpi, 1)[1].splitlines()[0]
    out = tmp_path / "run"
    assert _train(scenario, out, "--iters", "1") == 0
    capsys.readouterr()
    assert main(["evaluate", scenario, "--policy", str(out / "checkpoint.pt"), "--episodes", "4",
                 "--no-progress"]) == 0
    assert "objective" in capsys.readouterr().out
    assert main(["evaluate", scenario, "--policy", str(tmp_path / "missing.pt"), "--no-progress"]) == 2


def test_cli_lists_every_algorithm_without_importing_torch():
    import subprocess
    import sys

    from cdec_sumo.learn.algorithms import ALGORITHMS
    from cdec_sumo.learn.commands import ALGORITHM_NAMES

    assert tuple(ALGORITHMS) == ALGORITHM_NAMES
    code = "import sys, cdec_sumo.cli as c; c.build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
