"""MASK's calibration mechanisms: the measured gradient of each loss on the shared modules, the balanced weight of
L_repr (``repr_balance="grad_ratio"``), the silence flag of the encoder slots (``silence="flag"``), the reward
prediction target (``rew_pred_target``) and the run-key rule for keys added after results version 2."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math

import numpy as np
import pytest
import torch

from mask import config, envs, profiles
from mask.checkpoint import load_checkpoint
from mask.config import ConfigError, resolve, run_key
from mask.parts.encoder import AttentionEncoder
from mask.train import Trainer

# a store to log into, copied (tests/conftest.py: seeded_store); how a store is made is tested in test_tracking.py
pytestmark = pytest.mark.usefixtures("seeded_store")


def _trainer(algo: str, env: str = "hallway_group", **overrides) -> Trainer:
    k = {"hallway_group": 3, "macf": 1}[env]
    cfg = resolve(
        {"algo": algo, "env": env, "k": k, "seed": 5, "batch_size": 6, "buffer_size": 50, **overrides}
    )
    tr = Trainer(cfg)
    while tr.counters.episodes < 8:
        tr.collect_step()
    return tr


def _params(learner) -> list[torch.Tensor]:
    return [p.detach().clone() for p in learner.params]


@pytest.mark.parametrize("algo", ["masia", "mask"])
def test_measuring_the_gradients_does_not_change_the_update(algo):
    # at a fixed weight (in grad_ratio mode a measurement is what moves the weight, tested below)
    tr = _trainer(algo, repr_balance="fixed")
    batch = tr.buffer.sample(6)
    a, b = tr.learner, copy.deepcopy(tr.learner)
    a.generator, b.generator = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    got_a = a.update(batch, measure=True)
    got_b = b.update(batch, measure=False)
    assert "grad_rl_encoder" in got_a and "grad_rl_encoder" not in got_b
    assert got_a["loss"] == got_b["loss"]
    for pa, pb in zip(_params(a), _params(b), strict=True):
        assert torch.equal(pa, pb)


def test_measured_norms_and_cosine_are_those_of_each_loss_alone():
    tr = _trainer("mask")
    learner = tr.learner
    groups = learner.shared_params()
    assert set(groups) == {"encoder", "scorer"}
    enc, scorer = groups["encoder"], groups["scorer"]
    loss_a = sum((p**2).sum() for p in enc) + sum(p.sum() for p in scorer)
    loss_b = sum(p.sum() for p in enc)
    got = learner.measure_grads(loss_a, loss_b)
    g_a = torch.cat([(2 * p.detach()).flatten() for p in enc]).double()
    g_b = torch.cat([torch.ones_like(p).flatten() for p in enc]).double()
    assert float(got["rl_encoder"]) == pytest.approx(float(g_a.norm()), rel=1e-6)
    assert float(got["repr_encoder"]) == pytest.approx(float(g_b.norm()), rel=1e-6)
    assert float(got["cos_encoder"]) == pytest.approx(float(g_a @ g_b / (g_a.norm() * g_b.norm())), rel=1e-6)
    n_scorer = math.sqrt(sum(p.numel() for p in scorer))
    assert float(got["rl_scorer"]) == pytest.approx(n_scorer, rel=1e-6)
    assert float(got["repr_scorer"]) == 0.0 and "cos_scorer" not in got  # no cosine of a zero gradient
    assert float(got["rl_all"]) == pytest.approx(math.hypot(float(g_a.norm()), n_scorer), rel=1e-6)


def test_the_update_reports_each_share_on_the_shared_modules():
    tr = _trainer("mask", repr_balance="fixed")
    out = tr.learner.update(tr.buffer.sample(6), measure=True)
    for module in ("encoder", "scorer"):
        share = out[f"grad_rl_share_{module}"]
        n_rl, n_repr, w = out[f"grad_rl_{module}"], out[f"grad_repr_{module}"], out["repr_weight"]
        assert 0.0 <= share <= 1.0
        assert share == pytest.approx(n_rl / (n_rl + w * n_repr), rel=1e-6)
        assert -1.0 <= out[f"grad_cos_{module}"] <= 1.0
    assert out["repr_weight"] == tr.cfg.lambda_repr  # fixed balance: the weight is lambda_repr
    assert out["score_abs"] >= 0 and out["score_spread"] >= 0  # the A-SIG scores' scale
    assert "score_abs" not in _trainer("masia").learner.update(tr.buffer.sample(6))  # no scorer


def test_balanced_weight_follows_the_measured_norms_and_is_capped():
    tr = _trainer("mask", repr_balance="grad_ratio", repr_grad_ratio=0.5)
    learner = tr.learner
    out = learner.update(tr.buffer.sample(6), measure=True)
    rl_all = math.hypot(out["grad_rl_encoder"], out["grad_rl_scorer"])
    repr_all = math.hypot(out["grad_repr_encoder"], out["grad_repr_scorer"])
    assert out["repr_weight"] == pytest.approx(min(1.0, 0.5 * rl_all / repr_all), rel=1e-5)
    assert out["repr_weight"] < 1.0  # on Hallway Group the raw L_repr gradient dwarfs the RL one
    ema = learner.grad_ema.clone()
    out2 = learner.update(tr.buffer.sample(6), measure=False)  # no measurement: the weight stays
    assert out2["repr_weight"] == pytest.approx(out["repr_weight"]) and torch.equal(learner.grad_ema, ema)
    out3 = learner.update(tr.buffer.sample(6), measure=True)
    new = torch.tensor(
        [
            math.hypot(out3["grad_rl_encoder"], out3["grad_rl_scorer"]),
            math.hypot(out3["grad_repr_encoder"], out3["grad_repr_scorer"]),
        ],
        dtype=torch.float64,
    )
    want = 0.9 * ema[:2] + 0.1 * new
    assert torch.allclose(learner.grad_ema[:2], want, rtol=1e-6)
    assert out3["repr_weight"] == pytest.approx(min(1.0, 0.5 * float(want[0] / want[1])), rel=1e-5)
    capped = _trainer("mask", repr_balance="grad_ratio", repr_grad_ratio=1e6, lambda_repr=0.3)
    assert capped.learner.update(capped.buffer.sample(6), measure=True)["repr_weight"] == 0.3


def test_balanced_weight_state_is_checkpointed(home, tiny):
    cfg = resolve({**tiny, "algo": "mask", "k": 3, "repr_balance": "grad_ratio", "grad_share_interval": 2})
    tr = Trainer(cfg)
    while tr.counters.t_env < 300:
        tr.collect_step()
        tr.maybe_update()
    assert float(tr.learner.grad_ema[2]) > 0  # measurements were made
    path = home / "ck.pt"
    torch.save(tr.state_dict(), path)
    again = Trainer(cfg)
    again.load_state_dict(load_checkpoint(path))
    assert torch.equal(again.learner.grad_ema, tr.learner.grad_ema)


def _silent_and_at_goal(env: str) -> tuple[np.ndarray, int]:
    """A real observation in which agent i's observation is all zeros: on Hallway Group an agent at the goal
    of a closed group, on MACF both cars at t = 0."""
    e = envs.make_batched(env, num_envs=1)
    obs, _ = e.reset(seed=3)
    for _ in range(20):
        zero = [i for i in range(obs.shape[1]) if not obs[0, i].any()]
        if zero:
            return obs[0], zero[0]
        obs = e.step(np.ones((1, obs.shape[1]), dtype=np.int64)).obs
    raise AssertionError(f"no all-zero observation on {env}")


@pytest.mark.parametrize("env", ["hallway_group", "macf"])
def test_a_silent_agent_and_one_with_a_zero_observation_differ_only_with_the_flag(env):
    obs, i = _silent_and_at_goal(env)
    n, d = obs.shape
    o = torch.as_tensor(obs, dtype=torch.float32)
    granted = torch.ones(n)
    silent = granted.clone()
    silent[i] = 0.0
    for flag in (False, True):
        enc = AttentionEncoder(n, d, silence_flag=flag)
        x_granted, x_silent = enc.inputs(o, granted)[i], enc.inputs(o, silent)[i]
        # zero-fill (the paper's O_filt): the granted zero observation reads exactly as silence
        assert torch.equal(x_granted, x_silent) is (not flag)
    enc = AttentionEncoder(n, d, silence_flag=True)
    assert enc.inputs(o, silent)[i, d] == 0.0 and enc.inputs(o, granted)[i, d] == 1.0


def test_the_flag_passes_the_gate_a_gradient_for_a_zero_observation():
    obs, i = _silent_and_at_goal("hallway_group")
    o = torch.as_tensor(obs, dtype=torch.float32)
    torch.manual_seed(0)
    for flag, has_grad in ((False, False), (True, True)):
        enc = AttentionEncoder(o.shape[0], o.shape[1], silence_flag=flag)
        gate = torch.ones(o.shape[0], requires_grad=True)
        z, _ = enc(o[None, None], gate[None, None])
        z.square().sum().backward()
        assert (gate.grad[i].abs() > 0).item() is has_grad


def test_mask_config_choices_and_the_literal_zero_fill():
    # the component ladder's decision: MASK flags silence and balances its losses; the paper's forms stay the
    # literal variant
    # (the loss balance on Hallway Group only: the MACF ladder keeps MACF at the fixed weight)
    for env, balance in (("hallway_group", "grad_ratio"), ("macf", "fixed")):
        for algo in ("mask", "random_k"):
            cfg = resolve({"algo": algo, "env": env})
            assert (cfg.silence, cfg.repr_balance) == ("flag", balance), (algo, env)
        lit = resolve({"algo": "mask_paper", "env": env})
        assert (lit.silence, lit.repr_balance) == ("zero", "fixed"), env
    # the value scale is MACF's only
    assert resolve({"algo": "mask", "env": "macf"}).standardise_rewards is True
    assert resolve({"algo": "mask", "env": "macf"}).rew_pred_target == "rl"
    assert resolve({"algo": "mask"}).standardise_rewards is False
    assert resolve({"algo": "mask"}).rew_pred_target == "raw"
    with pytest.raises(ConfigError, match="silence"):
        resolve({"algo": "mask", "silence": "mute"})
    with pytest.raises(ConfigError, match="repr_grad_ratio"):
        resolve({"algo": "mask", "repr_grad_ratio": 0})
    with pytest.raises(ConfigError, match="tau_sample='step'"):
        resolve({"algo": "mask", "tau_sample": "step"})  # MASK's TD(lambda = 0.6)
    assert resolve({"algo": "mask", "tau_sample": "step", "td_lambda": 0}).tau_sample == "step"


def test_added_keys_at_their_neutral_value_keep_the_run_key():
    # MASK as it was (results version 2) names the settings its defaults have since moved
    v2_mask = {"algo": "mask", "silence": "zero", "repr_balance": "fixed"}
    for overrides in ({"algo": "qmix"}, {"algo": "masia"}, {"algo": "riskq"}, v2_mask):
        cfg = resolve(overrides)
        for key, neutral in config.ADDED_KEYS.items():
            assert getattr(cfg, key) == neutral  # these run at the neutral value
        legacy = {k: v for k, v in cfg.to_dict().items() if k not in config.ADDED_KEYS and k != "profile"}
        legacy["budget"] = profiles.run_key_name(
            cfg.profile
        )  # the run key names the profile as results version 2 did
        assert run_key(cfg) == _key_of(legacy), overrides  # the payload of a config without the new keys
    base = resolve(v2_mask)
    for key, value in (("silence", "flag"), ("repr_balance", "grad_ratio"), ("rew_pred_target", "rl")):
        assert run_key(resolve({**v2_mask, key: value})) != run_key(base), key
    # the new defaults are a new experiment for MASK: its key is not the one of results version 2
    assert run_key(resolve({"algo": "mask"})) != run_key(base)


def _key_of(values: dict) -> str:
    payload = {k: v for k, v in values.items() if k not in config.NON_RESULT_KEYS}
    payload["results_version"] = 2  # results version 2 (mask.versions.BASE) of every config
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def test_reward_prediction_target_follows_the_rl_rewards_when_asked():
    base = _trainer("mask", "macf", standardise_rewards=True, rew_pred_target="raw")
    batch = base.buffer.sample(6)
    raw, rl = copy.deepcopy(base.learner), copy.deepcopy(base.learner)
    rl.cfg = dataclasses.replace(rl.cfg, rew_pred_target="rl")
    for learner in (raw, rl):
        learner.generator = torch.Generator().manual_seed(1)
    got_raw, got_rl = raw.update(batch, measure=False), rl.update(batch, measure=False)
    assert got_raw["loss_rl"] == got_rl["loss_rl"]
    # MACF's raw rewards are in the hundreds: the standardised target's prediction error is far smaller
    assert got_rl["loss_rew"] < 0.1 * got_raw["loss_rew"]


def test_the_spread_scaled_surrogate_does_not_saturate_when_the_scores_grow():
    from mask.parts.channel import ASIGChannel

    torch.manual_seed(0)
    grads = {}
    for scale in ("absolute", "spread"):
        ch = ASIGChannel(5, 2, k=3, scale=scale)
        for factor in (1.0, 1000.0):  # the same ranking, scores 1000 times further apart
            c = (torch.tensor([0.3, -0.2, 0.9, 0.1, -0.5]) * factor).requires_grad_(True)
            ch._surrogate(c).sum().backward()
            grads[scale, factor] = c.grad * factor  # the gradient with respect to the unscaled scores
    # absolute temperature: 1000x apart, the surrogate is flat (the scorer learns nothing)
    assert grads["absolute", 1000.0].abs().max() < 1e-6 * grads["absolute", 1.0].abs().max()
    # spread-relative: the same gradient in the scores' own units
    assert torch.allclose(grads["spread", 1000.0], grads["spread", 1.0], rtol=1e-4)
    with pytest.raises(ConfigError, match="ste_scale"):
        resolve({"algo": "mask", "ste_scale": "log"})
