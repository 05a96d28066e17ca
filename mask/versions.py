"""What a run's numbers depend on beyond its config: the results version (in the run key) and the numerics (a
tag on every run, not in the key). The rule, also in ``docs/DECISIONS.md`` ("Versions"):

**Results version**: bumped when what a run computes changes in meaning: a default, a loss, an input, a
schedule, a fix. A bump is an entry of ``RESULTS_HISTORY`` naming the *components* it changes. A config's
results version (``results_version``) is the latest entry that names a component the config uses, or ``BASE``
(the single version of every run before per-component versions) when none does. It is part of the run key
(``mask.config.run_key``) and the tag ``mask.results_version``: after a bump the runs that use the changed
component are no longer found as finished (``mask reproduce`` trains them again) nor reported as current, and
every other run keeps its key.

**Components** are read off the config (``components``), so the version follows the composition:

- ``harness``: what every run uses (the training loop, replay, exploration, the learner's targets, TD(lambda),
  double-Q, reward standardisation, clipping, the GRU agent, greedy evaluation);
- ``env.<env>``: the environment's dynamics and rewards;
- ``algo.<algo>``: a change of meaning for one algorithm's runs that lives in no part (its declaration's
  resolution); a new default needs no bump: it changes the config, hence the key, of that algorithm only;
- one per slot of the architecture: ``channel.<channel>``, ``head.<head>``, ``mixer.<mixer>``,
  ``risk.<risk>``, ``optimizer.<optimizer>``, and ``encoder`` with ``repr_loss.<repr_loss>`` when the encoder
  is on.

An algorithm is a composition of shared parts, so a change to a shared part is entered once, under the part's
component, and moves the version of every algorithm (and every config) that uses it and of no other: a fix to
the IQN head (``head.iqn``) stales MASK, ``mask_paper`` and Random-K, not QMIX, MASIA or RiskQ. Code reached
under an option belongs to the part it lives in (the STE variants: ``channel.asig``; the quantile Huber
weighting: ``harness``). When in doubt, the coarser component: a bump too many retrains runs that were
current, a bump too few reports stale runs as current.

**Numerics**: a change of float order only, the same function of the same inputs in exact arithmetic computed in
another order (one GEMM for three, a batched pass, a fused kernel, a torch upgrade). It must pass
``tests/test_update_equivalence.py`` (losses and gradients within a relative 1e-5 on fixed batches, every
algorithm, both environments, with and without erasure), keep ``tests/test_act_replay_invariant.py`` green and
keep determinism on one machine. One that changes bits increments ``NUMERICS`` (the tag ``mask.numerics`` on
every training and evaluation run) and re-records the behaviour pin in the same commit, named in its message.
Passing the equivalence test is necessary, not sufficient: a new epsilon or a new schedule can pass it on two
batches and is still a change of meaning. The environments are never numerics: their float64 order is part of
what they compute (MACF's exact ties at its thresholds), so any change of their bits is a results change
(``env.<env>``). Reports may mix numerics; each table and ``claims.md`` says which its runs carry.

Whether a *recorded* run is current (its components read off its tags, logged config or algorithm) is
``mask.currency``.

**Mechanical checks**: the behaviour pin (``tests/test_behaviour_pin.py``) trains a config of every component a
registered algorithm uses (``tests/test_versions.py`` checks the coverage), and its recorder
(``tests/fixtures/record_behaviour.py``) refuses to re-record a pinned run whose numbers changed unless its run
key changed (a results bump of a component it uses) or ``NUMERICS`` did; the pin records the numerics it was made
under, and the test fails when the code's differs.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from mask import schema

# Results versions 1 and 2 changed every run (before components existed):
#   1  the first harness (commits up to ff80b6d, 2026-12-14);
#   2  previous-action input zero at t = 0 while acting (as in replay); A-SIG scores computed in float64 and
#      rounded to float32 (schedules independent of the batch shape); L_AE / L_pred exclude the bootstrap
#      observation after a terminal step (MASIA's mask); MASIA anneals epsilon over 100k steps on MACF like
#      every other algorithm there.
BASE = 2

HARNESS = "harness"
SLOTS = ("channel", "head", "mixer", "risk", "optimizer")  # the config keys that name a part, always used
ENCODER = "encoder"  # with repr_loss.<name>, only when the config's encoder is on


@dataclass(frozen=True)
class Bump:
    """One results version: the components whose meaning it changes, and what changed."""

    version: int
    components: tuple[str, ...]
    what: str


# Every results version after BASE, oldest first, versions increasing (one sequence across components). A bump:
# append e.g. ``Bump(3, ("head.iqn",), "the IQN head's embedding fixed")``, the next number after the last entry
# (or BASE); the configs using one of its components get new run keys, every other config keeps its own.
RESULTS_HISTORY: tuple[Bump, ...] = ()

# The numerics of the code: the float order of the learner's computation.
#   1  the float order of the code when numerics were first tagged (issue 22). Runs made before carry no
#      ``mask.numerics`` tag (reports: "none"); their ``mask.git_commit`` says which code made them.
#   2  the GRU backward's gate coefficients in 10 ops, most in place, instead of 13 (mask/parts/gru.py; the same
#      products regrouped: outputs and gradients within 2.4e-7 relative of numerics 1's).
NUMERICS = 2


def _get(values: Any, key: str) -> Any:
    return values.get(key) if isinstance(values, Mapping) else getattr(values, key, None)


def _on(value: Any) -> bool:
    """A boolean config value, also as MLflow logs it ("True")."""
    return value is True or str(value).lower() in ("true", "1")


def components(values: Any) -> tuple[str, ...]:
    """The components a config uses (module doc): of a ``RunConfig``, its ``to_dict()``, or a run's MLflow params."""
    out = [HARNESS, f"env.{_get(values, 'env')}", f"algo.{_get(values, 'algo')}"]
    out += [f"{slot}.{_get(values, slot)}" for slot in SLOTS]
    if _on(_get(values, "encoder")):
        out += [ENCODER, f"repr_loss.{_get(values, 'repr_loss')}"]
    return tuple(out)


def version_of(used: Iterable[str], history: tuple[Bump, ...] | None = None) -> int:
    """The results version of a run that uses the components ``used``: the latest bump naming one, else BASE."""
    used = set(used)
    history = RESULTS_HISTORY if history is None else history
    return max((b.version for b in history if used.intersection(b.components)), default=BASE)


def results_version(values: Any) -> int:
    """The results version of a config (``RunConfig``, dict or MLflow params): part of its run key."""
    return version_of(components(values))


def run_tags(values: Any) -> dict[str, str]:
    """The version tags of a training or evaluation run of the config ``values``."""
    return {
        schema.TAG_RESULTS_VERSION: str(results_version(values)),
        schema.TAG_COMPONENTS: " ".join(components(values)),
        schema.TAG_NUMERICS: str(NUMERICS),
    }


def resumed_numerics(previous: str | None) -> str:
    """The numerics tag of a run resumed by this code: ``NUMERICS``, or the earlier tag joined with it when the
    run was started under other numerics ("1+2"; "none+2" for a run started before numerics were tagged)."""
    now = str(NUMERICS)
    parts = (previous or "none").split("+")
    return "+".join(parts if now in parts else [*parts, now])
