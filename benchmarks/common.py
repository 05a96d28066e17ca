"""What the benchmarks share (``bench_train.py``, ``profile_update.py``): the trainer of a paper configuration and
the clock of the GRU recurrences. Run as a script, a benchmark has ``benchmarks/`` as ``sys.path[0]``; with
``bench_train.py --vs-rev`` the ``mask`` imported is the revision's, so nothing here imports it at the top."""

from __future__ import annotations

import time


def counter(tr, name: str) -> int:
    """A trainer counter; revisions before the ``Counters`` dataclass kept them in a dict (``--vs-rev``)."""
    c = tr.counters
    return c[name] if isinstance(c, dict) else getattr(c, name)


def paper_trainer(algo: str, env: str, warmup: int):
    """A trainer of the paper configuration of (algo, env) (MASK and Random-K at K = 4 on Hallway Group, 1 on
    MACF; seed 1) whose replay holds ``warmup`` episodes (updates start at batch_size episodes)."""
    import torch

    from mask import config
    from mask.train import Trainer

    overrides = {"algo": algo, "env": env, "seed": 1, "profile": "paper"}
    if algo in ("mask", "random_k"):
        overrides["k"] = 4 if env == "hallway_group" else 1
    try:
        cfg = config.resolve(overrides)
    except (
        config.ConfigError
    ) as exc:  # a revision before profiles had one name (``--vs-rev``) calls it budget
        if "'profile'" not in str(exc):
            raise
        overrides["budget"] = overrides.pop("profile")
        cfg = config.resolve(overrides)
    torch.set_num_threads(cfg.torch_threads)
    tr = Trainer(cfg)
    while counter(tr, "episodes") < warmup:
        tr.collect_step()
        tr.maybe_update()
    return tr


class RecurrenceClock:
    """Accumulates the wall time of ``mask.parts.gru``'s recurrences outside inference mode (the update)."""

    def __init__(self) -> None:
        from mask.parts import gru

        self.seconds = 0.0
        self._gru = gru
        self._forward, self._backward = gru.gru_packed, gru._GRUFunction.backward

    def __enter__(self) -> RecurrenceClock:
        import torch

        forward, backward = self._forward, self._backward

        def timed_forward(*args, **kwargs):
            if torch.is_inference_mode_enabled():
                return forward(*args, **kwargs)
            t0 = time.perf_counter()
            out = forward(*args, **kwargs)
            self.seconds += time.perf_counter() - t0
            return out

        def timed_backward(ctx, grad_out):
            t0 = time.perf_counter()
            out = backward(ctx, grad_out)
            self.seconds += time.perf_counter() - t0
            return out

        self._gru.gru_packed = timed_forward  # run_gru looks it up in the module at call time
        self._gru._GRUFunction.backward = staticmethod(timed_backward)
        return self

    def __exit__(self, *exc) -> None:
        self._gru.gru_packed = self._forward
        self._gru._GRUFunction.backward = staticmethod(self._backward)


def recurrence_clock() -> RecurrenceClock | None:
    """A ``RecurrenceClock`` (the GRU recurrences' share of the update), or None for a revision without
    ``mask.parts.gru`` (``--vs-rev``)."""
    try:
        return RecurrenceClock()
    except ImportError:
        return None
