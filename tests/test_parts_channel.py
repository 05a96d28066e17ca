"""Channel: top-K with ties, erasure semantics, K bounds, hard forward mask and straight-through gradients."""

import pytest
import torch

from mask.parts import lookup
from mask.parts.channel import (
    CHANNELS,
    ASIGChannel,
    BroadcastChannel,
    RandomKChannel,
    SilentChannel,
    communication_rate,
    scheduled_rate,
    top_k_mask,
)
from mask.parts.encoder import AttentionEncoder

torch.set_num_threads(1)


def channel_with(scores: list[float], k: int, **kw) -> tuple[ASIGChannel, torch.Tensor]:
    """An A-SIG channel whose scorer is the identity on 1-d observations: relu(x) - relu(-x) = x."""
    ch = ASIGChannel(len(scores), 1, k, scorer_hidden=2, **kw)
    with torch.no_grad():
        ch.scorer[0].weight.copy_(torch.tensor([[1.0], [-1.0]])), ch.scorer[0].bias.zero_()
        ch.scorer[2].weight.copy_(torch.tensor([[1.0, -1.0]])), ch.scorer[2].bias.zero_()
    return ch, torch.tensor(scores)[:, None]


def test_top_k_ties_go_to_lower_index() -> None:
    values = torch.tensor([[1.0, 3.0, 3.0, 3.0, 0.0], [2.0, 2.0, 2.0, 2.0, 2.0]])
    assert top_k_mask(values, 2).tolist() == [
        [False, True, True, False, False],
        [True, True, False, False, False],
    ]
    assert top_k_mask(values, 0).sum() == 0 and top_k_mask(values, 5).all()


def test_asig_selects_top_k_scores() -> None:
    ch, obs = channel_with([0.5, -1.0, 2.0, 0.5], k=2)
    out = ch(obs)
    assert torch.allclose(out.scores, torch.tensor([0.5, -1.0, 2.0, 0.5]))
    assert out.scheduled.tolist() == [True, False, True, False]  # tie at 0.5 -> agent 0
    assert out.transmit.tolist() == out.scheduled.tolist() and out.delivered.all()


def test_erased_zero_score_outranks_negative_and_erased_selected_agent_is_silent() -> None:
    ch, obs = channel_with([-3.0, -1.0, -2.0], k=1, erasure_p=0.5)
    noise = torch.tensor([[0.9, 0.0], [0.1, 0.0], [0.1, 0.0]])  # agent 0 erased (0.9 >= p)
    out = ch(obs, noise)
    assert out.delivered.tolist() == [False, True, True]
    assert out.scheduled.tolist() == [True, False, False]  # received score 0 beats -1 and -2
    assert out.transmit.tolist() == [False, False, False] and out.gate.tolist() == [0.0, 0.0, 0.0]


def test_broadcast_and_random_k_respect_erasure() -> None:
    noise = torch.tensor([[0.95, 0.2], [0.1, 0.9], [0.2, 0.8], [0.99, 0.7]])
    out = BroadcastChannel(4, 4, erasure_p=0.9)(torch.zeros(4, 3), noise)
    assert out.scheduled.all() and out.transmit.tolist() == [False, True, True, False] and out.scores is None
    out = RandomKChannel(4, 2, erasure_p=0.9)(torch.zeros(4, 3), noise)
    assert out.scheduled.tolist() == [False, True, True, False]  # the two largest keys
    out = RandomKChannel(4, 3, erasure_p=0.9)(torch.zeros(4, 3), noise)
    assert out.scheduled.tolist() == [False, True, True, True] and out.transmit.tolist() == [
        False,
        True,
        True,
        False,
    ]
    out = SilentChannel(4, 0)(torch.zeros(4, 3), noise)
    assert not out.transmit.any() and out.gate.sum() == 0


def test_random_k_is_uniform_over_agents() -> None:
    noise = torch.rand(20000, 5, 2, generator=torch.Generator().manual_seed(0))
    out = RandomKChannel(5, 2)(torch.zeros(20000, 5, 3), noise)
    assert (out.scheduled.sum(-1) == 2).all()
    assert torch.allclose(out.scheduled.float().mean(0), torch.full((5,), 0.4), atol=0.015)


def _channel(kind: str, n: int, d: int, k: int, **kw):
    """The registered channel ``kind`` with K = ``k`` as given (A-SIG also takes the observation size)."""
    cls = lookup(CHANNELS, "channel", kind)
    return cls(n, d, k, **kw) if cls is ASIGChannel else cls(n, k, **kw)


@pytest.mark.parametrize("kind", ["none", "all", "asig", "random"])
def test_k_out_of_range_is_an_error(kind: str) -> None:
    for k in (-1, 5):
        with pytest.raises(ValueError, match="channel access K"):
            _channel(kind, 4, 3, k)
    with pytest.raises(ValueError, match="unknown channel"):
        _channel("topk", 4, 3, 1)
    with pytest.raises(ValueError, match="erasure_p"):
        _channel(kind, 4, 3, 1, erasure_p=1.5)


@pytest.mark.parametrize("k", [0, 4])
def test_k_zero_silence_and_k_n_broadcast(k: int) -> None:
    ch = ASIGChannel(4, 3, k)
    out = ch(torch.randn(7, 4, 3))
    assert out.transmit.sum().item() == 7 * k and torch.equal(out.gate, out.transmit.float())


@pytest.mark.parametrize("ste", ["identity", "sigmoid", "gumbel"])
def test_straight_through_gradient_reaches_scorer_and_forward_is_hard(ste: str) -> None:
    torch.manual_seed(0)
    n, d = 5, 6
    ch = ASIGChannel(n, d, 2, erasure_p=0.8, ste=ste, temperature=0.5).train()
    enc = AttentionEncoder(n, d)
    obs = torch.randn(8, 3, n, d)
    noise = torch.rand(8, 3, n, 2, generator=torch.Generator().manual_seed(1))
    out = ch(obs, noise)
    assert torch.equal(out.gate, out.transmit.float())  # forward value exactly 0/1
    assert (out.transmit.sum(-1) <= 2).all() and (out.transmit <= out.delivered).all()
    z, _ = enc(obs, out.gate)
    z.pow(2).sum().backward()
    grads = [p.grad for p in ch.scorer.parameters()]
    assert all(g is not None and g.abs().sum() > 0 for g in grads)
    with torch.no_grad():  # no surrogate without autograd: the same schedule and gate values
        quiet = ch(obs, noise)
    assert torch.equal(quiet.gate, out.gate.detach()) and torch.equal(quiet.transmit, out.transmit)


def test_gumbel_noise_only_in_training_and_replayable() -> None:
    ch, obs = channel_with([3.0, 2.0, 1.0, 0.0], k=1, ste="gumbel")
    noise = torch.tensor([[0.5, 1e-4], [0.5, 0.9999], [0.5, 0.5], [0.5, 0.5]])
    train = ch.train()(obs, noise)
    assert train.scheduled.tolist() == [False, True, False, False]  # Gumbel(0.9999) ~ +9.2 lifts agent 1
    assert torch.equal(ch(obs, noise).scheduled, train.scheduled)  # same noise, same mask
    assert ch.eval()(obs, noise).scheduled.tolist() == [True, False, False, False]


def test_sigmoid_surrogate_is_centred_between_kth_and_next() -> None:
    ch, obs = channel_with([4.0, 2.0, -0.5], k=1, ste="sigmoid")
    obs.requires_grad_(True)
    grad = torch.autograd.grad(ch(obs).gate.sum(), obs)[0].squeeze(-1)
    # threshold (4 + 2) / 2 = 3, so d gate_i / d c_i = sigmoid'(c_i - 3)
    x = torch.tensor([1.0, -1.0, -3.5])
    assert torch.allclose(grad, torch.sigmoid(x) * (1 - torch.sigmoid(x)), atol=1e-6)


def test_rates() -> None:
    noise = torch.tensor([[[0.95, 0.0], [0.1, 0.0]], [[0.1, 0.0], [0.1, 0.0]]])
    out = BroadcastChannel(2, 2, erasure_p=0.9)(torch.zeros(2, 2, 1), noise)
    assert scheduled_rate(out).item() == 1.0 and communication_rate(out).item() == 0.75
    assert communication_rate(out, torch.tensor([True, False])).item() == 0.5
