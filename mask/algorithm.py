"""MASK: Multi-Agent Semantic K-Scheduling (Aydin & Ceran), the paper this repository reproduces.

MASK = QMIX-style CTDE + a distributional IQN head with CVaR (from RiskQ) + MASIA's self-supervised attention
aggregator + A-SIG top-K scheduling (new). The paper gives no hyperparameters; where it is silent we take
MASIA's (encoder, optimiser, cadence) and RiskQ's (quantile counts, TD(lambda)) values and say so:

- scheduling: learned scorer (2-layer MLP on o_i), central top-K arbiter, sigmoid straight-through estimator
  (bounded gradients that do not scale with the raw score; `ste=identity|gumbel` selectable);
- encoder: MASIA's ObAttnAE over the gated observations b_i * o_i (ids kept, no key mask: the paper's
  O_filt = {b_i o_i}) with the gate bit b_i appended to each slot (`silence=flag`: without it a silent agent
  reads as one whose observation is zero, on Hallway Group an agent at the goal; `silence=zero` is the paper's
  form); L_repr as MASIA trains it, weighted so that its gradient on the shared encoder and scorer is no larger
  than L_RL's (`repr_balance=grad_ratio`, lambda_repr = 1 the cap; the quantile Huber loss's bounded gradient
  was 1-3% of L_repr's at a fixed weight of 1; `repr_balance=fixed` is the paper's fixed lambda):
  L_AE + lambda_pred L_pred (projection/predictor against the target encoder, k = 0..H) + the reward prediction
  term (lambda_rew = 1). `lambda_rew=0` drops only the reward
  term; the paper's literal latent-space form is `repr_loss=paper` (algorithm `mask_paper`);
- head: IQN, 32 online / 32 target quantile fractions per sample shared by all agents, 32-point CVaR quadrature;
- mixer: monotonic distributional mixer with k_i(s) >= 0 independent of tau (the paper writes k_i(tau, s, omega);
  tau-dependent weights break the agreement of per-agent and joint CVaR argmaxes, spec algorithms.md 2.3;
  `mixer_tau_conditioned=true` gives the paper's literal form);
- risk: CVaR(alpha = 0.25) (the paper does not state alpha; Optuna study `studies/study_alpha.toml` searches it);
- learner: risk-sensitive double-Q (argmax of CVaR on the online network), TD(lambda = 0.6) as RiskQ, quantile
  Huber loss weighted by the predicted fraction, Adam 5e-4 (MASIA), target update every 200 updates;
- MACF only: rewards standardised by running statistics (EPyMARL's `standardise_rewards`, as our QMIX and
  MASIA) and L_repr's reward term trained on those rewards (`rew_pred_target=rl`): raw, MACF's returns of tens of
  thousands per episode make the reward term most of L_repr and push the greedy policy to drive away.

Every difference from the paper's own text is listed in ``deviations`` (what `mask algorithms` prints); the
paper's literal equations are the registered variant ``mask_paper`` (one-step target, target-network argmax,
latent-space L_pred without the k = 0 and reward terms, a fixed lambda_repr, zero-filled silence), measured against the default in
``studies/ablation_mask_losses.toml``.
"""

from mask.registry import AlgorithmSpec, register

SPEC = register(
    AlgorithmSpec(
        name="mask",
        channel="asig",
        encoder=True,
        head="iqn",
        mixer="mask",
        risk="cvar",
        risk_param=0.25,
        uses_k=True,
        defaults={
            "optimizer": "adam",
            "lr": 5e-4,
            "td_lambda": 0.6,
            "double_q": True,
            "repr_loss": "masia",
            "standardise_rewards": False,
            "epsilon_anneal_steps": 50_000,
            "target_update_unit": "updates",
            "obs_last_action": False,
            "ste": "sigmoid",
            "repr_balance": "grad_ratio",
            "silence": "flag",
        },
        env_defaults={
            "macf": {
                "epsilon_anneal_steps": 100_000,
                # MACF's returns reach tens of thousands per episode: rewards standardised as EPyMARL does (our
                # QMIX and MASIA do; RiskQ's code does not), and L_repr's reward term predicts those rewards
                "standardise_rewards": True,
                "rew_pred_target": "rl",
                # the loss balance is Hallway Group's fix: with the value scale, MACF learns better at the fixed
                # weight (the MACF ladder: "value scale + silence flag" against "all fixes", deviations below)
                "repr_balance": "fixed",
            }
        },
        source="Aydin & Ceran, MASK (this paper); parts from MASIA (chenf-ai/MASIA@0106fea) and RiskQ "
        "(xmu-rl-3dv/RiskQ@5d7bcc1)",
        deviations=(
            (
                "hyperparameters not given by the paper are MASIA's (encoder, Adam 5e-4, cadence) and RiskQ's "
                "(32 quantiles, TD(lambda=0.6))"
            ),
            (
                "RL target: RiskQ's distributional TD(lambda = 0.6) lambda-returns (paper: the one-step target y = r + "
                "gamma theta_tot'); `td_lambda=0` or algo mask_paper for the paper's form"
            ),
            (
                "RL target: risk-sensitive double-Q, the CVaR argmax taken on the online network as RiskQ does (paper: on "
                "the target network, 'the prime notation denotes the target network'); `double_q=false` or mask_paper"
            ),
            (
                "L_pred: MASIA's form, projection P and predictor Q_h against the target encoder's projection, summed over "
                "k = 0..H (paper: ||L_xi(zhat, A) - z||^2 in latent space, k = 1..H); `repr_loss=paper` or mask_paper"
            ),
            (
                "L_repr includes MASIA's reward-prediction term L_rew (lambda_rew = 1; the paper has L_AE + lambda_pred "
                "L_pred only); `repr_loss=paper` drops it"
            ),
            (
                "mixer weights k_i(s) do not depend on tau by default (paper: k_i(tau, s, omega)); "
                "`mixer_tau_conditioned=true`"
            ),
            "mixer adds a state bias c(s) (paper: sum_i k_i theta_i only)",
            (
                "exactly K agents transmit: ties in the arbiter's ranking go to the lower index (paper: "
                "b_i = 1[c_i >= Rank_K(c)], which grants more than K on ties)"
            ),
            "CVaR alpha = 0.25 by default (not stated in the paper)",
            (
                "L_repr's weight is balanced against L_RL's gradient on the shared encoder and A-SIG scorer "
                "(repr_balance = grad_ratio: w = min(lambda_repr, |g_RL| / |g_repr|), running norms, lambda_repr = 1 "
                "its cap; the paper: a fixed lambda of unstated value), on Hallway Group; MACF keeps the fixed "
                "weight lambda_repr = 1 (below). Evidence, with the silence flag below "
                "(reports/short/ablation_mask_components.md, Hallway Group K=4, 5 seeds): a group-win of 1.9 "
                "reached on 4 seeds against 3 of MASK as it was, mean over training 1.20 against 1.03; each fix "
                "alone on 1 of 3; `repr_balance=fixed` or mask_paper"
            ),
            (
                "a silent agent's encoder slot carries its gate bit b_i beside b_i o_i (silence = flag; the paper's "
                "O_filt = {b_i o_i} zero-fills it, so silence reads as an agent whose observation is zero). "
                "Evidence: the component ladder; `silence=zero` or mask_paper"
            ),
            (
                "MACF: rewards standardised by their running statistics (EPyMARL's standardise_rewards, as our QMIX "
                "and MASIA) and L_repr's reward term trained on those rewards (rew_pred_target = rl); the paper names "
                "no reward scale; with the silence flag and the fixed weight of L_repr (repr_balance = fixed: the "
                "loss balance is not MACF's default). Evidence (reports/short/ablation_mask_components_macf.md, "
                "K=1, 3 seeds each): MASK as it was, mean test return over training -10508 and 50.4 crashes per "
                "episode at the end; the value scale with the flag -1741 and 0.1 ('no separation' against the value scale alone: lower return, fewer crashes); with the flag and the balance "
                "-1729 and 1.8; the value scale alone (zero-fill) -940 and 0.5. "
                "`standardise_rewards=false rew_pred_target=raw`, `repr_balance=grad_ratio`"
            ),
        ),
    )
)

# The paper's literal equations (Section III): one-step target with the argmax on the target network, and
# L_repr = L_AE + lambda_pred * latent-space L_pred (k = 1..H, no reward term). Declared so that the default's
# deviations above are measured (studies/ablation_mask_losses.toml), not tuned.
PAPER_SPEC = register(
    AlgorithmSpec(
        name="mask_paper",
        channel=SPEC.channel,
        encoder=SPEC.encoder,
        head=SPEC.head,
        mixer=SPEC.mixer,
        risk=SPEC.risk,
        risk_param=SPEC.risk_param,
        uses_k=True,
        defaults={
            **SPEC.defaults,
            "td_lambda": 0.0,
            "double_q": False,
            "repr_loss": "paper",
            "repr_balance": "fixed",  # L_total = L_RL + lambda L_repr with one fixed lambda
            "silence": "zero",  # O_filt = {b_i o_i}
        },
        env_defaults=SPEC.env_defaults,
        source="Aydin & Ceran, MASK, Section III equations taken literally",
        deviations=(
            "hyperparameters not given by the paper are MASK's defaults (MASIA's and RiskQ's values)",
            "mixer weights k_i(s) independent of tau, plus a state bias c(s), as the default MASK",
            "exactly K agents transmit (ties to the lower index)",
            (
                "L_pred's target latent is the online encoder's z with the gradient stopped (the paper names no target "
                "encoder there)"
            ),
        ),
    )
)
