"""How the reference levels the claims check needs are measured: the untrained (random-play) level of a task.

A claim that presupposes learning (a plateau, "comparable", "beats", "stable") can pass on noise when no
series has learned anything: untrained curves are flat and equal. ``mask.reports.claims`` therefore makes
such claims inconclusive unless the compared series have left the untrained level.

Random play: every agent picks an action uniformly among its available ones, independently at every step,
on ``RANDOM_PLAY_EPISODES`` episodes of the environment's default parameters reset with seeds
``0 .. RANDOM_PLAY_EPISODES - 1``, actions drawn from ``numpy.random.default_rng(RANDOM_PLAY_ACTION_SEED)``.
``random_play(env)`` recomputes it (a fraction of a second); each environment declares its levels with it
(``mask.envs.Facts``: ``random_play``, ``optimum``), checked against ``random_play`` by
``tests/test_reports_units.py``:

=================  ====================  ===========================  =======================
task               metric                random play (mean ± s.e.)     optimum
=================  ====================  ===========================  =======================
Hallway Group      test win-group        0.029 ± 0.005                 2.0 (both groups win)
MACF               test return           -2572.9 ± 30.1                (none stated)
=================  ====================  ===========================  =======================

Caveat for MACF: a *greedy* untrained network usually plays one action all the time, and some constant
actions score far above random play (on the 50 first seeds, constant action 11 gives about -960 and
constant action 19 about -65), so a return above the random-play level is necessary for learning but does
not prove it.
"""

from __future__ import annotations

import numpy as np

RANDOM_PLAY_EPISODES = 1000
RANDOM_PLAY_ACTION_SEED = 12345


def random_play(
    env: str, n_episodes: int = RANDOM_PLAY_EPISODES, action_seed: int = RANDOM_PLAY_ACTION_SEED, **params
) -> dict[str, tuple[float, float]]:
    """Per-episode metrics of uniform random play: ``{metric: (mean, standard error)}`` over ``n_episodes``
    episodes reset with seeds ``0 .. n_episodes - 1`` (one batched copy per episode)."""
    from mask import envs  # PettingZoo: loaded only when random play is measured

    core = envs.make_batched(env, n_episodes, **params)
    core.reset(seed=list(range(n_episodes)))
    rng = np.random.default_rng(action_seed)
    done = np.zeros(n_episodes, dtype=bool)
    metrics: dict[str, np.ndarray] = {}
    while not done.all():
        avail = core.avail_actions()
        actions = (rng.random(avail.shape) * avail).argmax(-1)  # uniform among the available actions
        step = core.step(actions)
        ended = (step.terminated | step.truncated) & ~done
        for name, values in step.episode.items():
            metrics.setdefault(name, np.full(n_episodes, np.nan))[ended] = values[ended]
        done |= ended
    return {k: (float(v.mean()), float(v.std(ddof=1) / np.sqrt(v.size))) for k, v in metrics.items()}
