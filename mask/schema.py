"""The tracking schema: every tag and metric name a run writes to MLflow, in one place.

Producers (the trainer) and consumers (sweeps, studies, `make figures`) import these names instead of
spelling strings, so a rename cannot silently break a figure. Metrics are logged with
``step = environment steps`` (t_env).
"""

from __future__ import annotations

# ---- tags (all values are strings in MLflow) ---------------------------------------------------------
TAG_ALGO = "mask.algo"  # registry name: "mask", "qmix", "riskq", "masia", "random_k"
TAG_ENV = "mask.env"  # "hallway_group", "hallway", "macf", or a user env name
TAG_K = "mask.k"  # channel access constraint K (int as string; "n/a" for channels without K)
TAG_N_AGENTS = "mask.n_agents"
TAG_SEED = "mask.seed"
TAG_ERASURE = "mask.erasure_p"  # probability that a score reaches the arbiter (1 = perfect channel)
TAG_PROFILE = "mask.budget"  # the run's profile (mask.profiles: "paper", "short", "quick", ..., or "custom")
TAG_RUN_KEY = "mask.run_key"  # hash of the resolved config: identifies a run across restarts
TAG_RESULTS_VERSION = "mask.results_version"  # mask.versions.results_version of the run's config (in its key)
TAG_COMPONENTS = "mask.components"  # the components its results version is read from (mask.versions)
TAG_NUMERICS = "mask.numerics"  # mask.versions.NUMERICS of the code that made it ("1+2": resumed)
TAG_EXPERIMENT = "mask.experiment"  # declared experiment name (e.g. "fig2"), "" for ad-hoc runs
TAG_SERIES = "mask.series"  # the curve a run belongs to in its declared experiment, e.g. "MASK (K=4)"
TAG_GIT_COMMIT = "mask.git_commit"
TAG_COPIED_FROM = (
    "mask.copied_from"  # a run copied from an identical run (same run key) of another experiment
)
TAG_VERSIONS_PREFIX = "mask.version."  # + package name, e.g. "mask.version.torch"
TAG_EVAL_OF = "mask.eval_of"  # on an evaluation run (`mask eval`): the training run it evaluated
TAG_PRUNED = "mask.pruned"  # the reason, on the runs of a trial Optuna pruned
TAG_STOPPED_AT = "mask.stopped_at"  # t_env at which the driver stopped the run (a pruned trial's seeds)
TAG_FAILURE = "mask.failure_reason"  # set when a run is marked FAILED (e.g. NaN loss)
TAG_STUDY = "mask.study"  # Optuna study name (parent and child runs)
TAG_TRIAL = "mask.trial"  # Optuna trial number (child runs)
TAG_ROLE = "mask.role"  # "run" | "study_parent" | "trial"

# ---- metrics -----------------------------------------------------------------------------------------
# Greedy evaluation every test_interval environment steps over test_episodes episodes (the paper's protocol:
# the environment's Facts): "<name>_mean" and "<name>_std" over the evaluation episodes.
TEST_PREFIX = "test/"


def test_mean(name: str) -> str:
    """The test metric of an environment's per-episode metric (``win_group`` -> ``test/win_group_mean``)."""
    return f"{TEST_PREFIX}{name}_mean"


def test_std(name: str) -> str:
    """The standard deviation over the test episodes of an environment's per-episode metric."""
    return f"{TEST_PREFIX}{name}_std"


def episode_metric(metric: str) -> str | None:
    """The environment's per-episode metric of a test mean (``test/win_group_mean`` -> ``win_group``), or None."""
    if metric.startswith(TEST_PREFIX) and metric.endswith("_mean"):
        return metric[len(TEST_PREFIX) : -len("_mean")]
    return None


M_TEST_WIN_GROUP = "test/win_group_mean"  # groups that succeeded, 0..G (Hallway Group)
M_TEST_BATTLE_WON = "test/battle_won_mean"  # fraction of episodes won outright
M_TEST_RETURN = "test/return_mean"
M_TEST_CRASHES = "test/crashes_mean"  # MACF crashes per episode
M_TEST_SCHEDULED_RATE = "test/scheduled_rate"  # fraction of agent-steps granted by the arbiter
M_TEST_COMM_RATE = "test/comm_rate"  # fraction of agent-steps that actually transmitted (post-erasure)
# How informative the schedule was, over the test episodes' contested steps (mask.traces.grant_counts; only
# where the environment defines useful agents, Hallway Group): the share of the granted slots that went to
# useful agents, its chance level (what K agents drawn at random would get), and the number of contested steps
M_TEST_USEFUL_SHARE = "test/useful_grant_share"
M_TEST_USEFUL_CHANCE = "test/useful_grant_chance"
M_TEST_CONTESTED_STEPS = "test/contested_steps"

# Training-side metrics (logged every log_interval environment steps). Every value the learner's update returns
# is logged as train_metric(<its name>), the interval's mean over the updates ("train/loss_rl", "train/loss_repr",
# "train/grad_norm", ..., and "train/scheduled_rate", the arbiter's grant rate over the replayed steps); wall-clock
# timings are "perf/..." (not a function of the config and seed).
TRAIN_PREFIX = "train/"
M_TRAIN_RETURN = "train/return_mean"
M_SCHEDULED_RATE = "comm/scheduled_rate"
M_COMM_RATE = "comm/comm_rate"
M_LOSS = "train/loss"
M_EPSILON = "train/epsilon"
M_ENV_STEPS_PER_S = "perf/env_steps_per_s"
M_UPDATES_PER_S = "perf/updates_per_s"
M_COLLECT_S = "perf/collect_s"  # seconds spent collecting in the log interval
M_UPDATE_S = "perf/update_s"  # seconds spent in gradient steps in the log interval
M_EPISODES = "train/episodes"
M_UPDATES = "train/updates"


def train_metric(name: str) -> str:
    """The metric name of a value of the learner's update (``loss_rl`` -> ``train/loss_rl``)."""
    return TRAIN_PREFIX + name


# Experiment (MLflow experiment name) used by `mask train` when none is given.
DEFAULT_EXPERIMENT = "adhoc"
