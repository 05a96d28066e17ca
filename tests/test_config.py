"""The typed config: layering, validation with clear errors, run keys; the registry's declarations."""

from __future__ import annotations

import pytest

from mask import config, envs, registry
from mask.config import ConfigError, resolve


def test_every_registered_algorithm_resolves_on_every_environment():
    for name in registry.names():
        spec = registry.get(name)
        for env in envs.ENV_NAMES:
            cfg = resolve({"algo": name, "env": env})
            # the declaration's slots and defaults are what the resolved config holds
            for slot, value in spec.slots().items():
                assert getattr(cfg, slot) == value, (name, slot)
            for key, value in {**spec.defaults, **spec.env_defaults.get(env, {})}.items():
                assert getattr(cfg, key) == value, (name, env, key)


def test_paper_protocol_defaults():
    assert resolve({"env": "hallway_group"}).test_episodes == 100
    assert resolve({"env": "macf"}).test_episodes == 10
    assert resolve({"env": "hallway_group"}).t_max == 2_050_000
    assert resolve({"env": "macf", "profile": "paper"}).t_max == 2_010_000
    assert resolve({"env": "macf", "profile": "quick"}).t_max < 100_000


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"lambda_reprr": 1.0}, "unknown config key 'lambda_reprr' (did you mean 'lambda_repr'?)"),
        ({"k": 6}, "'k' must be in 0..N = 0..5"),
        ({"env": "macf", "k": 3}, "0..2"),
        ({"risk_param": 0.0}, "CVaR alpha"),
        ({"risk_param": 1.5}, "CVaR alpha"),
        ({"algo": "qmixx"}, "unknown algorithm 'qmixx'"),
        ({"env": "hallway_grp"}, "unknown environment 'hallway_grp'"),
        ({"lr": "fast"}, "'lr' expects a number"),
        ({"batch_size": 2.5}, "'batch_size' expects an integer"),
        ({"erasure_p": 1.2}, "erasure_p"),
        ({"algo": "qmix", "risk": "cvar"}, "scalar Q head"),
        ({"env.lengths": [0, 3]}, "bad environment parameters"),
        ({"env.colour": "red"}, "bad environment parameters"),
        ({"batch_size": 64, "buffer_size": 10}, "cannot exceed buffer_size"),
    ],
)
def test_bad_input_names_the_problem(overrides, message):
    with pytest.raises(ConfigError) as err:
        resolve(overrides)
    assert message in str(err.value)


def test_cli_strings_are_coerced_and_env_params_collected():
    cfg = resolve(
        config.parse_set(["lr=1e-3", "encoder=true", "k=2", "env.lengths=[3,3,4]", "env.group_ids=[0,0,1]"])
    )
    assert cfg.lr == 1e-3 and cfg.encoder is True and cfg.k == 2
    assert cfg.n_agents == 3 and cfg.env_params["lengths"] == [3, 3, 4]


def test_cvar_alpha_one_is_allowed_and_k_minus_one_means_n():
    cfg = resolve({"risk_param": 1.0})
    assert cfg.k_effective == cfg.n_agents == 5


def test_run_key_ignores_logging_cadence_only():
    a = resolve({"seed": 1})
    assert config.run_key(a) == config.run_key(
        resolve({"seed": 1, "log_interval": 5000, "checkpoint_interval": 1000})
    )
    assert config.run_key(a) != config.run_key(resolve({"seed": 2}))
    assert config.run_key(a) != config.run_key(resolve({"seed": 1, "lambda_repr": 0.5}))


@pytest.mark.parametrize("text", ["inf", "-inf", "Infinity", "-Infinity", "1e999", "nan", "NaN"])
@pytest.mark.parametrize("key", ["lr", "gamma", "erasure_p", "risk_param", "grad_clip", "repr_grad_ratio"])
def test_non_finite_floats_are_refused_for_every_float_key(key, text):
    """`--set lr=inf` passed every range check (inf > 0) and trained into a FAILED run."""
    with pytest.raises(ConfigError) as err:
        resolve(config.parse_set([f"{key}={text}"]))
    assert f"'{key}' expects a finite number" in str(err.value)


def test_every_float_key_refuses_inf_and_nan():
    import dataclasses
    import math

    floats = [f.name for f in dataclasses.fields(config.RunConfig) if config._TYPES[f.name] is float]
    assert "lr" in floats and len(floats) > 10
    for key in floats:
        for value in (math.inf, -math.inf, math.nan, "inf"):
            with pytest.raises(ConfigError, match="finite"):
                resolve({key: value})
    with pytest.raises(ConfigError, match="finite"):
        config.validate(config.RunConfig(lr=math.inf))  # built directly, not through resolve()


def test_non_finite_environment_parameters_are_refused():
    with pytest.raises(ConfigError, match=r"'env\.lengths' must be finite"):
        resolve(config.parse_set(["env.lengths=[3, Infinity]"]))
