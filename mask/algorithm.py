"""MASK: Multi-Agent Semantic K-Scheduling (Aydin & Ceran), the paper this repository reproduces.

MASK = QMIX-style CTDE + a distributional IQN head with CVaR (from RiskQ) + MASIA's self-supervised attention
aggregator + A-SIG top-K scheduling (new). The paper gives no hyperparameters; where it is silent we take
MASIA's (encoder, optimiser, cadence) and RiskQ's (quantile counts, TD(lambda)) values and say so:

- scheduling: learned scorer (2-layer MLP on o_i), central top-K arbiter, sigmoid straight-through estimator
  (bounded gradients that do not scale with the raw score; `ste=identity|gumbel` selectable);
- encoder: MASIA's ObAttnAE over the gated observations b_i * o_i (ids kept, no key mask: the paper's
  O_filt = {b_i o_i}); L_repr = L_AE + lambda_pred L_pred, plus MASIA's reward prediction term (lambda_rew=1,
  as MASIA; set lambda_rew=0 for the paper's two-term L_repr);
- head: IQN, 32 online / 32 target quantile fractions per sample shared by all agents, 32-point CVaR quadrature;
- mixer: monotonic distributional mixer with k_i(s) >= 0 independent of tau (the paper writes k_i(tau, s, omega);
  tau-dependent weights break the agreement of per-agent and joint CVaR argmaxes, spec algorithms.md 2.3;
  `mixer_tau_conditioned=true` gives the paper's literal form);
- risk: CVaR(alpha = 0.25) (the paper does not state alpha; Optuna study `studies/study_alpha.toml` searches it);
- learner: risk-sensitive double-Q (argmax of CVaR on the online network), TD(lambda = 0.6) as RiskQ, quantile
  Huber loss weighted by the predicted fraction, Adam 5e-4 (MASIA), target update every 200 updates.
"""

from mask.registry import AlgorithmSpec, register

SPEC = register(AlgorithmSpec(
    name="mask",
    channel="asig",
    encoder=True,
    head="iqn",
    mixer="mask",
    risk="cvar",
    risk_param=0.25,
    uses_k=True,
    defaults={
        "optimizer": "adam", "lr": 5e-4, "td_lambda": 0.6, "standardise_rewards": False,
        "epsilon_anneal_steps": 50_000, "target_update_unit": "updates", "obs_last_action": False,
        "ste": "sigmoid",
    },
    env_defaults={"macf": {"epsilon_anneal_steps": 100_000}},
    source="Aydin & Ceran, MASK (this paper); parts from MASIA (chenf-ai/MASIA@0106fea) and RiskQ "
           "(xmu-rl-3dv/RiskQ@5d7bcc1)",
    deviations=(
        "hyperparameters not given by the paper are MASIA's (encoder, Adam 5e-4, cadence) and RiskQ's "
        "(32 quantiles, TD(lambda=0.6))",
        "mixer weights k_i(s) do not depend on tau by default (paper: k_i(tau, s, omega)); see module doc",
        "CVaR alpha = 0.25 by default (not stated in the paper)",
    ),
))
