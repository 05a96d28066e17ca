"""Encoder and representation losses: MASIA shapes, gating, key mask, sequence-vs-step equivalence (spec §3)."""

import math

import pytest
import torch

from mask.parts.encoder import AttentionEncoder, ReprModel

torch.set_num_threads(1)
B, T, N, DO, DS, A = 3, 5, 4, 6, 9, 3


def test_shapes_and_sequence_equals_stepwise() -> None:
    torch.manual_seed(0)
    enc = AttentionEncoder(N, DO)
    obs, gate = torch.randn(B, T, N, DO), (torch.rand(B, T, N) < 0.5).float()
    z, hidden = enc(obs, gate)
    assert z.shape == (B, T, N * 8) and hidden.shape == (B * N, 32)
    h, steps = None, []
    for t in range(T):
        zt, h = enc(obs[:, t : t + 1], gate[:, t : t + 1], h)
        steps.append(zt)
    assert torch.allclose(torch.cat(steps, 1), z, atol=1e-5) and torch.allclose(h, hidden, atol=1e-5)


def test_attention_step_by_hand() -> None:
    torch.manual_seed(1)
    enc = AttentionEncoder(N, DO)
    obs, gate = torch.randn(1, 1, N, DO), torch.tensor([[[1.0, 0.0, 1.0, 0.0]]])
    x = torch.cat([gate[0, 0, :, None] * obs[0, 0], torch.eye(N)], -1)
    attn = torch.softmax(enc.query(x) @ enc.key(x).T / math.sqrt(16), -1)
    u = attn @ enc.value(x)  # [N, 32]
    e = enc.rnn(u[:, None])[0][:, 0]
    z, _ = enc(obs, gate)
    assert torch.allclose(z[0, 0], enc.head(e).flatten(), atol=1e-6)


def test_silent_agents_only_contribute_their_id() -> None:
    enc = AttentionEncoder(N, DO)
    gate = torch.tensor([1.0, 0.0, 1.0, 0.0]).expand(B, T, N)
    a, b = torch.randn(B, T, N, DO), torch.randn(B, T, N, DO)
    b[:, :, [0, 2]] = a[:, :, [0, 2]]
    assert torch.allclose(enc(a, gate)[0], enc(b, gate)[0])  # silent agents' observations never matter
    masked = AttentionEncoder(N, DO, mask_ids=True)
    x = torch.randn(B, T, N, DO)
    assert torch.allclose(
        masked(x, torch.zeros(B, T, N))[0], masked(torch.zeros_like(x), torch.zeros(B, T, N))[0]
    )


def test_key_mask_excludes_silent_agents_and_all_silent_is_finite() -> None:
    torch.manual_seed(2)
    enc = AttentionEncoder(N, DO, key_mask=True)
    obs = torch.randn(1, 1, N, DO, requires_grad=True)
    gate = torch.tensor([[[1.0, 0.0, 1.0, 0.0]]])
    x = torch.cat([gate[0, 0, :, None] * obs[0, 0], torch.eye(N)], -1)
    logits = enc.query(x) @ enc.key(x).T / math.sqrt(16)
    attn = torch.softmax(logits[:, [0, 2]], -1)
    u = attn @ enc.value(x)[[0, 2]]
    assert torch.allclose(
        enc(obs, gate)[0][0, 0], enc.head(enc.rnn(u[:, None])[0][:, 0]).flatten(), atol=1e-6
    )
    silent = torch.zeros(2, 3, N)
    z, _ = enc(torch.randn(2, 3, N, DO), silent)
    z.sum().backward()
    assert torch.isfinite(z).all() and all(
        torch.isfinite(p.grad).all() for p in enc.parameters() if p.grad is not None
    )


def test_repr_loss_by_hand_terms() -> None:
    torch.manual_seed(3)
    model = ReprModel(N, A, DS, lambda_pred=0.5, lambda_rew=2.0)
    z, y = torch.randn(B, T + 1, N * 8), torch.randn(B, T + 1, 32)
    state, reward = torch.randn(B, T + 1, DS), torch.randn(B, T + 1)
    actions = torch.nn.functional.one_hot(torch.randint(0, A, (B, T + 1, N)), A).float()
    mask = torch.ones(B, T + 1)
    mask[0, 3:] = 0
    out = model.loss(z, y, state, actions, reward, mask, pred_len=2)

    def mm(x, m):
        return (x * m).sum() / m.sum()

    ae = mm((model.decoder(z) - state).pow(2).mean(-1), mask)
    pred, rew, zhat = 0.0, 0.0, z
    for k in range(3):
        pred = pred + mm((model.predictor(model.projection(zhat)) - y[:, k:]).pow(2).sum(-1), mask[:, k:])
        rew = rew + mm((model.reward_head(zhat)[..., 0] - reward[:, k:]).pow(2), mask[:, k:])
        if k < 2:  # explicit per-step transition, residual
            zhat = torch.stack(
                [model.transition(zhat[:, t], actions[:, t + k]) for t in range(zhat.shape[1] - 1)], 1
            )
    for key, want in (("ae", ae), ("pred", pred), ("rew", rew), ("total", ae + 0.5 * pred + 2.0 * rew)):
        assert out[key].item() == pytest.approx(want.item(), rel=1e-5), key
    out["total"].backward()
    assert all(p.grad is not None for p in model.parameters())
