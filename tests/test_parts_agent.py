"""AgentNet: both input forms, shapes, sequence-vs-step equivalence (spec §1.1, §3.3)."""

import pytest
import torch

from mask.parts.agent import AgentNet

torch.set_num_threads(1)
B, T, N, DO, A, DZ = 2, 6, 3, 5, 4, 24


@pytest.mark.parametrize("with_z", [True, False])
def test_sequence_equals_stepwise(with_z: bool) -> None:
    torch.manual_seed(0)
    agent = AgentNet(DO, N, A, repr_dim=DZ if with_z else None, obs_last_action=not with_z)
    obs = torch.randn(B, T, N, DO)
    z = torch.randn(B, T, DZ) if with_z else None
    last = None if with_z else torch.nn.functional.one_hot(torch.randint(0, A, (B, T, N)), A).float()
    h, hidden = agent(obs, z, last)
    assert h.shape == (B, T, N, 64) and hidden.shape == (B * N, 64)
    carried, steps = None, []
    for t in range(T):
        ht, carried = agent(
            obs[:, t : t + 1],
            None if z is None else z[:, t : t + 1],
            None if last is None else last[:, t : t + 1],
            carried,
        )
        steps.append(ht)
    assert torch.allclose(torch.cat(steps, 1), h, atol=1e-5) and torch.allclose(carried, hidden, atol=1e-5)


def test_masia_input_by_hand() -> None:
    torch.manual_seed(1)
    agent = AgentNet(DO, N, A, repr_dim=DZ)
    obs, z = torch.randn(1, 1, N, DO), torch.randn(1, 1, DZ)
    i = 2
    x_i = torch.cat([obs[0, 0, i], torch.eye(N)[i]])
    gate = torch.sigmoid(agent.z_gate(x_i))
    inp = torch.relu(agent.fc1(torch.cat([agent.obs_embed(obs[0, 0, i]), gate * z[0, 0], torch.eye(N)[i]])))
    want = agent.rnn(inp[None, None])[0][0, 0]
    assert torch.allclose(agent(obs, z)[0][0, 0, i], want, atol=1e-6)


def test_qmix_input_width_and_errors() -> None:
    assert AgentNet(DO, N, A, obs_last_action=True).fc1.in_features == DO + A + N
    assert AgentNet(DO, N, A, obs_agent_id=False).fc1.in_features == DO
    with pytest.raises(ValueError, match="z"):
        AgentNet(DO, N, A, repr_dim=DZ)(torch.randn(B, T, N, DO))
    with pytest.raises(ValueError, match="last_action"):
        AgentNet(DO, N, A, obs_last_action=True)(torch.randn(B, T, N, DO))
