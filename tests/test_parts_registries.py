"""The slot registries beside the parts: every registered part builds from a config, an unknown name is an error
(never a silent fallback), and the config's choices, compatibility rules and help come from the registries."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from mask import config, envs, learner
from mask.config import ConfigError, resolve
from mask.parts import channel, encoder, heads, mixers, optim, risk

N, OBS, STATE, ACTIONS = 3, 4, 6, 5


def _cfg(**overrides):
    return dataclasses.replace(resolve({"env": "hallway_group"}), **overrides)


@pytest.mark.parametrize("name", list(mixers.MIXERS))
def test_every_registered_mixer_builds_and_declares_its_heads(name):
    cls = mixers.MIXERS[name]
    assert set(cls.accepts_heads) <= set(heads.HEADS) and cls.accepts_reason
    mixer = mixers.make_mixer(_cfg(mixer=name), N, STATE)
    assert isinstance(mixer, cls)
    out = mixer(torch.randn(2, 3, N, 4), torch.randn(2, 3, STATE), torch.rand(2, 3, 4))
    assert out.shape == (2, 3, 4)


@pytest.mark.parametrize("name", list(heads.HEADS))
def test_every_registered_head_builds(name):
    head = heads.make_head(_cfg(head=name), ACTIONS)
    assert isinstance(head, heads.HEADS[name]) and isinstance(heads.HEADS[name].distributional, bool)


@pytest.mark.parametrize("name", list(channel.CHANNELS))
def test_every_registered_channel_builds_with_the_k_it_schedules(name):
    cls = channel.CHANNELS[name]
    ch = channel.channel_from_config(_cfg(channel=name, k=2), N, OBS)
    assert isinstance(ch, cls) and ch.k == cls.access(2, N)


def test_unknown_part_names_are_errors_not_fallbacks():
    for make, cfg in (
        (lambda c: mixers.make_mixer(c, N, STATE), _cfg(mixer="nope")),
        (lambda c: heads.make_head(c, ACTIONS), _cfg(head="nope")),
        (lambda c: channel.channel_from_config(c, N, OBS), _cfg(channel="nope")),
    ):
        with pytest.raises(ValueError, match=r"unknown .*'nope'; registered: "):
            make(cfg)
    with pytest.raises(ValueError, match="unknown risk measure"):
        risk.make_risk("nope", 0.5)
    with pytest.raises(ValueError, match="unknown optimizer"):
        s = envs.spec("hallway_group")
        learner.Learner(
            _cfg(optimizer="nope"), s.n_agents, s.obs_dim, s.state_dim, s.n_actions, torch.Generator()
        )


def test_config_choices_are_the_registries():
    allowed = config.choices()
    assert allowed["mixer"] == tuple(mixers.MIXERS) and allowed["head"] == tuple(heads.HEADS)
    assert allowed["channel"] == tuple(channel.CHANNELS) and allowed["risk"] == tuple(risk.RISKS)
    assert allowed["repr_loss"] == tuple(encoder.REPR_LOSSES) and allowed["optimizer"] == tuple(
        optim.OPTIMIZERS
    )
    docs = config.field_docs()
    for key in ("mixer", "head", "channel", "risk", "repr_loss", "optimizer", "algo", "env"):
        assert " | ".join(allowed[key]) in docs[key], key
    for key, bad in (("mixer", "nope"), ("head", "nope"), ("channel", "nope"), ("risk", "nope")):
        with pytest.raises(ConfigError, match=f"config key '{key}' must be one of"):
            resolve({key: bad})


def test_a_new_mixer_is_one_class_and_one_registry_line(monkeypatch):
    """What docs/ARCHITECTURE.md shows: register a mixer and the config, its compatibility check and the factory
    know it, with nothing else edited."""

    class SumMixer(torch.nn.Module):
        accepts_heads = ("qr", "iqn")
        accepts_reason = "it sums quantiles"

        @classmethod
        def from_config(cls, cfg, n_agents, state_dim):
            return cls()

        def forward(self, q, state, taus=None):
            return q.sum(-2)

    monkeypatch.setitem(mixers.MIXERS, "sum", SumMixer)
    cfg = resolve({"algo": "mask", "mixer": "sum"})
    assert isinstance(mixers.make_mixer(cfg, N, STATE), SumMixer)
    with pytest.raises(
        ConfigError, match=r"mixer=sum takes head=qr \| iqn \(it sums quantiles\), got head=q"
    ):
        resolve({"algo": "qmix", "mixer": "sum"})
    assert "sum" in config.field_docs()["mixer"]


def test_compatibility_rules_come_from_the_parts():
    with pytest.raises(ConfigError, match="scalar Q head"):
        resolve({"algo": "qmix", "risk": "cvar", "risk_param": 0.5})
    with pytest.raises(ConfigError, match=r"mixer=qmix takes head=q "):
        resolve({"algo": "qmix", "head": "iqn"})
    with pytest.raises(ConfigError, match=r"mixer=mask takes head=qr \| iqn"):
        resolve({"algo": "mask", "head": "q", "risk": "neutral"})
    for name, cls in channel.CHANNELS.items():
        if cls.needs_encoder:
            with pytest.raises(ConfigError, match=rf"channel={name} .*needs encoder=true"):
                resolve({"algo": "masia", "channel": name, "encoder": False})
    with pytest.raises(ConfigError, match=r"CPW eta must be >= 0\.28"):
        resolve({"risk": "cpw", "risk_param": 0.1})
