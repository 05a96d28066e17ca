"""mask.experiments: the shared reading of the TOML files, the budget profiles declared once
(studies/profiles.toml), and the reports' catalog derived from the experiment files."""

from __future__ import annotations

import inspect

import pytest

from mask import experiments, profiles, study, tomlfile
from mask.reports import catalog


def _write(path, body: str):
    path.write_text(body)
    return path


# The shipped experiment files that keep a budget of their own, and why (each is a decision recorded at that
# budget, which a later move of the shared profile must not re-key).
OWN_BUDGETS = {
    # the MACF component ladder decided MASK's MACF defaults at 500k steps (issue 21) before the short profile's
    # MACF budget moved to 1M (issue 23)
    "ablation_mask_components_macf.toml": {"short": {"t_max": 500_000}},
}


def test_every_experiment_file_gets_the_shared_profiles_and_declares_none_itself():
    shared = profiles.load()
    assert {"paper", "short", "quick", "smoke"} <= set(shared)
    for f in tomlfile.studies_dir().glob("*.toml"):
        data = tomlfile.read(f)
        if "series" not in data:
            continue
        own = OWN_BUDGETS.get(f.name)
        assert data.get("profiles") == own, f"{f.name}: budgets belong in studies/profiles.toml"
        exp = experiments.load_experiment(f)
        for name, prof in shared.items():
            assert (name in exp.profiles) == (prof.for_env(exp.env) is not None), (f.name, name)


def test_paper_profile_is_the_run_configs_defaults():
    from mask import envs

    assert profiles.load()["paper"].for_env("macf") == {}
    spec = next(s for s in experiments.expand(experiments.load_experiment("fig3_macf.toml"), "paper"))
    assert spec.t_max == envs.facts("macf").paper_t_max


def test_a_profile_that_declares_environments_does_not_exist_for_others(tmp_path):
    shared = profiles.load()
    assert shared["short"].for_env("hallway") is None
    assert shared["short"].for_env("macf")["t_max"] == 1_000_000
    f = _write(
        tmp_path / "h.toml",
        'experiment = "h"\nenv = "hallway"\nseeds = [1]\n[[series]]\nlabel = "QMIX"\nalgo = "qmix"\n',
    )
    exp = experiments.load_experiment(f)
    assert "short" not in exp.profiles and "paper" in exp.profiles
    with pytest.raises(experiments.ExperimentError, match="no profile 'short'"):
        experiments.expand(exp, "short")


def test_a_file_may_override_a_shared_profile_or_add_its_own(tmp_path):
    f = _write(
        tmp_path / "e.toml",
        'experiment = "e"\nenv = "hallway_group"\nseeds = [1]\n'
        "[profiles.short]\nt_max = 1_000\n[profiles.mine]\nt_max = 500\n"
        '[[series]]\nlabel = "QMIX"\nalgo = "qmix"\n',
    )
    exp = experiments.load_experiment(f)
    assert exp.profiles["short"]["t_max"] == 1_000 and exp.profiles["short"]["checkpoint_interval"] == 20_000
    assert exp.profiles["mine"] == {"t_max": 500}
    assert "quick" in exp.profiles


def test_a_new_shared_profile_is_one_table(tmp_path, monkeypatch):
    _write(
        tmp_path / profiles.FILE,
        "[tiny]\nt_max = 300\n[long]\nseeds = [4]\n[long.macf]\nt_max = 900\n",
    )
    monkeypatch.setattr(tomlfile, "studies_dir", lambda: tmp_path)
    shared = profiles.load()
    assert shared["tiny"].for_env("hallway_group") == {"t_max": 300} == shared["tiny"].for_env("macf")
    assert shared["long"].for_env("macf") == {"seeds": [4], "t_max": 900}
    assert shared["long"].for_env("hallway_group") is None


def test_sweep_and_study_read_files_through_the_shared_module():
    src = inspect.getsource(study)
    assert "sweep._" not in src and "tracking._" not in src and "store._" not in src and "tomllib" not in src


def test_catalog_holds_no_series_list_and_follows_the_files():
    src = inspect.getsource(catalog)
    assert 'SeriesSpec("' not in src and "label=" not in src
    figures = {e.figure: e.path for e in experiments.manifest() if e.figure}
    assert list(catalog.paper().figures) == sorted(figures) == ["fig2", "fig3", "fig4"]
    for name, spec in catalog.paper().figures.items():
        labels = [s.series for s in experiments.expand(experiments.load_experiment(figures[name]), "paper")]
        assert [s.label for s in spec.series] == list(dict.fromkeys(labels))


def test_series_keys_from_a_file(tmp_path):
    f = _write(
        tmp_path / "s.toml",
        'experiment = "s"\nenv = "hallway_group"\nseeds = [1]\n'
        '[[series]]\nlabel = "MASIA"\nalgo = "masia"\n'
        '[[series]]\nlabel = "MASK (K={k})"\nalgo = "mask"\nk = [2, 3]\n'
        '[[series]]\nlabel = "MASK (K=3, p=0.5)"\nalgo = "mask"\nk = 3\nerasure_p = 0.5\n'
        '[[series]]\nlabel = "MASK (K=N)"\nalgo = "mask"\n',
    )
    name, series = catalog.series_of(str(f))
    assert name == "s"
    assert [(s.algo, s.label, s.k, s.erasure) for s in series] == [
        ("masia", "MASIA", None, None),
        ("mask", "MASK (K=2)", 2, None),
        ("mask", "MASK (K=3)", 3, 1.0),
        ("mask", "MASK (K=3, p=0.5)", 3, 0.5),
        ("mask", "MASK (K=N)", 5, None),
    ]


def test_figure4_random_k_differs_from_mask_only_in_who_is_granted_and_shared_runs_have_one_key():
    """Random-K at MASK's defaults (its declaration is MASK's with the random channel), so that Figure 4 compares
    schedulers only; and Figure 4's runs that Figure 2 and the component ladder also declare have the same run
    key there, so that the sweep copies them instead of training them again."""
    import dataclasses

    from mask import config

    def plan(name):
        return {(s.series, s.seed): s for s in experiments.expand(experiments.load_experiment(name), "short")}

    fig4, fig2, ladder = plan("fig4_k_ablation"), plan("fig2_hallway_group"), plan("ablation_mask_components")
    for k in range(6):
        for seed in (1, 2, 3):
            mask, rand = fig4[(f"MASK (K={k})", seed)], fig4[(f"Random-K (K={k})", seed)]
            a = dataclasses.asdict(config.resolve(mask.overrides))
            b = dataclasses.asdict(config.resolve(rand.overrides))
            assert {key for key in a if a[key] != b[key]} == {"algo", "channel"}, (k, seed)
            assert (b["channel"], b["k"]) == ("random", k)
    for seed in (1, 2, 3):
        key = fig4[("MASK (K=4)", seed)].run_key
        assert (
            key == fig2[("MASK (K=4)", seed)].run_key == ladder[("MASK + balance + flag (K=4)", seed)].run_key
        )
        assert (
            fig4[("MASIA", seed)].run_key == fig2[("MASIA", seed)].run_key == ladder[("MASIA", seed)].run_key
        )
