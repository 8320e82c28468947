"""Every experiment script runs for a step or two in tmp_path, and resumes."""

import importlib.util
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_train_two_stack_script(tmp_path, capsys):
    mod = _load("train_two_stack")
    args = [
        "--preset",
        "smoke",
        "--workdir",
        str(tmp_path),
        "--no-progress",
        "--set",
        "loop.total_steps=2",
        "--set",
        "loop.checkpoint_every=1",
    ]
    metrics = mod.main(args)
    assert set(metrics) == {"loss", "accuracy"}
    assert (tmp_path / "ckpt" / "2").is_dir()
    # Resumed with more steps: continues from step 2.
    mod.main(args[:-4] + ["--set", "loop.total_steps=3"])
    assert (tmp_path / "ckpt" / "3").is_dir()
    with pytest.raises(SystemExit, match="no field"):
        mod.main(["--preset", "smoke", "--workdir", str(tmp_path), "--set", "loop.steps=1"])


def test_train_two_stack_script_names_a_missing_weight_file(tmp_path):
    mod = _load("train_two_stack")
    with pytest.raises(FileNotFoundError, match="weight file not found: .*nope.npy"):
        mod.main(
            [
                "--preset",
                "smoke",
                "--workdir",
                str(tmp_path),
                "--no-progress",
                "--spatial-weights",
                str(tmp_path / "nope.npy"),
            ]
        )
    with pytest.raises(SystemExit, match="--config: no such file"):
        mod.main(["--config", str(tmp_path / "missing.json")])


def test_onpolicy_script_names_a_bad_setting(tmp_path):
    # The rounds themselves: tests/test_flight.py (the driver) and the introspection run's tests.
    mod = _load("onpolicy")
    with pytest.raises(SystemExit, match="rounds"):
        mod.main(["--config", "smoke", "--workdir", str(tmp_path), "--set", "rounds=-1"])
    with pytest.raises(SystemExit, match="systems"):
        mod.main(["--config", "smoke", "--workdir", str(tmp_path), "--set",
                  'introspection.data.systems=["vo","depth_cnn"]'])  # fmt: skip
