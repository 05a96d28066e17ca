"""Random-K: MASK with the learned scheduler replaced by K agents drawn uniformly at random each step.

The paper's "MASK Rand-Baseline" (Figure 4): it isolates what the learned A-SIG scores add over merely having
K channels. Everything else (encoder, IQN head, mixer, CVaR, learner) is MASK's declaration.
"""

from dataclasses import replace

from mask.algorithm import SPEC as MASK
from mask.registry import register

SPEC = register(
    replace(
        MASK,
        name="random_k",
        channel="random",
        source="Aydin & Ceran, MASK, Section IV-B (random baseline)",
        deviations=MASK.deviations + ("the K transmitting agents are drawn uniformly at random each step",),
    )
)
