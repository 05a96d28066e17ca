"""A new environment is one module and its registration (``tests/toy_env.py``, nothing else edited): the quick
profile of a one-series experiment file runs on it, and what the harness knows about it (paper protocol,
headline metrics, throughput) comes from its registration."""

from __future__ import annotations

import toy_env

from mask import config, envs, experiments, schema, throughput, tracked_run, tracking
from mask.reports import generic


def test_the_quick_profile_of_a_one_series_file_runs_on_a_registered_environment(home, tmp_path):
    f = tmp_path / "corridor.toml"
    f.write_text(
        f'experiment = "corridor"\nenv = "{toy_env.NAME}"\nseeds = [1]\n[[series]]\nlabel = "QMIX"\nalgo = "qmix"\n'
    )
    exp = experiments.load_experiment(f)
    assert "quick" in exp.profiles and "short" not in exp.profiles  # short declares its environments
    (spec,) = experiments.expand(exp, "quick")
    cfg = config.resolve(spec.overrides)
    assert (cfg.env, cfg.profile, cfg.t_max, cfg.test_interval) == (toy_env.NAME, "quick", 3_000, 1_000)
    result = tracked_run.train(cfg, experiment=exp.name, tags=spec.tags)
    assert result.status == "FINISHED", result.reason
    steps = [m.step for m in tracking.metric_history(result.run_id, schema.M_TEST_RETURN)]
    assert steps == [0, 1_000, 2_000, 3_000]
    assert tracking.get_run(result.run_id).data.tags[schema.TAG_PROFILE] == "quick"


def test_what_the_harness_knows_about_it_comes_from_its_registration():
    facts = envs.facts(toy_env.NAME)
    paper = config.resolve({"env": toy_env.NAME, "algo": "qmix"})
    assert (paper.t_max, paper.test_episodes) == (facts.paper_t_max, facts.test_episodes) == (20_000, 4)
    exp = experiments.Experiment("c", toy_env.__file__, toy_env.NAME, [1], {}, {}, [])
    assert generic.metrics_of(exp) == (schema.M_TEST_RETURN,)
    assert throughput.steps_per_s("qmix", toy_env.NAME) == throughput.DEFAULT_STEPS_PER_S
