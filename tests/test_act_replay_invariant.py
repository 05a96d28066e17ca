"""What the agents act on is what the learner replays.

For every registered algorithm on every built-in environment (plus MASK under erasure, with the Gumbel STE and with
its calibration options),
episodes are collected by the real trainer, with gradient updates between them, while every acting step's
controller output is recorded. Each stored episode is then replayed through the controller with the weights it
was collected with, as the learner replays it (``Learner._last_actions``, the stored channel noise). The
transmitted set must be identical at every step, and the recurrent outputs, latents and per-agent risk values
equal within 1e-5. This is the invariant two defects broke: the previous-action input at t = 0 (one-hot(0)
while acting, zeros in replay) and A-SIG schedules that depended on the batch shape (tied scores one ulp apart).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from mask import envs, registry
from mask.config import resolve
from mask.train import Trainer

CASES = [(algo, env, {}) for algo in registry.names() for env in envs.ENV_NAMES]
CASES += [
    ("mask", "hallway_group", {"erasure_p": 0.7}),
    ("mask", "macf", {"erasure_p": 0.7}),
    ("mask", "hallway_group", {"ste": "gumbel"}),
    ("random_k", "hallway_group", {"erasure_p": 0.7}),
    # the calibration options: the gate bit in the encoder slots and the balanced L_repr weight
    ("mask", "hallway_group", {"silence": "flag", "repr_balance": "grad_ratio", "grad_share_interval": 2}),
    ("mask", "macf", {"silence": "flag", "standardise_rewards": True, "rew_pred_target": "rl"}),
]


def _collect(cfg, episodes: int):
    """Run the trainer for `episodes` episodes (B = 1); record each acting step and each episode's weights."""
    tr = Trainer(cfg)
    mac = tr.learner.mac
    steps, snapshots, acting = [], [], [False]
    forward, risk_values, act = mac.forward, mac.risk_values, tr._act

    def rec_forward(*args, **kwargs):
        out = forward(*args, **kwargs)
        if acting[0]:
            steps.append(
                {
                    "transmit": out.channel.transmit[0, 0].clone(),
                    "h": out.h[0, 0].clone(),
                    "z": None if out.z is None else out.z[0, 0].clone(),
                }
            )
        return out

    def rec_risk_values(h, risk):
        values = risk_values(h, risk)
        if acting[0]:
            steps[-1]["values"] = values[0].clone()
        return values

    def rec_act(*args, **kwargs):
        if tr.ep_t[0] == 0:
            snapshots.append(copy.deepcopy(mac.state_dict()))
        acting[0] = True
        try:
            return act(*args, **kwargs)
        finally:
            acting[0] = False

    mac.forward, mac.risk_values, tr._act = rec_forward, rec_risk_values, rec_act
    try:
        while tr.counters.episodes < episodes:
            tr.collect_step()
            tr.maybe_update()
    finally:  # unpatch, so that copies of the controller are plain controllers
        del mac.forward, mac.risk_values, tr._act
    return tr, steps, snapshots


@pytest.mark.parametrize(
    ("algo", "env", "extra"),
    CASES,
    ids=[f"{a}-{e}-{'-'.join(map(str, x.values())) or 'default'}" for a, e, x in CASES],
)
def test_acting_equals_replay(algo, env, extra):
    k = {"hallway_group": 4, "hallway": 1, "macf": 1}[env]
    episodes = 3 if env == "macf" else 6
    cfg = resolve(
        {
            "algo": algo,
            "env": env,
            "k": k,
            "seed": 3,
            "batch_size": 2,
            "buffer_size": 50,
            "n_quantiles": 8,
            "n_target_quantiles": 8,
            "n_approx_quantiles": 8,
            "epsilon_anneal_steps": 200,
            "target_update_interval": 2,
            **extra,
        }
    )
    tr, steps, snapshots = _collect(cfg, episodes)
    assert tr.counters.updates >= 1, "the weights should change between episodes"
    buf, learner = tr.buffer, tr.learner
    replay_mac = copy.deepcopy(learner.mac)
    shared_obs = 0
    offset = 0
    for i in range(episodes):
        length = int(buf.lengths[i])
        replay_mac.load_state_dict(snapshots[i])
        data = {name: torch.from_numpy(arr[i : i + 1, : length + 1]) for name, arr in buf.data.items()}
        with torch.no_grad():
            out = replay_mac(data["obs"], data["noise"], learner._last_actions(data["actions"]))
            values = replay_mac.risk_values(out.h, learner.risk)
        for t in range(length):
            acted = steps[offset + t]
            where = f"episode {i}, step {t}"
            assert torch.equal(out.channel.transmit[0, t], acted["transmit"]), (
                f"transmitted set differs at {where}"
            )
            torch.testing.assert_close(
                out.h[0, t], acted["h"], rtol=0, atol=1e-5, msg=f"recurrent h at {where}"
            )
            torch.testing.assert_close(
                values[0, t], acted["values"], rtol=0, atol=1e-5, msg=f"values at {where}"
            )
            if acted["z"] is not None:
                torch.testing.assert_close(
                    out.z[0, t], acted["z"], rtol=0, atol=1e-5, msg=f"latent z at {where}"
                )
            obs = data["obs"][0, t].numpy()
            shared_obs += len(obs) - len(np.unique(obs, axis=0))
        offset += length
    assert offset == len(steps)
    if env == "hallway_group":
        assert shared_obs > 0, "the episodes should include agents with identical observations (ties)"
