"""QMIX (Rashid et al., ICML 2018) as in EPyMARL's qmix.yaml with a recurrent agent.

Source: uoe-agents/epymarl@cbc38c0 `config/algs/qmix.yaml` and the copy shipped with chenf-ai/MASIA@0106fea,
the code behind the reference curve `qmix_hallway_group.csv`. Scalar Q per agent from GRU(64), QMIX
hypernetwork mixer (embed 32, 2 hypernet layers of 64), one-step double-Q targets, MSE, Adam 5e-4,
epsilon 1 -> 0.05 over 50k steps, reward standardisation, target copy every 200 updates.
On MACF the RiskQ repository's shared settings are used instead (RMSprop 1e-3, epsilon over 100k steps,
target every 200 episodes, last action in the input), as the reference curve `qmix_macf.csv` did.

Deliberate deviations:
- EPyMARL's qmix.yaml sets use_rnn False; we use the GRU agent (use_rnn True), as the reference run did.
"""

from mask.registry import EPYMARL_DEFAULTS, AlgorithmSpec, register

SPEC = register(
    AlgorithmSpec(
        name="qmix",
        channel="none",
        encoder=False,
        head="q",
        mixer="qmix",
        risk="neutral",
        defaults=EPYMARL_DEFAULTS,
        env_defaults={
            "macf": {
                "optimizer": "rmsprop",
                "lr": 1e-3,
                "standardise_rewards": False,
                "epsilon_anneal_steps": 100_000,
                "target_update_unit": "episodes",
                "obs_last_action": True,
            }
        },
        source="Rashid et al. 2018; uoe-agents/epymarl@cbc38c0 qmix.yaml (GRU agent), RiskQ@5d7bcc1 on MACF",
        deviations=("recurrent agent (EPyMARL's yaml has use_rnn False)",),
    )
)
