"""The typed, validated run configuration.

One flat dataclass, `RunConfig`, holds every setting of a run. Its values are resolved in layers, each
overriding the one before:

1. the field defaults below (the shared EPyMARL/pymarl values, ``docs/ALGORITHMS.md`` section 1.5);
2. the environment's paper protocol (its ``mask.envs.Facts``: training steps, test episodes);
3. the algorithm's declaration (``mask.registry``): which part fills each slot and its own hyperparameters;
4. the profile (``studies/profiles.toml``, ``mask.profiles``: ``quick``, ``short``, ``paper``, ...);
5. the user's overrides (``--set key=value``, CLI flags, experiment files).

Every key is checked: an unknown key (with the closest known one suggested), a value of the wrong type or an
impossible value raises `ConfigError` before anything runs. The run key is a hash of the resolved config
minus the settings that cannot change the numbers (logging and checkpoint cadence, tracking location), plus
its results version (`mask.versions`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import hashlib
import inspect
import io
import json
import math
import tokenize
from dataclasses import dataclass, field, fields
from typing import Any, get_type_hints

from mask import envs, profiles, registry, versions


class ConfigError(ValueError):
    """A configuration that cannot run: the message names the key and the problem."""


# The allowed values of the keys that name a part are the keys of that slot's registry, beside the parts
# (`choices()`): CHANNELS (mask/parts/channel.py), HEADS (heads.py), MIXERS (mixers.py), RISKS (risk.py),
# REPR_LOSSES (encoder.py), OPTIMIZERS (optim.py), BUFFERS (buffer.py). Which parts go together is declared by the parts too
# (a mixer's `accepts_heads`, a head's `distributional`, a channel's `needs_encoder`): `validate` reads it.


# Keys that do not change a run's numbers: excluded from the run key so that they can be changed on resume.
NON_RESULT_KEYS = frozenset({"log_interval", "checkpoint_interval"})

# The results version of a run enters its run key: `mask.versions` holds it, per component of the config (a
# change to MASK's parts does not make QMIX's runs stale), with the rule and its history.

# Keys added to RunConfig after results version 2 (`versions.BASE`), with the value under which a run computes
# what it computed before the key existed. At that value a key stays out of the run key (`run_key`): a new option is not a new
# experiment for the runs that do not use it. A new default of an algorithm (a value other than this one) does
# change that algorithm's run keys, and only its.
ADDED_KEYS: dict[str, Any] = {
    "silence": "zero",
    "repr_balance": "fixed",
    "repr_grad_ratio": 1.0,
    "grad_share_interval": 50,
    "rew_pred_target": "raw",
    "ste_scale": "absolute",
    "buffer": "uniform",
}


@dataclass
class RunConfig:
    """Every setting of one run. Field comments are the documentation `mask train --help` prints."""

    # -- identity ------------------------------------------------------------------------------------
    algo: str = "mask"  # registered algorithm (mask.registry)
    env: str = "hallway_group"  # environment (mask.envs, or one registered with mask.envs.register)
    env_params: dict = field(default_factory=dict)  # environment parameters (set with env.<name>=value)
    seed: int = 1  # seeds the environment, the networks, exploration and the channel noise
    profile: str = profiles.NO_PROFILE  # the profile of studies/profiles.toml the run is resolved under
    # -- budget and protocol -------------------------------------------------------------------------
    t_max: int = 2_050_000  # environment steps of training (default: the environment's paper budget)
    test_interval: int = 10_000  # environment steps between greedy evaluations
    test_episodes: int = 0  # evaluation episodes (0 = the environment's paper protocol)
    log_interval: int = 10_000  # environment steps between training-metric logs
    checkpoint_interval: int = 50_000  # environment steps between checkpoints (and one at the end)
    # -- collection ----------------------------------------------------------------------------------
    num_envs: int = 1  # B parallel environment copies (1 = the original cadence)
    updates_per_collect: int = 1  # gradient steps each time B episodes have been completed
    buffer: str = "uniform"  # replay buffer (mask.parts.buffer.BUFFERS)
    buffer_size: int = 5000  # replay capacity in episodes (FIFO)
    batch_size: int = 32  # episodes per gradient step
    # -- exploration ---------------------------------------------------------------------------------
    epsilon_start: float = 1.0  # exploration rate at step 0 (epsilon-greedy)
    epsilon_end: float = 0.05  # exploration rate after epsilon_anneal_steps
    epsilon_anneal_steps: int = 50_000  # linear decay over this many environment steps
    # -- optimisation --------------------------------------------------------------------------------
    optimizer: str = "adam"  # optimiser (mask.parts.optim.OPTIMIZERS)
    lr: float = 5e-4  # learning rate
    rmsprop_alpha: float = 0.99  # RMSprop smoothing constant (optimizer=rmsprop only)
    optim_eps: float = 1e-5  # RMSprop eps (pymarl); Adam always uses torch's default 1e-8 (EPyMARL, MASIA)
    gamma: float = 0.99  # discount factor
    grad_clip: float = 10.0  # global L2 norm
    td_lambda: float = 0.0  # 0 = one-step targets; RiskQ uses 0.6 (pymarl2 TD(lambda))
    double_q: bool = True  # the (risk-sensitive) argmax is taken on the online network
    target_update_interval: int = 200  # copy the online networks to the targets every this many units
    target_update_unit: str = "updates"  # unit of target_update_interval (pymarl: episodes, EPyMARL: updates)
    standardise_rewards: bool = False  # EPyMARL running reward standardisation (MASIA, QMIX)
    bootstrap_on_truncation: bool = False  # the originals treat a time-out as terminal (no bootstrap)
    # -- agent network -------------------------------------------------------------------------------
    hidden_dim: int = 64  # GRU hidden size
    obs_agent_id: bool = True  # append the agent's one-hot id to its network input
    obs_last_action: bool = False  # append the agent's previous action (one-hot, zeros at t=0) to its input
    # -- channel (who transmits) ---------------------------------------------------------------------
    channel: str = "asig"  # who transmits (mask.parts.channel.CHANNELS)
    k: int = -1  # channel access constraint K (0..N); -1 = N (everybody may transmit)
    erasure_p: float = 1.0  # probability that a score reaches the arbiter (1 = perfect channel)
    ste: str = "sigmoid"  # straight-through variant of the A-SIG gate (mask.parts.channel.STE_KINDS)
    ste_temperature: float = 1.0  # temperature of the straight-through surrogate (> 0)
    ste_scale: str = "absolute"  # sigmoid surrogate's scale: absolute (temperature in score units) | spread
    scorer_hidden: int = 64  # hidden size of the A-SIG score network
    # -- encoder and representation loss -------------------------------------------------------------
    encoder: bool = True  # MASIA attention aggregator over the (gated) observations
    mask_ids: bool = False  # also gate the agent-id one-hot of silent agents
    silence: str = (
        "zero"  # a silent agent's encoder slot: zero (paper, b_i o_i) or flag (b_i o_i and the bit b_i)
    )
    key_mask: bool = False  # remove silent agents from the attention keys (MASIA has no key mask)
    state_repre_dim: int = 8  # per-agent latent size; z has N * state_repre_dim entries
    lambda_repr: float = 1.0  # weight of L_repr in L_total (repr_balance=grad_ratio: its upper bound)
    repr_balance: str = (
        "fixed"  # fixed: L_repr weighted lambda_repr | grad_ratio: weight set from gradient norms
    )
    repr_grad_ratio: float = (
        1.0  # grad_ratio: target |lambda grad L_repr| / |grad L_RL| on the encoder and scorer
    )
    grad_share_interval: int = (
        50  # updates between measurements of each loss's gradient on the shared modules
    )
    lambda_pred: float = 1.0  # weight of the multi-step latent prediction in L_repr
    lambda_rew: float = 1.0  # weight of MASIA's reward prediction in L_repr (0 = paper's L_repr only)
    pred_len: int = 2  # prediction horizon H
    rew_pred_target: str = (
        "raw"  # reward prediction target: raw rewards (MASIA) or rl (those the RL loss sees)
    )
    repr_loss: str = "masia"  # representation loss (mask.parts.encoder.REPR_LOSSES)
    # -- per-agent head ------------------------------------------------------------------------------
    head: str = "iqn"  # per-agent output head (mask.parts.heads.HEADS)
    n_quantiles: int = 32  # quantiles of the online network per sample
    n_target_quantiles: int = 32  # quantiles of the target network per sample
    n_approx_quantiles: int = 32  # quadrature points of the risk value (action selection)
    quantile_weight: str = (
        "pred"  # quantile Huber weighting: pred (standard QR/IQN) or target (RiskQ as released)
    )
    tau_sample: str = (
        "episode"  # IQN fractions drawn per replayed episode (shared over its steps) or per step
    )
    sort_quantiles: bool = True  # QR head: sort the quantile outputs (RiskQ)
    # -- mixer ---------------------------------------------------------------------------------------
    mixer: str = "mask"  # mixing network (mask.parts.mixers.MIXERS)
    mixer_tau_conditioned: bool = False  # MASK mixer: weights k_i(tau, s) instead of k_i(s)
    mixing_embed_dim: int = 32  # hidden size of the mixing network
    hypernet_embed: int = 64  # hidden size of the hypernetworks that produce the mixer's weights
    # -- risk ----------------------------------------------------------------------------------------
    risk: str = "cvar"  # risk measure the agents act on (mask.parts.risk.RISKS)
    risk_param: float = 0.25  # CVaR alpha in (0, 1], Wang eta (> 0 risk-averse), CPW eta
    # -- runtime -------------------------------------------------------------------------------------
    torch_threads: int = 1  # torch intra-op threads (results are reproducible for a fixed value)
    debug_nan_at_step: int = 0  # fault injection: a NaN loss at this env step (0 = off), for tests

    # ------------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def n_agents(self) -> int:
        return envs.spec(self.env, **self.env_params).n_agents

    @property
    def k_effective(self) -> int:
        """K with -1 resolved to N."""
        return self.n_agents if self.k < 0 else self.k


_FIELDS = {f.name: f for f in fields(RunConfig)}
_TYPES = get_type_hints(RunConfig)


def choices() -> dict[str, tuple[str, ...]]:
    """The allowed values of every enumerated key. A key that names a part takes the names of its slot's
    registry, beside the parts (imported here, not at module import: they import torch)."""
    from mask.parts.buffer import BUFFERS
    from mask.parts.channel import CHANNELS, STE_KINDS, STE_SCALES
    from mask.parts.encoder import REPR_LOSSES
    from mask.parts.heads import HEADS
    from mask.parts.losses import QUANTILE_WEIGHTS
    from mask.parts.mixers import MIXERS
    from mask.parts.optim import OPTIMIZERS
    from mask.parts.risk import RISKS

    return {
        "algo": registry.names(),
        "env": envs.names(),
        "channel": tuple(CHANNELS),
        "ste": STE_KINDS,
        "head": tuple(HEADS),
        "mixer": tuple(MIXERS),
        "risk": tuple(RISKS),
        "repr_loss": tuple(REPR_LOSSES),
        "optimizer": tuple(OPTIMIZERS),
        "buffer": tuple(BUFFERS),
        "quantile_weight": QUANTILE_WEIGHTS,
        "tau_sample": ("episode", "step"),
        "silence": ("zero", "flag"),
        "repr_balance": ("fixed", "grad_ratio"),
        "rew_pred_target": ("raw", "rl"),
        "ste_scale": STE_SCALES,
        "target_update_unit": ("updates", "episodes"),
    }


def field_docs() -> dict[str, str]:
    """The comment on each field's line of `RunConfig`, for `mask train --help` (every field has one:
    tests/test_cli.py checks it), followed by the allowed values of an enumerated key (`choices()`)."""
    docs: dict[str, str] = {}
    source = inspect.getsource(RunConfig)
    tokens = list(tokenize.generate_tokens(io.StringIO(source).readline))
    current = None  # the field whose logical line is being read: its comment may sit on a continuation line
    for i, tok in enumerate(tokens[:-1]):
        if (  # `name :` at the start of a logical line is a field
            tok.type == tokenize.NAME
            and tok.string in _FIELDS
            and tokens[i + 1].string == ":"
            and (
                i == 0
                or tokens[i - 1].type
                in (tokenize.INDENT, tokenize.NEWLINE, tokenize.DEDENT, tokenize.COMMENT, tokenize.NL)
            )
        ):
            current = tok.string
        elif tok.type == tokenize.COMMENT and current is not None and current not in docs:
            docs[current] = tok.string.lstrip("#").strip()
        elif tok.type == tokenize.NEWLINE:
            current = None
    allowed = choices()
    return {
        name: docs.get(name, "") + (f": {' | '.join(allowed[name])}" if name in allowed else "")
        for name in _FIELDS
    }


def _coerce(key: str, value: Any, typ: type) -> Any:
    """Convert `value` (possibly a CLI string) to `typ`, or raise ConfigError naming the key."""
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
            return False
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        raise ConfigError(f"config key '{key}' expects true/false, got {value!r}")
    if typ is int:
        if isinstance(value, bool):
            raise ConfigError(f"config key '{key}' expects an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                f = float(value.replace("_", ""))
            except ValueError:
                f = math.nan
            if math.isfinite(f) and f.is_integer():
                return int(f)
        raise ConfigError(f"config key '{key}' expects an integer, got {value!r}")
    if typ is float:
        if isinstance(value, bool):
            raise ConfigError(f"config key '{key}' expects a number, got {value!r}")
        number = None
        if isinstance(value, (int, float)):
            number = float(value)
        elif isinstance(value, str):
            with contextlib.suppress(ValueError):
                number = float(value)
        if number is None:
            raise ConfigError(f"config key '{key}' expects a number, got {value!r}")
        if not math.isfinite(number):  # inf and nan pass every comparison a range check makes, or none
            raise ConfigError(f"config key '{key}' expects a finite number, got {value!r}")
        return number
    if typ is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"config key '{key}' expects a string, got {value!r}")
    if typ is dict:
        if isinstance(value, dict):
            return dict(value)
        raise ConfigError(f"config key '{key}' expects a table of parameters, got {value!r}")
    raise AssertionError(typ)


def _parse_literal(text: str) -> Any:
    """A CLI value: JSON if it parses (numbers, lists, true/false), else the string itself."""
    try:
        return json.loads(text)
    except (json.JSONDecodeError, ValueError):
        low = text.lower()
        if low in ("true", "false"):
            return low == "true"
        return text


def parse_set(items: list[str]) -> dict[str, Any]:
    """Turn ``["lr=1e-3", "env.lengths=[3,3]"]`` into an overrides dict (values still unvalidated)."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        key, text = item.split("=", 1)
        out[key.strip()] = _parse_literal(text.strip())
    return out


def _unknown_key(key: str) -> ConfigError:
    close = difflib.get_close_matches(key, list(_FIELDS), n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return ConfigError(f"unknown config key '{key}'{hint}; `mask train --help` lists every key")


def _apply(values: dict[str, Any], overrides: dict[str, Any], source: str) -> None:
    for key, value in overrides.items():
        if key.startswith("env."):
            params = dict(values.get("env_params", {}))
            params[key[4:]] = value
            values["env_params"] = params
            continue
        if key not in _FIELDS:
            err = _unknown_key(key)
            raise ConfigError(f"{err} [{source}]") if source != "overrides" else err
        if key == "env_params":
            params = dict(values.get("env_params", {}))
            params.update(_coerce(key, value, dict))
            values["env_params"] = params
            continue
        values[key] = _coerce(key, value, _TYPES[key])


def resolve(overrides: dict[str, Any] | None = None) -> RunConfig:
    """Resolve the layered config (see module doc) and validate it. Raises ConfigError."""
    overrides = dict(overrides or {})
    for key in overrides:  # fail on a typo before anything else
        if not key.startswith("env.") and key not in _FIELDS:
            raise _unknown_key(key)
    values: dict[str, Any] = {f.name: getattr(RunConfig(), f.name) for f in fields(RunConfig)}
    _apply(values, {k: v for k, v in overrides.items() if k in ("algo", "env", "profile")}, "overrides")

    env_name = values["env"]
    if env_name not in envs.names():
        raise ConfigError(
            f"unknown environment '{env_name}'; known: {', '.join(envs.names())} "
            f"(register your own with mask.envs.register)"
        )
    facts = envs.facts(env_name)
    values["t_max"] = facts.paper_t_max or values["t_max"]
    try:
        spec = registry.get(values["algo"])
    except KeyError as exc:
        raise ConfigError(str(exc.args[0])) from None
    _apply(values, spec.slots(), f"algorithm '{spec.name}'")
    _apply(values, spec.defaults, f"algorithm '{spec.name}' defaults")
    env_defaults = spec.env_defaults.get(env_name, {})
    _apply(values, env_defaults, f"algorithm '{spec.name}' defaults for {env_name}")
    profile = profiles.get(values["profile"])  # None: no profile, or one only an experiment file declares
    table = profile.config_for_env(env_name) if profile is not None else None
    if table is not None:
        _apply(values, table, f"profile '{profile.name}'")
    _apply(values, overrides, "overrides")
    if values["test_episodes"] == 0:
        values["test_episodes"] = facts.test_episodes
    cfg = RunConfig(**values)
    validate(cfg)
    return cfg


def _choice(cfg: RunConfig, key: str, options: tuple[str, ...]) -> None:
    value = getattr(cfg, key)
    if value not in options:
        raise ConfigError(f"config key '{key}' must be one of {', '.join(options)}, got {value!r}")


def _all_finite(value: Any) -> bool:
    """False if ``value`` is, or holds (lists, tables), a float that is infinite or NaN."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, (list, tuple)):
        return all(_all_finite(v) for v in value)
    if isinstance(value, dict):
        return all(_all_finite(v) for v in value.values())
    return True


def validate(cfg: RunConfig) -> None:
    """Reject impossible settings, naming the key."""
    if cfg.algo not in registry.names():
        raise ConfigError(f"unknown algorithm '{cfg.algo}'; registered: {', '.join(registry.names())}")
    for name, typ in _TYPES.items():  # a RunConfig built directly, not through resolve()
        if typ is float and not _all_finite(getattr(cfg, name)):
            raise ConfigError(f"config key '{name}' expects a finite number, got {getattr(cfg, name)!r}")
    for name, value in cfg.env_params.items():
        if not _all_finite(value):
            raise ConfigError(f"environment parameter 'env.{name}' must be finite, got {value!r}")
    try:
        spec = envs.spec(cfg.env, **cfg.env_params)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"bad environment parameters for '{cfg.env}': {exc}") from None
    for key, options in choices().items():
        if key not in ("algo", "env"):  # checked above, with their own messages
            _choice(cfg, key, options)
    n = spec.n_agents
    if not (cfg.k == -1 or 0 <= cfg.k <= n):
        raise ConfigError(f"config key 'k' must be in 0..N = 0..{n} for {cfg.env} (or -1 for N), got {cfg.k}")
    if not 0.0 <= cfg.erasure_p <= 1.0:
        raise ConfigError(f"config key 'erasure_p' is a probability in [0, 1], got {cfg.erasure_p}")
    _check_parts(cfg)
    positive_ints = (
        "t_max",
        "test_interval",
        "test_episodes",
        "log_interval",
        "checkpoint_interval",
        "num_envs",
        "updates_per_collect",
        "buffer_size",
        "batch_size",
        "epsilon_anneal_steps",
        "target_update_interval",
        "hidden_dim",
        "state_repre_dim",
        "n_quantiles",
        "n_target_quantiles",
        "n_approx_quantiles",
        "mixing_embed_dim",
        "hypernet_embed",
        "torch_threads",
        "scorer_hidden",
        "grad_share_interval",
    )
    for key in positive_ints:
        if getattr(cfg, key) < 1:
            raise ConfigError(f"config key '{key}' must be >= 1, got {getattr(cfg, key)}")
    if cfg.batch_size > cfg.buffer_size:
        raise ConfigError(f"batch_size ({cfg.batch_size}) cannot exceed buffer_size ({cfg.buffer_size})")
    if cfg.pred_len < 0 or cfg.debug_nan_at_step < 0:
        raise ConfigError("config keys 'pred_len' and 'debug_nan_at_step' must be >= 0")
    for key in ("lr", "ste_temperature"):
        if not getattr(cfg, key) > 0:
            raise ConfigError(f"config key '{key}' must be > 0, got {getattr(cfg, key)}")
    for key in ("gamma", "td_lambda", "epsilon_start", "epsilon_end"):
        if not 0.0 <= getattr(cfg, key) <= 1.0:
            raise ConfigError(f"config key '{key}' must lie in [0, 1], got {getattr(cfg, key)}")
    if cfg.head == "iqn" and cfg.tau_sample == "step" and cfg.td_lambda > 0:
        raise ConfigError(
            "tau_sample='step' draws new quantile fractions at every step, so TD(lambda) returns would mix "
            f"quantiles of different fractions across steps: use tau_sample='episode' or td_lambda=0 "
            f"(got td_lambda={cfg.td_lambda})"
        )
    if not (cfg.repr_grad_ratio > 0 and math.isfinite(cfg.repr_grad_ratio)):
        raise ConfigError(
            f"config key 'repr_grad_ratio' must be a finite number > 0, got {cfg.repr_grad_ratio}"
        )
    for key in ("lambda_repr", "lambda_pred", "lambda_rew", "grad_clip"):
        if getattr(cfg, key) < 0 or not math.isfinite(getattr(cfg, key)):
            raise ConfigError(f"config key '{key}' must be a finite number >= 0, got {getattr(cfg, key)}")


def _check_parts(cfg: RunConfig) -> None:
    """The compatibility rules the parts declare: the risk parameter (``RiskMeasure``), a head's
    ``distributional``, a mixer's ``accepts_heads``, a channel's ``needs_encoder`` (the parts import torch:
    imported here, as in ``choices``)."""
    from mask.parts.channel import CHANNELS
    from mask.parts.heads import HEADS
    from mask.parts.mixers import MIXERS
    from mask.parts.risk import make_risk

    try:
        make_risk(cfg.risk, cfg.risk_param)
    except ValueError as exc:
        raise ConfigError(f"config key 'risk_param' (risk={cfg.risk}): {exc}") from None
    if not HEADS[cfg.head].distributional and cfg.risk != "neutral":
        raise ConfigError(
            f"head={cfg.head} is a scalar Q head with no return distribution: risk must be "
            f"'neutral', got '{cfg.risk}'"
        )
    mixer = MIXERS[cfg.mixer]
    if cfg.head not in mixer.accepts_heads:
        raise ConfigError(
            f"mixer={cfg.mixer} takes head={' | '.join(mixer.accepts_heads)} ({mixer.accepts_reason}), "
            f"got head={cfg.head}"
        )
    channel = CHANNELS[cfg.channel]
    if channel.needs_encoder and not cfg.encoder:
        raise ConfigError(f"channel={cfg.channel} {channel.encoder_reason}: it needs encoder=true")


def run_key(cfg: RunConfig) -> str:
    """A stable hash of everything that can change the run's numbers. A key added to `RunConfig` after results
    version 2 enters the hash only when it differs from its `ADDED_KEYS` value (what the code computed before the
    key existed), so that adding an option keeps the keys of every run that does not use it. The profile enters
    it as the entry ``budget``: its name if the profile is ``in_run_key``, else ``profiles.NO_PROFILE``
    (``profiles.run_key_name``). The results version is the config's own (`mask.versions.results_version`: 2 for
    every config until a bump names a component it uses)."""
    payload = {
        k: v
        for k, v in cfg.to_dict().items()
        if k not in NON_RESULT_KEYS and k != "profile" and not (k in ADDED_KEYS and v == ADDED_KEYS[k])
    }
    payload["budget"] = profiles.run_key_name(cfg.profile)
    payload["results_version"] = versions.results_version(cfg)
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]
