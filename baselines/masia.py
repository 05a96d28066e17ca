"""MASIA (Guan et al., NeurIPS 2022) as released: chenf-ai/MASIA@0106fea `masia.yaml` + `default.yaml`.

Everybody broadcasts its full observation; the ObAttnAE attention aggregator builds z (N x 8), trained with
L_AE + L_pred (2-step latent prediction against a hard-copied target encoder) + reward prediction, all
coefficients 1; agents take concat(f_o(o_i), g_i * z, id_i); scalar Q, QMIX mixer, one-step double-Q, MSE,
one Adam 5e-4 over everything, epsilon 1 -> 0.05 over 50k steps, reward standardisation, target and momentum
copy every 200 updates. The code behind the reference curve `masia_hallway_group.csv`.

Deliberate deviations: none intended. The target encoder of L_pred is the target controller's encoder (the
released code keeps a separate momentum copy, hard-copied at the same moments: the same weights).
"""

from dataclasses import replace

from mask.registry import EPYMARL_DEFAULTS, AlgorithmSpec, register

SPEC = register(
    AlgorithmSpec(
        name="masia",
        channel="all",
        encoder=True,
        head="q",
        mixer="qmix",
        risk="neutral",
        defaults={**EPYMARL_DEFAULTS, "lambda_repr": 1.0, "lambda_pred": 1.0, "lambda_rew": 1.0},
        # No MASIA config for MACF exists; every algorithm anneals epsilon over 100k steps there (RiskQ's
        # setting), so that Figure 3's comparison does not rest on different exploration.
        env_defaults={"macf": {"epsilon_anneal_steps": 100_000}},
        source="Guan et al. 2022; chenf-ai/MASIA@0106fea masia.yaml",
        deviations=(
            (
                "the L_pred target encoder is the target controller's encoder (same weights as the released "
                "momentum copy with momentum_tau 1)"
            ),
            (
                "on MACF (no MASIA config exists) epsilon anneals over 100k steps, the schedule of every other "
                "algorithm there"
            ),
        ),
    )
)

# MASIA with A-SIG: MASIA's head, mixer, losses and defaults, with MASK's learned scorer and central top-K arbiter
# in place of the broadcast. Not a published method: the first rung of the component ladder from MASIA to MASK
# (studies/ablation_mask_components.toml), which isolates what the channel constraint costs MASIA's learner.
ASIG_SPEC = register(
    replace(
        SPEC,
        name="masia_asig",
        channel="asig",
        uses_k=True,
        defaults={**SPEC.defaults, "ste": "sigmoid"},
        source="MASIA (Guan et al. 2022) with MASK's A-SIG channel (Aydin & Ceran): a ladder variant",
        deviations=SPEC.deviations
        + (
            "the broadcast is replaced by A-SIG: learned scores, central top-K arbiter, sigmoid straight-through",
        ),
    )
)
