"""The `mask` command as a user meets it: bad input is a clear error and a non-zero exit."""

from __future__ import annotations

import subprocess
import sys

import pytest


def mask(*args: str, env_home) -> subprocess.CompletedProcess:
    import os

    env = {**os.environ, "MASK_HOME": str(env_home)}
    env.pop("MLFLOW_TRACKING_URI", None)
    return subprocess.run([sys.executable, "-m", "mask.cli", *args], capture_output=True, text=True, env=env,
                          timeout=120)


@pytest.mark.parametrize("args, message", [
    (["train", "--k", "6"], "'k' must be in 0..N = 0..5"),
    (["train", "--algo", "nope"], "unknown algorithm 'nope'"),
    (["train", "--set", "alpha=0.5"], "unknown config key 'alpha'"),
    (["train", "--set", "risk_param=1.5"], "CVaR alpha"),
    (["train", "--env", "macf", "--k", "3"], "0..2"),
])
def test_bad_train_input_exits_2_naming_the_problem(tmp_path, args, message):
    out = mask(*args, env_home=tmp_path)
    assert out.returncode == 2, out.stderr
    assert message in out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "runs").exists()  # nothing was created


def test_help_lists_every_config_key_with_its_default(tmp_path):
    out = mask("train", "--help", env_home=tmp_path)
    assert out.returncode == 0
    for key in ("lambda_repr", "erasure_p", "risk_param", "ste", "td_lambda", "env_params"):
        assert key in out.stdout


def test_unknown_experiment_file_is_a_clear_error(tmp_path):
    out = mask("reproduce", "--profile", "quick", str(tmp_path / "nope.toml"), env_home=tmp_path)
    assert out.returncode == 2 and "nope.toml" in out.stderr and "Traceback" not in out.stderr


def test_figures_with_no_runs_says_how_to_make_them(tmp_path):
    out = mask("figures", "--out", str(tmp_path / "reports"), env_home=tmp_path)
    assert out.returncode == 0 and "make reproduce" in out.stdout
