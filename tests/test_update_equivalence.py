"""The optimised learning update computes what the straightforward one (tests/reference_update.py, main @
ff80b6d) computes: same losses and same (clipped) gradients, relative difference <= 1e-5, for every registered
algorithm on both paper environments, with and without erasure."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from reference_update import reference_update

from mask import experiments, registry
from mask.config import resolve
from mask.parts.buffer import _FIELDS, Batch
from mask.train import Trainer

# the environments of the paper's experiments
PAPER_ENVS = tuple(
    sorted({experiments.load_experiment(e.path).env for e in experiments.manifest() if e.kind == "training"})
)
TOL = 1e-5


def _cases():
    for env in PAPER_ENVS:
        for algo in registry.names():
            yield algo, env, 1.0
            if registry.get(algo).channel != "none":
                yield algo, env, 0.7


def _batch(buffer, idx) -> Batch:
    """EpisodeBuffer.sample with chosen episodes."""
    t = int(buffer.lengths[idx].max())
    return Batch(
        **{
            name: torch.from_numpy(
                np.ascontiguousarray(arr[idx, : t + 1 if _FIELDS[name][0] == "obs" else t])
            )
            for name, arr in buffer.data.items()
        }
    )


def _rel(a: torch.Tensor, b: torch.Tensor, floor: float) -> float:
    """||a - b|| / ||b||; ``floor`` bounds ||b|| from below for gradients that are zero in exact arithmetic
    (e.g. the attention key bias, to which softmax is invariant: float noise of ~1e-11 either way)."""
    return float((a - b).norm() / max(float(b.norm()), floor))


@pytest.mark.parametrize("algo,env,erasure_p", list(_cases()))
def test_update_matches_reference(algo, env, erasure_p):
    k = {"hallway_group": 3, "macf": 1}[env]
    episodes = 4 if env == "macf" else 12
    cfg = resolve(
        {
            "algo": algo,
            "env": env,
            "k": k,
            "seed": 7,
            "erasure_p": erasure_p,
            "batch_size": episodes,
            "buffer_size": 50,
        }
    )
    tr = Trainer(cfg)
    while tr.counters.episodes < 2 * episodes:
        tr.collect_step()
    learner = tr.learner
    # make the target networks differ from the online ones, as they do between target updates
    with torch.no_grad():
        for p in learner.target_mac.parameters():
            p.add_(0.01 * torch.randn_like(p))
    ref = copy.deepcopy(learner)
    order = np.argsort(tr.buffer.lengths[: 2 * episodes], kind="stable")
    halves = (order[::2], order[1::2])  # two batches, each with a spread of episode lengths
    for step in range(2):  # the second batch is drawn after one optimiser step
        batch = _batch(tr.buffer, halves[step])
        assert env == "macf" or not bool(batch.filled.all())  # on Hallway Group: padding to skip
        ref.generator = torch.Generator().manual_seed(100 + step)
        learner.generator = torch.Generator().manual_seed(100 + step)
        want = reference_update(ref, batch)
        grads_ref = [None if p.grad is None else p.grad.clone() for p in ref.params]  # None: unused part
        ref.optimiser.step()
        step_fn = learner.optimiser.step
        captured: list = []

        def capture(captured=captured):
            captured.extend(None if p.grad is None else p.grad.clone() for p in learner.params)

        learner.optimiser.step = capture
        # unmeasured: a measurement moves repr_balance=grad_ratio's weight (tests/test_calibration.py)
        got = learner.update(batch, measure=False)
        learner.optimiser.step = step_fn
        step_fn()
        for key, value in want.items():
            assert got[key] == pytest.approx(value, rel=TOL, abs=1e-7), key
        assert len(captured) == len(grads_ref)
        names = [
            n
            for m in (learner.mac, learner.mixer, learner.repr)
            if m is not None
            for n, _ in m.named_parameters()
        ]
        floor = 1e-4 * float(torch.cat([r.flatten() for r in grads_ref if r is not None]).norm())
        for name, g, r in zip(names, captured, grads_ref):
            if r is None or g is None:  # a part the loss does not use (mask_paper's projection, reward head)
                assert (r is None or not r.any()) and (g is None or not g.any()), name
                continue
            assert _rel(g, r, floor) <= TOL, (name, _rel(g, r, floor), float(r.norm()))
