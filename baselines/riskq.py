"""RiskQ (Shen et al., NeurIPS 2023) as released: xmu-rl-3dv/RiskQ@5d7bcc1 `RiskQ.yaml` + `default.yaml`.

QR-DQN per-agent utility with 32 fixed quantiles (sorted), Wang(0.75) risk measure in RiskQ's weighting
convention (risk-averse), the "weighted" RiskQ mixer (attention over one scalar of own state per agent, as the
yaml's agent_own_state_size: True makes it), risk-sensitive double-Q, distributional TD(lambda = 0.6),
RMSprop 1e-3, epsilon 1 -> 0.05 over 100k steps, target copy every 200 episodes, last action and id in the
input, no reward standardisation.

Deliberate deviations:
- the quantile Huber loss weights by the predicted quantile's fraction tau_k (standard QR/IQN); the released
  code broadcasts tau over the target axis (weights by tau_j). `quantile_weight=target` restores the released
  behaviour.
"""

from mask.registry import AlgorithmSpec, register

SPEC = register(
    AlgorithmSpec(
        name="riskq",
        channel="none",
        encoder=False,
        head="qr",
        mixer="riskq",
        risk="wang",
        risk_param=0.75,
        defaults={
            "optimizer": "rmsprop",
            "lr": 1e-3,
            "td_lambda": 0.6,
            "standardise_rewards": False,
            "epsilon_anneal_steps": 100_000,
            "target_update_interval": 200,
            "target_update_unit": "episodes",
            "obs_last_action": True,
            "n_quantiles": 32,
            "n_target_quantiles": 32,
            "sort_quantiles": True,
            "quantile_weight": "pred",
        },
        source="Shen et al. 2023; xmu-rl-3dv/RiskQ@5d7bcc1 RiskQ.yaml (qrdqn_rnn agent, riskq mixer)",
        deviations=("quantile Huber weighting by the predicted fraction (released code: the target's)",),
    )
)
