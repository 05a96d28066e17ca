"""The results version (per component, in the run key) and the numerics (a tag, not in the key): ``mask.versions``.

A numerics-only change keeps every run key; a results bump of one component changes the keys of exactly the
configs that use it (a shared part: every algorithm composed of it); today every config is at results version 2
with the run key it had before versions were per component; runs carry the tags; the behaviour pin trains every
component."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import pytest

from mask import config, currency, envs, profiles, registry, schema, tracking, versions
from mask.config import resolve, run_key

sys.path.insert(0, str(Path(__file__).resolve().parent / "fixtures"))
import record_behaviour

# Every registered algorithm at its defaults on every built-in environment, and two runs of the experiments.
CONFIGS = {(algo, env): {"algo": algo, "env": env} for algo in registry.names() for env in envs.ENV_NAMES} | {
    ("mask", "erasure"): {"algo": "mask", "erasure_p": 0.7, "seed": 3, "profile": "quick"},
    ("qmix", "lengths"): {"algo": "qmix", "env.lengths": [3, 3, 3, 3, 3], "seed": 2},
}


def _keys() -> dict:
    return {name: run_key(resolve(o)) for name, o in CONFIGS.items()}


def _legacy_key(cfg) -> str:
    """The run key as the code computed it before per-component versions (8e06afe): one version, 2, for all."""
    payload = {
        k: v
        for k, v in cfg.to_dict().items()
        if k not in config.NON_RESULT_KEYS
        and k != "profile"
        and not (k in config.ADDED_KEYS and v == config.ADDED_KEYS[k])
    }
    payload["budget"] = profiles.run_key_name(cfg.profile)  # the profile as the run key names it
    payload["results_version"] = 2
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def test_every_config_is_at_results_version_2_with_its_old_run_key():
    for name, overrides in CONFIGS.items():
        cfg = resolve(overrides)
        assert versions.results_version(cfg) == 2, name
        assert run_key(cfg) == _legacy_key(cfg), name


def test_a_numerics_change_keeps_every_run_key_and_changes_the_tag(monkeypatch):
    before = _keys()
    cfg = resolve({"algo": "mask"})
    assert versions.run_tags(cfg)[schema.TAG_NUMERICS] == str(versions.NUMERICS)
    monkeypatch.setattr(versions, "NUMERICS", versions.NUMERICS + 1)
    assert _keys() == before
    assert versions.run_tags(cfg)[schema.TAG_NUMERICS] == str(versions.NUMERICS)


def _used_components() -> set[str]:
    return {c for o in CONFIGS.values() for c in versions.components(resolve(o))}


def test_a_results_bump_changes_the_keys_of_exactly_the_configs_that_use_its_component(monkeypatch):
    before = _keys()
    for component in sorted(_used_components()):
        bump = versions.Bump(versions.BASE + 1, (component,), "a change of meaning")
        monkeypatch.setattr(versions, "RESULTS_HISTORY", (bump,))
        after = _keys()
        for name, overrides in CONFIGS.items():
            uses = component in versions.components(resolve(overrides))
            assert (after[name] != before[name]) == uses, (component, name)


def test_a_shared_part_moves_every_algorithm_composed_of_it_and_one_algorithms_bump_only_it(monkeypatch):
    before = {a: run_key(resolve({"algo": a})) for a in registry.names()}

    def changed(component: str) -> set[str]:
        monkeypatch.setattr(versions, "RESULTS_HISTORY", (versions.Bump(3, (component,), "test"),))
        return {a for a in registry.names() if run_key(resolve({"algo": a})) != before[a]}

    assert changed("head.iqn") == {"mask", "mask_paper", "random_k"}
    assert changed("mixer.qmix") == {"qmix", "masia", "masia_asig"}
    assert changed("encoder") == {"mask", "mask_paper", "masia", "masia_asig", "random_k"}
    assert changed("algo.qmix") == {"qmix"}
    assert changed(versions.HARNESS) == set(registry.names())


def test_a_config_takes_the_latest_bump_that_names_a_component_it_uses(monkeypatch):
    history = (
        versions.Bump(3, ("head.iqn",), "an IQN fix"),
        versions.Bump(4, ("env.macf",), "a MACF fix"),
    )
    monkeypatch.setattr(versions, "RESULTS_HISTORY", history)
    assert versions.results_version(resolve({"algo": "mask"})) == 3
    assert versions.results_version(resolve({"algo": "mask", "env": "macf"})) == 4
    assert versions.results_version(resolve({"algo": "qmix", "env": "macf"})) == 4
    assert versions.results_version(resolve({"algo": "qmix"})) == 2
    # an override of a slot is a composition of its own: RiskQ given the IQN head takes the IQN fix
    assert versions.results_version(resolve({"algo": "riskq", "head": "iqn", "mixer": "mask"})) == 3


def _known_components() -> set[str]:
    allowed = config.choices()
    known = {versions.HARNESS, versions.ENCODER}
    known |= {f"env.{e}" for e in envs.names()} | {f"algo.{a}" for a in registry.names()}
    known |= {f"{slot}.{v}" for slot in (*versions.SLOTS, "repr_loss") for v in allowed[slot]}
    return known


def test_the_history_names_known_components_in_increasing_versions():
    versions_seen = [b.version for b in versions.RESULTS_HISTORY]
    assert versions_seen == sorted(set(versions_seen)) and all(v > versions.BASE for v in versions_seen)
    for bump in versions.RESULTS_HISTORY:
        assert bump.components and set(bump.components) <= _known_components(), bump
        assert bump.what, bump
    assert _used_components() <= _known_components()


def test_the_behaviour_pin_trains_every_component_of_the_registered_algorithms():
    """A change to any part shows in a pinned run's numbers, and the recorder refuses it without a bump."""
    paper = ("hallway_group", "macf")
    needed = {
        c
        for algo in registry.names()
        for env in paper
        for c in versions.components(resolve({"algo": algo, "env": env}))
        if not c.startswith("algo.")  # an algorithm's own component has no code: its parts are pinned
    }
    pinned = {c for o in record_behaviour.CONFIGS.values() for c in versions.components(resolve(o))}
    assert needed <= pinned, sorted(needed - pinned)


def test_a_recorded_run_is_judged_by_its_components_tag_else_its_logged_config(monkeypatch):
    monkeypatch.setattr(versions, "RESULTS_HISTORY", (versions.Bump(3, ("head.iqn",), "an IQN fix"),))
    mask = resolve({"algo": "mask"})
    tagged = {schema.TAG_ALGO: "mask", schema.TAG_ENV: "hallway_group", **versions.run_tags(mask)}
    assert tagged[schema.TAG_RESULTS_VERSION] == "3" and currency.is_current(tagged)
    old = {schema.TAG_ALGO: "mask", schema.TAG_ENV: "hallway_group", schema.TAG_RESULTS_VERSION: "2"}
    assert not currency.is_current(old)  # made before the tag: MASK's defaults use the IQN head
    # its logged config says it ran the QR head (an ablation): the IQN fix is not its
    params = {
        k: str(v) for k, v in resolve({"algo": "mask", "head": "qr", "mixer": "riskq"}).to_dict().items()
    }
    assert currency.is_current(old, params)
    qmix = {schema.TAG_ALGO: "qmix", schema.TAG_RESULTS_VERSION: "2"}  # an evaluation run: no config params
    assert currency.is_current(qmix)


def test_a_resumed_run_names_every_numerics_it_was_made_with():
    now = str(versions.NUMERICS)
    assert versions.resumed_numerics(now) == now
    assert versions.resumed_numerics("0") == f"0+{now}"
    assert versions.resumed_numerics(f"0+{now}") == f"0+{now}"
    assert versions.resumed_numerics(None) == f"none+{now}"


class _Stop(Exception):
    pass


def test_training_and_evaluation_runs_carry_the_version_tags(home, tiny, monkeypatch):
    from mask import train as train_module
    from mask.evaluate import evaluate
    from mask.tracked_run import train

    cfg = resolve({"algo": "qmix", "env": "hallway_group", "seed": 3, **tiny, "t_max": 600})
    original = train_module.Trainer.collect_step

    def dying(self):
        if self.counters.t_env == 450:  # after the checkpoint at 400
            raise _Stop()
        original(self)

    monkeypatch.setattr(train_module.Trainer, "collect_step", dying)
    with pytest.raises(_Stop):
        train(cfg, experiment="tags")
    monkeypatch.setattr(train_module.Trainer, "collect_step", original)
    tags = tracking.get_run(
        tracking.find_run(tracking.get_or_create_experiment("tags"), run_key(cfg)).info.run_id
    )
    assert tags.data.tags[schema.TAG_NUMERICS] == str(versions.NUMERICS)
    monkeypatch.setattr(versions, "NUMERICS", versions.NUMERICS + 1)  # resumed by code of other numerics
    result = train(cfg, experiment="tags")
    assert result.status == "FINISHED"
    got = tracking.get_run(result.run_id).data.tags
    assert got[schema.TAG_NUMERICS] == f"{versions.NUMERICS - 1}+{versions.NUMERICS}"
    assert got[schema.TAG_RESULTS_VERSION] == "2"
    assert got[schema.TAG_COMPONENTS].split() == list(versions.components(cfg))
    ev = evaluate(result.run_id, episodes=2, seed=1)
    ev_tags = tracking.get_run(ev["run_id"]).data.tags
    assert ev_tags[schema.TAG_NUMERICS] == str(versions.NUMERICS)
    assert ev_tags[schema.TAG_RESULTS_VERSION] == "2" and schema.TAG_COMPONENTS in ev_tags
