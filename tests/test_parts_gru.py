"""mask.parts.gru: the sequence GRU against nn.GRU, its hand-written backward, and the one-step acting path
(bit-equal to the recurrence it shortcuts, so acting is unchanged by it)."""

import pytest
import torch
from torch import nn

from mask.parts.gru import Packing, _recurrence, gru_packed, run_gru

torch.set_num_threads(1)
B, T, N, D, H = 3, 7, 4, 6, 16


def _rnn() -> nn.GRU:
    torch.manual_seed(0)
    return nn.GRU(D, H, batch_first=True)


def test_sequence_matches_nn_gru_values_and_gradients() -> None:
    rnn = _rnn()
    x = torch.randn(B, T, N, D, requires_grad=True)
    h0 = torch.randn(B * N, H)
    out, last = run_gru(rnn, x, h0, None)
    ref, ref_last = rnn(x.transpose(1, 2).reshape(B * N, T, D), h0.unsqueeze(0))
    ref = ref.view(B, N, T, H).transpose(1, 2)
    assert torch.allclose(out, ref, atol=1e-6) and torch.allclose(last, ref_last[0], atol=1e-6)
    g = torch.randn_like(out)
    grads = torch.autograd.grad((out * g).sum(), [x, *rnn.parameters()])
    ref_grads = torch.autograd.grad((ref * g).sum(), [x, *rnn.parameters()])
    for a, b in zip(grads, ref_grads):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("mode", ["no_grad", "inference_mode"])
def test_one_step_acting_path_is_bit_equal_to_the_recurrence(mode: str) -> None:
    rnn = _rnn()
    x = torch.randn(B * N, D)
    h = torch.randn(B * N, H)
    with torch.no_grad():
        gi = torch.addmm(rnn.bias_ih_l0, x, rnn.weight_ih_l0.t())
        want = _recurrence(gi, h, rnn.weight_hh_l0, rnn.bias_hh_l0, [B * N])[0]
    with getattr(torch, mode)():
        got = gru_packed(rnn, x, [B * N], h)
        seq, hidden = run_gru(rnn, x.view(B, 1, N, D), h, None)
    assert torch.equal(got, want) and torch.equal(seq.reshape(B * N, H), want) and torch.equal(hidden, want)


def test_stepping_equals_the_sequence_and_packing_skips_padding() -> None:
    rnn = _rnn()
    x = torch.randn(B, T, N, D)
    with torch.no_grad():
        full, _ = run_gru(rnn, x, None, None)
        h, steps = None, []
        for t in range(T):
            out, h = run_gru(rnn, x[:, t : t + 1], h if h is not None else torch.zeros(B * N, H), None)
            steps.append(out)
        assert torch.allclose(torch.cat(steps, 1), full, atol=1e-6)
        lengths = torch.tensor([T, 2, 5])
        packing = Packing(lengths, T)
        packed, last = run_gru(rnn, packing.pack(x), None, packing)
        unpacked = packing.unpack(packed)
        for b, n in enumerate(lengths.tolist()):
            assert torch.allclose(unpacked[b, :n], full[b, :n], atol=1e-6)
            assert torch.all(unpacked[b, n:] == 0)
            assert torch.allclose(last.view(B, N, H)[b], full[b, n - 1], atol=1e-6)
