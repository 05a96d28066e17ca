"""Recurrence over whole sequences: a GRU with a hand-written backward pass, and the packed layout of padded
replayed episodes (``Packing``) that lets the learning step skip the padding.

GRU (same equations as ``nn.GRU``, whose parameters it uses). On CPU ``nn.GRU`` builds an autograd graph of
~15 small ops per time step and its backward computes the recurrent weight gradient with one small GEMM per
step. Here the input projection x W_ih^T + b_ih of all steps is one GEMM (as ``nn.GRU`` on CPU does), the
recurrence writes its gates into preallocated buffers, the backward runs 4 ops per step (the gate gradients are
a per-step coefficient tensor, computed for all steps at once, times dh) and the weight gradients are one GEMM
over all steps. Equations of PyTorch's ``gru_cell`` (aten/src/ATen/native/RNN.cpp), gates ordered (r, z, n):
r = sigmoid(gi_r + gh_r), z = sigmoid(gi_z + gh_z), n = tanh(gi_n + r * gh_n), h' = (h - n) * z + n, with
gi = x W_ih^T + b_ih and gh = h W_hh^T + b_hh. Only the order of floating-point additions differs (tested).

Packed layout (as ``torch.nn.utils.rnn.PackedSequence``): the valid steps of B sequences, sequences sorted by
length (descending, stable), stored time-major: step t holds the ``batch_sizes[t]`` sequences still running, so
the recurrence at step t runs on a prefix of the rows. A replayed batch is cut to its longest episode; the
shorter episodes' padding steps only ever enter the loss multiplied by a zero mask (and no valid step depends on
a later step through the networks), so computing the networks on the valid steps only and filling the padding
with zeros gives the same losses and gradients.
"""

from __future__ import annotations

import itertools

import torch
from torch import nn


class Packing:
    """Valid steps of B padded sequences of ``steps`` steps, ``lengths`` [B] (1 <= length <= steps)."""

    def __init__(self, lengths: torch.Tensor, steps: int) -> None:
        lengths = lengths.long()
        if lengths.numel() == 0 or int(lengths.min()) < 1 or int(lengths.max()) > steps:
            raise ValueError(f"sequence lengths must be in 1..{steps}")
        self.b, self.steps = int(lengths.shape[0]), steps
        self.order = torch.argsort(lengths, descending=True, stable=True)  # sorted position -> sequence
        sorted_len = lengths[self.order]
        alive = sorted_len.unsqueeze(0) > torch.arange(steps).unsqueeze(1)  # [steps, B] time-major
        self.batch_sizes = alive.sum(1).tolist()
        grid = self.order.unsqueeze(0) * steps + torch.arange(steps).unsqueeze(1)  # flat index b * steps + t
        self.index = grid[alive]  # [P] packed row -> flat padded position
        self.size = int(self.index.shape[0])
        offsets = torch.tensor([0] + self.batch_sizes[:-1]).cumsum(0)
        self.last = offsets[sorted_len - 1] + torch.arange(self.b)  # packed row of each sorted sequence's end
        self.full = self.size == self.b * steps

    @staticmethod
    def from_mask(filled: torch.Tensor, extra: int = 0) -> Packing:
        """From a prefix mask filled [B, T] (episode steps), plus ``extra`` steps (e.g. 1: the bootstrap obs)."""
        return Packing(filled.sum(1) + extra, filled.shape[1] + extra)

    def pack(self, x: torch.Tensor | None) -> torch.Tensor | None:
        """x [B, steps, ...] -> [P, ...]."""
        if x is None:
            return None
        return x.reshape(self.b * self.steps, *x.shape[2:]).index_select(0, self.index)

    def unpack(self, x: torch.Tensor | None) -> torch.Tensor | None:
        """x [P, ...] -> [B, steps, ...], zeros (False) at the padding."""
        if x is None:
            return None
        out = x.new_zeros(self.b * self.steps, *x.shape[1:]).index_copy(0, self.index, x)
        return out.view(self.b, self.steps, *x.shape[1:])

    def sort_rows(self, h: torch.Tensor, n: int) -> torch.Tensor:
        """Per-(sequence, agent) rows [B*n, H] in sequence order -> sorted order."""
        return h.view(self.b, n, -1).index_select(0, self.order).reshape(self.b * n, -1)

    def final_rows(self, out: torch.Tensor, n: int) -> torch.Tensor:
        """Packed outputs [P*n, H] -> each sequence's last step [B*n, H] in sequence order."""
        last = out.view(self.size, n, -1).index_select(0, self.last)  # sorted order
        inverse = torch.empty_like(self.order)
        inverse[self.order] = torch.arange(self.b)
        return last.index_select(0, inverse).reshape(self.b * n, -1)


def _recurrence(gi: torch.Tensor, h0: torch.Tensor, w_hh: torch.Tensor, b_hh: torch.Tensor, rows: list[int]):
    """gi [R, 3H] (input projection incl. b_ih, packed: step t = the next rows[t] rows), h0 [rows[0], H]
    -> out [R, H] and the saved gates rz [R, 2H], n [R, H], ghn [R, H] (gh_n = h W_hh_n^T + b_hh_n)."""
    total, h3 = gi.shape
    hd = h3 // 3
    out, rz = gi.new_empty(total, hd), gi.new_empty(total, 2 * hd)
    n, ghn = gi.new_empty(total, hd), gi.new_empty(total, hd)
    w_rz, w_n = w_hh[: 2 * hd].t(), w_hh[2 * hd :].t()
    gi_rz = gi[:, : 2 * hd] + b_hh[: 2 * hd]  # so that gi_rz + b_hh_rz + h W_hh_rz^T is one addmm
    b_n = b_hh[2 * hd :]
    # per-step views made once (split) rather than sliced in the loop; one step: the tensors themselves
    tensors = (gi_rz, gi[:, 2 * hd :], rz, rz[:, :hd], rz[:, hd:], n, ghn, out)
    steps = [tensors + (rows[0],)] if len(rows) == 1 else zip(*(x.split(rows) for x in tensors), rows)
    h = h0
    for gi_rz_t, gi_n_t, rz_t, r_t, z_t, n_t, ghn_t, out_t, r in steps:
        hp = h if h.shape[0] == r else h[:r]
        torch.addmm(gi_rz_t, hp, w_rz, out=rz_t)
        rz_t.sigmoid_()
        torch.addmm(b_n, hp, w_n, out=ghn_t)
        torch.addcmul(gi_n_t, r_t, ghn_t, out=n_t)
        n_t.tanh_()
        h = torch.addcmul(n_t, hp - n_t, z_t, out=out_t)
    return out, rz, n, ghn


def _one_step(gi: torch.Tensor, h: torch.Tensor, w_hh: torch.Tensor, b_hh: torch.Tensor) -> torch.Tensor:
    """``_recurrence`` for a single step without saved gates (acting): the same ops in the same order, hence
    the same values, without its buffers and per-step views (about 18 dispatched ops instead of 29)."""
    hd = h.shape[1]
    rz = torch.addmm(gi[:, : 2 * hd] + b_hh[: 2 * hd], h, w_hh[: 2 * hd].t()).sigmoid_()
    ghn = torch.addmm(b_hh[2 * hd :], h, w_hh[2 * hd :].t())
    n = torch.addcmul(gi[:, 2 * hd :], rz[:, :hd], ghn).tanh_()
    return torch.addcmul(n, h - n, rz[:, hd:])


def _previous_rows(h0: torch.Tensor, out: torch.Tensor, rows: list[int]) -> torch.Tensor:
    """The hidden state each packed row started from: [R, H]."""
    parts, s = [h0[: rows[0]]], 0
    for r_prev, r in itertools.pairwise(rows):
        parts.append(out[s : s + r])
        s += r_prev
    return torch.cat(parts, 0)


class _GRUFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, gi, h0, w_hh, b_hh, rows):
        out, rz, n, ghn = _recurrence(gi, h0, w_hh, b_hh, rows)
        ctx.rows = rows
        ctx.save_for_backward(h0, w_hh, out, rz, n, ghn)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        h0, w_hh, out, rz, n, ghn = ctx.saved_tensors
        rows = ctx.rows
        total, hd = out.shape
        grad_out = grad_out.contiguous()
        h_prev = _previous_rows(h0, out, rows)
        r, z = rz[:, :hd], rz[:, hd:]
        # d(pre-activations) = coef * dh for every row at once: dn_pre = dh (1 - z)(1 - n^2), d gh_n = dn_pre r,
        # d r_pre = dn_pre gh_n r (1 - r), d z_pre = dh (h_prev - n) z (1 - z)
        # numerics 2 (mask.versions): 10 ops, most in place, instead of 13 with a temporary each
        one = out.new_ones(())
        zc = torch.sub(one, z)  # 1 - z
        a = torch.addcmul(one, n, n, value=-1).mul_(zc)  # (1 - z)(1 - n^2)
        coef = out.new_empty(total, 3, hd)
        torch.mul(a, ghn, out=coef[:, 0]).mul_(torch.addcmul(r, r, r, value=-1))  # a gh_n r (1 - r)
        torch.sub(h_prev, n, out=coef[:, 1]).mul_(z).mul_(zc)  # (h_prev - n) z (1 - z)
        torch.mul(a, r, out=coef[:, 2])
        dgh = torch.empty_like(coef)  # gradient of gh = h W_hh^T + b_hh
        dh_all = torch.empty_like(out)  # total gradient reaching each packed output
        steps = list(
            zip(
                dh_all.split(rows),
                grad_out.split(rows),
                coef.split(rows),
                dgh.split(rows),
                z.split(rows),
                rows,
            )
        )
        carry = None
        for dh, g_t, coef_t, dgh_t, z_t, r_ in reversed(steps):
            if carry is None:
                dh.copy_(g_t)
            elif carry.shape[0] == r_:
                torch.add(carry, g_t, out=dh)
            else:  # sequences that end at this step get no gradient from later steps
                dh.copy_(g_t)
                dh[: carry.shape[0]] += carry
            torch.mul(coef_t, dh.unsqueeze(1), out=dgh_t)
            carry = torch.addmm(dh * z_t, dgh_t.view(r_, 3 * hd), w_hh)
        dgh2 = dgh.view(total, 3 * hd)
        grad_w_hh = dgh2.t() @ h_prev
        grad_b_hh = dgh2.sum(0)
        dgi = dgh  # used up: the input gradient is written over it (no copy)
        torch.mul(dh_all, a, out=dgi[:, 2])  # the input part of n is not multiplied by r
        grad_h0 = None
        if ctx.needs_input_grad[1]:
            grad_h0 = torch.zeros_like(h0)
            grad_h0[: carry.shape[0]] = carry
        return dgi.view(total, 3 * hd), grad_h0, grad_w_hh, grad_b_hh, None


def gru_packed(
    rnn: nn.GRU, x: torch.Tensor, rows: list[int], hidden: torch.Tensor | None = None
) -> torch.Tensor:
    """Run the single-layer, unidirectional ``rnn`` (its parameters) over packed rows.

    x [R, I] with step t = the next ``rows[t]`` rows (non-increasing; step t's rows continue the first rows[t]
    rows of step t-1), hidden [rows[0], H] | None (zeros) -> out [R, H]."""
    if rnn.num_layers != 1 or rnn.bidirectional or not rnn.bias or rnn.batch_first is not True:
        raise ValueError("gru_packed supports single-layer unidirectional batch-first GRUs with biases")
    gi = torch.addmm(rnn.bias_ih_l0, x, rnn.weight_ih_l0.t())
    h0 = x.new_zeros(rows[0], rnn.hidden_size) if hidden is None else hidden
    params = (rnn.weight_hh_l0, rnn.bias_hh_l0)
    if torch.is_grad_enabled() and (
        gi.requires_grad or h0.requires_grad or any(p.requires_grad for p in params)
    ):
        return _GRUFunction.apply(gi, h0, *params, rows)
    if len(rows) == 1:
        return _one_step(gi, h0, *params)
    return _recurrence(gi, h0, *params, rows)[0]


def run_gru(
    rnn: nn.GRU, x: torch.Tensor, hidden: torch.Tensor | None, packing: Packing | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The per-agent GRU over x [B, T, N, d] (or packed [P, N, d]); rows are (sequence, agent) pairs, hidden
    [B*N, H] in (sequence, agent) order -> (out [B, T, N, H] (or [P, N, H]), hidden_out [B*N, H])."""
    n, d = x.shape[-2:]
    if packing is None:
        b, t = x.shape[:2]
        if t == 1:  # one step (acting): [B, 1, N, d] is already in time-major row order
            out = gru_packed(rnn, x.reshape(b * n, d), [b * n], hidden)
            return out.view(b, 1, n, -1), out
        seq = x.transpose(0, 1).reshape(t * b * n, d)  # time-major rows
        out = gru_packed(rnn, seq, [b * n] * t, hidden)
        return out.view(t, b, n, -1).transpose(0, 1), out[(t - 1) * b * n :]
    rows = [bs * n for bs in packing.batch_sizes]
    h0 = None if hidden is None else packing.sort_rows(hidden, n)
    out = gru_packed(rnn, x.reshape(packing.size * n, d), rows, h0)
    return out.view(packing.size, n, -1), packing.final_rows(out, n)
