"""The training loop shared by every algorithm, its evaluation, checkpoints, and its MLflow run.

`train(cfg, ...)` is idempotent: a FINISHED run with the same run key in the experiment is skipped, an
unfinished one resumes from its last checkpoint into the same MLflow run (metrics it had already logged are
not logged twice), a deterministic failure (divergence) is reported again without rerunning (unless
`retry_failed`). Only one process trains a run key at a time: the run's lease (`tracking.lease`) is held while it
trains, and a second process asking for the same run key gets status HELD at once.

Cadence (spec algorithms.md 1.3): B environment copies are stepped together (B = 1 is the original episode
runner); each time B episodes have been completed, `updates_per_collect` gradient steps are taken on batches of
whole episodes. Greedy evaluation runs every `test_interval` environment steps, starting at 0, on its own
environment copies, random streams and recurrent state, so it never changes the training stream.

Random streams (all derived from the config seed): network initialisation (torch.manual_seed), the training
environment (its own counter-based generator), exploration and channel noise (a NumPy PCG64 generator),
quantile fractions of the updates (a torch.Generator), replay sampling (the buffer's own generator), and per
evaluation a fresh generator seeded from (seed, evaluation index). All are checkpointed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mask import envs, schema, tracking
from mask.buffer import EpisodeBuffer, rng_from_state, rng_state
from mask.config import RESULTS_VERSION, RunConfig, run_key
from mask.learner import DivergenceError, Learner
from mask.mac import Hidden, epsilon_greedy
from mask.registry import get as get_algorithm

CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"
TRACE_EVAL_INDEX = 10**6  # evaluation index of the traced episode (its own seed, outside the test series)


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read or does not belong to this run."""


class RunStopped(Exception):
    """The driver asked the run to stop (e.g. the seeds of a pruned Optuna trial): see ``request_stop``."""


STOP_NAME = "STOP"  # a stop request beside the run's checkpoint: its text is the reason
STOP_POLL_S = 2.0


def request_stop(experiment: str, key: str, reason: str) -> Path:
    """Ask the run (experiment, run key) to stop: it checkpoints, ends its MLflow run KILLED with the reason
    and returns STOPPED (resumable). A file beside its checkpoint (shared storage on a cluster, as retries
    need) rather than a Ray call: a worker never blocks on Ray to learn about it. Requests older than the
    run's start are ignored."""
    path = checkpoint_dir(experiment, key) / STOP_NAME
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(reason)
    os.replace(tmp, path)
    return path


def _stop_watch(path: Path, progress: Callable[[Progress], None] | None) -> Callable[[Progress], None]:
    """The trainer's progress callback, raising RunStopped when a stop request newer than now appears."""
    started, last = time.time(), [0.0]

    def watch(p: Progress) -> None:
        if progress is not None:
            progress(p)
        now = time.time()
        if now - last[0] < STOP_POLL_S:
            return
        last[0] = now
        try:
            if path.stat().st_mtime >= started - 1.0:
                reason = path.read_text().strip() or "stop requested"
                path.unlink(missing_ok=True)
                raise RunStopped(reason)
        except FileNotFoundError:
            return

    return watch


@dataclass
class Progress:
    run_key: str
    t_env: int
    t_max: int
    steps_per_s: float
    episodes: int
    updates: int
    last_test: dict[str, float] = field(default_factory=dict)


@dataclass
class RunResult:
    run_id: str
    run_key: str
    status: str  # FINISHED | FAILED | SKIPPED | STOPPED (the driver asked; KILLED, resumable) | HELD (another process is training this run key)
    metrics: dict[str, float] = field(default_factory=dict)
    reason: str | None = None


@dataclass
class Callbacks:
    """Hooks to extend a run without subclassing it (BenchMARL-style). Each receives the Trainer."""

    on_episode_end: list[Callable[..., None]] = field(default_factory=list)  # (trainer, metrics: dict)
    on_update: list[Callable[..., None]] = field(default_factory=list)  # (trainer, losses: dict)
    on_evaluation: list[Callable[..., None]] = field(default_factory=list)  # (trainer, test metrics: dict)


NO_ACTION = -1  # the previous action at an episode's first step: its one-hot is all zeros (as in replay)


def _last_action_onehot(last_actions: np.ndarray, n_actions: int) -> torch.Tensor:
    """One-hot [B, N, A] of the previous actions; NO_ACTION (t = 0) gives zeros, as the learner replays it
    (``Learner._last_actions``) and as pymarl/EPyMARL ``_build_inputs`` and RiskQ's controller feed it."""
    return (torch.from_numpy(last_actions)[..., None] == torch.arange(n_actions)).float()


def derive_seed(*words: int) -> int:
    """A 32-bit seed derived from a tuple of integers (independent streams per purpose)."""
    return int(np.random.SeedSequence([int(w) for w in words]).generate_state(1)[0])


# ---- checkpoint serialisation: tensors and plain Python only, for torch.load(weights_only=True) -----------

def _to_tensor(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    if a.dtype == np.uint64:
        return {"dtype": "uint64", "data": torch.from_numpy(a.view(np.int64).copy())}
    return {"dtype": str(a.dtype), "data": torch.from_numpy(a.copy())}


def _from_tensor(d: dict) -> np.ndarray:
    a = d["data"].numpy()
    return a.view(np.uint64).copy() if d["dtype"] == "uint64" else a.copy()


def load_checkpoint(path: Path) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated / garbage files
        raise CheckpointError(f"checkpoint {path} is corrupt or unreadable ({type(exc).__name__}: {exc}); "
                              f"delete it to restart the run from scratch") from None
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"checkpoint {path} has an unknown format (expected version {CHECKPOINT_VERSION})")
    return state


def _atomic_save(obj: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(fd)
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


# ---- the trainer ------------------------------------------------------------------------------------------

class Trainer:
    """Everything one run owns: environments, learner, buffer, random streams, counters."""

    def __init__(self, cfg: RunConfig, callbacks: Callbacks | None = None):
        self.cfg, self.callbacks = cfg, callbacks or Callbacks()
        self.key = run_key(cfg)
        torch.set_num_threads(cfg.torch_threads)
        self.spec = envs.spec(cfg.env, **cfg.env_params)
        s = self.spec
        self.n, self.a = s.n_agents, s.n_actions
        self.env = envs.make_batched(cfg.env, cfg.num_envs, **cfg.env_params)
        self.eval_env = envs.make_batched(cfg.env, cfg.test_episodes, **cfg.env_params)
        torch.manual_seed(derive_seed(cfg.seed, 1))  # network initialisation
        self.generator = torch.Generator().manual_seed(derive_seed(cfg.seed, 2))
        self.learner = Learner(cfg, s.n_agents, s.obs_dim, s.state_dim, s.n_actions, self.generator)
        self.learner.update_targets()
        self.buffer = EpisodeBuffer(cfg.buffer_size, s.episode_limit, s.n_agents, s.obs_dim, s.state_dim,
                                    s.n_actions, seed=derive_seed(cfg.seed, 3))
        self.rng = np.random.default_rng(derive_seed(cfg.seed, 4))  # exploration and channel noise
        self.uses_k = get_algorithm(cfg.algo).uses_k
        b = cfg.num_envs
        self.obs, self.state = self.env.reset(seed=derive_seed(cfg.seed, 5))
        self.scratch = self.buffer.new_episode_arrays(b)
        self.ep_t = np.zeros(b, np.int64)
        self.ep_return = np.zeros(b, np.float64)
        self.hidden = self._zero_hidden(b)
        self.last_actions = np.full((b, self.n), NO_ACTION, np.int64)
        self.counters = {"t_env": 0, "episodes": 0, "updates": 0, "since_update": 0, "last_target": 0,
                         "next_test": 0, "next_log": 0, "next_ckpt": cfg.checkpoint_interval, "evals": 0}
        self._reset_accumulators()

    # -- helpers ---------------------------------------------------------------------------------------
    def _zero_hidden(self, b: int) -> Hidden:
        enc = self.learner.mac.encoder
        return Hidden(torch.zeros(b * self.n, self.cfg.hidden_dim),
                      torch.zeros(b * self.n, enc.hidden_dim) if enc is not None else None)

    def _reset_accumulators(self) -> None:
        self.acc = {"losses": {}, "n_updates": 0, "returns": [], "scheduled": 0.0, "transmitted": 0.0,
                    "agent_steps": 0, "collect_s": 0.0, "update_s": 0.0, "wall": time.perf_counter(),
                    "t_env": self.counters["t_env"], "updates": self.counters["updates"]}

    def epsilon(self) -> float:
        c = self.cfg
        frac = min(1.0, self.counters["t_env"] / c.epsilon_anneal_steps)
        return max(c.epsilon_end, c.epsilon_start - (c.epsilon_start - c.epsilon_end) * frac)

    def _act(self, obs: np.ndarray, avail: np.ndarray, hidden: Hidden, last_actions: np.ndarray,
             epsilon: float, rng: np.random.Generator):
        """One decentralised step for B copies: returns actions [B, N], channel output, new hidden, noise."""
        b = obs.shape[0]
        noise = rng.random((b, self.n, 2), dtype=np.float32)
        mac = self.learner.mac
        last = _last_action_onehot(last_actions, self.a)[:, None] if mac.uses_last_action else None
        with torch.no_grad():
            out = mac(torch.from_numpy(obs).float()[:, None], torch.from_numpy(noise)[:, None], last, hidden)
            values = mac.risk_values(out.h[:, 0], self.learner.risk)
            u = torch.from_numpy(rng.random((2, b, self.n), dtype=np.float32))
            actions = epsilon_greedy(values, torch.from_numpy(np.array(avail)), epsilon, u[0], u[1])
        return actions.numpy(), out.channel, out.hidden, noise

    # -- collection ------------------------------------------------------------------------------------
    def collect_step(self) -> None:
        cfg, c = self.cfg, self.counters
        t0 = time.perf_counter()
        b = cfg.num_envs
        avail = self.env.avail_actions()
        actions, ch, self.hidden, noise = self._act(self.obs, avail, self.hidden, self.last_actions,
                                                    self.epsilon(), self.rng)
        res = self.env.step(actions)
        rows, t = np.arange(b), self.ep_t
        sc = self.scratch
        sc["obs"][rows, t] = self.obs
        sc["state"][rows, t] = self.state
        sc["avail"][rows, t] = avail
        sc["noise"][rows, t] = noise
        sc["actions"][rows, t] = actions
        sc["reward"][rows, t] = res.reward
        stop = res.terminated | (res.truncated & (not cfg.bootstrap_on_truncation))
        sc["terminated"][rows, t] = stop
        sc["filled"][rows, t] = True
        self.ep_t += 1
        self.ep_return += res.reward
        self.acc["scheduled"] += float(ch.scheduled.sum())
        self.acc["transmitted"] += float(ch.transmit.sum())
        self.acc["agent_steps"] += b * self.n
        self.last_actions = actions
        c["t_env"] += b
        done = res.terminated | res.truncated
        if done.any():
            for i in np.flatnonzero(done):
                length = int(self.ep_t[i])
                sc["obs"][i, length] = res.final_obs[i]
                sc["state"][i, length] = res.final_state[i]
                sc["avail"][i, length] = True  # the bootstrap step's mask (all actions; see docs)
                self.buffer.add({k: v[i] for k, v in sc.items()}, length)
                metrics = {k: float(v[i]) for k, v in res.episode.items()}
                self.acc["returns"].append(self.ep_return[i])
                for cb in self.callbacks.on_episode_end:
                    cb(self, metrics)
            self.ep_t[done], self.ep_return[done], self.last_actions[done] = 0, 0.0, NO_ACTION
            hidden_rows = torch.from_numpy(np.repeat(done, self.n))
            self.hidden.agent[hidden_rows] = 0
            if self.hidden.encoder is not None:
                self.hidden.encoder[hidden_rows] = 0
            c["episodes"] += int(done.sum())
            c["since_update"] += int(done.sum())
        self.obs, self.state = res.obs, res.state
        self.acc["collect_s"] += time.perf_counter() - t0

    # -- learning --------------------------------------------------------------------------------------
    def maybe_update(self) -> None:
        cfg, c = self.cfg, self.counters
        while c["since_update"] >= cfg.num_envs:
            c["since_update"] -= cfg.num_envs
            if not self.buffer.can_sample(cfg.batch_size):
                continue
            for _ in range(cfg.updates_per_collect):
                t0 = time.perf_counter()
                inject = 0 < cfg.debug_nan_at_step <= c["t_env"]
                losses = self.learner.update(self.buffer.sample(cfg.batch_size), inject_nan=inject)
                c["updates"] += 1
                since = c["updates"] if cfg.target_update_unit == "updates" else c["episodes"]
                if since - c["last_target"] >= cfg.target_update_interval:
                    self.learner.update_targets()
                    c["last_target"] = since
                for k, v in losses.items():
                    self.acc["losses"][k] = self.acc["losses"].get(k, 0.0) + v
                self.acc["n_updates"] += 1
                self.acc["update_s"] += time.perf_counter() - t0
                for cb in self.callbacks.on_update:
                    cb(self, losses)

    # -- evaluation ------------------------------------------------------------------------------------
    def evaluate(self, index: int, trace: bool = False) -> dict[str, Any]:
        """Greedy evaluation on `test_episodes` fresh copies; its own random streams and recurrent state."""
        env, n_eval = self.eval_env, self.cfg.test_episodes
        rng = np.random.default_rng(derive_seed(self.cfg.seed, 6, index))
        obs, state = env.reset(seed=derive_seed(self.cfg.seed, 7, index))
        hidden, last = self._zero_hidden(n_eval), np.full((n_eval, self.n), NO_ACTION, np.int64)
        active = np.ones(n_eval, bool)
        results = {name: np.zeros(n_eval) for name in self.spec.metric_names}
        scheduled = transmitted = agent_steps = 0.0
        steps: list[dict] = []
        mac = self.learner.mac
        mac.eval()
        try:
            while active.any():
                avail = env.avail_actions()
                actions, ch, hidden, _ = self._act(obs, avail, hidden, last, 0.0, rng)
                res = env.step(actions)
                live = torch.from_numpy(active)
                scheduled += float(ch.scheduled[live].sum())
                transmitted += float(ch.transmit[live].sum())
                agent_steps += float(active.sum()) * self.n
                if trace and active[0]:
                    steps.append({"obs": obs[0], "state": state[0], "actions": actions[0], "reward": res.reward[0],
                                  "scores": None if ch.scores is None else ch.scores[0, 0].numpy(),
                                  "scheduled": ch.scheduled[0, 0].numpy(), "transmit": ch.transmit[0, 0].numpy()})
                finished = (res.terminated | res.truncated) & active
                for name in results:
                    results[name][finished] = res.episode[name][finished]
                active &= ~finished
                obs, state, last = res.obs, res.state, actions
        finally:
            mac.train()
        out: dict[str, Any] = {}
        for name, values in results.items():
            out[f"{schema.TEST_PREFIX}{name}_mean"] = float(values.mean())
            out[f"{schema.TEST_PREFIX}{name}_std"] = float(values.std())
        out[schema.M_TEST_SCHEDULED_RATE] = scheduled / max(agent_steps, 1.0)
        out[schema.M_TEST_COMM_RATE] = transmitted / max(agent_steps, 1.0)
        if trace:
            out["trace_steps"] = steps
        return out

    def train_metrics(self) -> dict[str, float]:
        acc, c = self.acc, self.counters
        wall = max(time.perf_counter() - acc["wall"], 1e-9)
        out = {schema.M_EPSILON: self.epsilon(), schema.M_EPISODES: c["episodes"], schema.M_UPDATES: c["updates"],
               schema.M_ENV_STEPS_PER_S: (c["t_env"] - acc["t_env"]) / wall,
               schema.M_UPDATES_PER_S: (c["updates"] - acc["updates"]) / wall,
               "perf/collect_s": acc["collect_s"], "perf/update_s": acc["update_s"]}
        if acc["returns"]:
            out[schema.M_TRAIN_RETURN] = float(np.mean(acc["returns"]))
        if acc["agent_steps"]:
            out[schema.M_SCHEDULED_RATE] = acc["scheduled"] / acc["agent_steps"]
            out[schema.M_COMM_RATE] = acc["transmitted"] / acc["agent_steps"]
        for k, v in acc["losses"].items():
            out[f"train/{k}"] = v / max(acc["n_updates"], 1)
        return out

    # -- checkpoints -----------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "version": CHECKPOINT_VERSION,
            "run_key": self.key,
            "counters": dict(self.counters),
            "learner": self.learner.state_dict(),
            "optimiser": self.learner.optimiser.state_dict(),
            "buffer": self.buffer.state_dict(),
            "rng": rng_state(self.rng),
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "env": self._env_state(),
            "scratch": {k: torch.from_numpy(v.copy()) for k, v in self.scratch.items()},
            "ep_t": torch.from_numpy(self.ep_t.copy()),
            "ep_return": torch.from_numpy(self.ep_return.copy()),
            "hidden_agent": self.hidden.agent.clone(),
            "hidden_encoder": None if self.hidden.encoder is None else self.hidden.encoder.clone(),
            "last_actions": torch.from_numpy(self.last_actions.copy()),
        }

    def _env_state(self) -> dict | None:
        try:
            return {k: _to_tensor(v) for k, v in self.env.get_state().items()}
        except NotImplementedError:  # a third-party environment behind the adapter
            return None

    def load_state_dict(self, state: dict) -> None:
        if state["run_key"] != self.key:
            raise CheckpointError(f"checkpoint belongs to run {state['run_key']}, not {self.key}")
        self.counters = dict(state["counters"])
        self.learner.load_state_dict(state["learner"])
        self.learner.optimiser.load_state_dict(state["optimiser"])
        self.buffer.load_state_dict(state["buffer"])
        self.rng = rng_from_state(state["rng"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        self._reset_accumulators()
        if state["env"] is None:  # the environment could not be saved: restart the episodes in progress
            self.obs, self.state = self.env.reset(seed=derive_seed(self.cfg.seed, 5, self.counters["t_env"]))
            return
        self.env.set_state({k: _from_tensor(v) for k, v in state["env"].items()})
        self.obs, self.state = self.env.observations()
        self.scratch = {k: v.numpy().copy() for k, v in state["scratch"].items()}
        self.ep_t, self.ep_return = state["ep_t"].numpy().copy(), state["ep_return"].numpy().copy()
        self.hidden = Hidden(state["hidden_agent"].clone(),
                             None if state["hidden_encoder"] is None else state["hidden_encoder"].clone())
        self.last_actions = state["last_actions"].numpy().copy()

    # -- the loop --------------------------------------------------------------------------------------
    def run(self, log: Callable[[dict[str, float], int], None], checkpoint: Callable[[], None],
            progress: Callable[[Progress], None] | None = None) -> dict[str, float]:
        """Train until t_max. `log(metrics, step)` receives every metric; `checkpoint()` saves."""
        cfg, c = self.cfg, self.counters
        last_test: dict[str, float] = {}
        last_progress = 0.0
        while True:
            if c["t_env"] >= c["next_test"]:
                last_test = self._evaluate_and_log(log)
            if c["t_env"] >= c["next_log"] and c["t_env"] > 0:
                log(self.train_metrics(), c["t_env"])
                self._reset_accumulators()
                c["next_log"] = (c["t_env"] // cfg.log_interval + 1) * cfg.log_interval
            if c["t_env"] >= c["next_ckpt"]:
                c["next_ckpt"] = (c["t_env"] // cfg.checkpoint_interval + 1) * cfg.checkpoint_interval
                checkpoint()
            if c["t_env"] >= cfg.t_max:
                break
            self.collect_step()
            self.maybe_update()
            now = time.perf_counter()
            if progress is not None and now - last_progress > 2.0:
                last_progress = now
                wall = max(now - self.acc["wall"], 1e-9)
                progress(Progress(self.key, c["t_env"], cfg.t_max, (c["t_env"] - self.acc["t_env"]) / wall,
                                  c["episodes"], c["updates"], last_test))
        if c["evals"] == 0 or c["next_test"] - cfg.test_interval < cfg.t_max:  # t_max off the test grid
            last_test = self._evaluate_and_log(log, force=True)
        return last_test

    def _evaluate_and_log(self, log, force: bool = False) -> dict[str, float]:
        c = self.counters
        metrics = self.evaluate(c["evals"])
        c["evals"] += 1
        c["next_test"] = (c["t_env"] // self.cfg.test_interval + 1) * self.cfg.test_interval
        log(metrics, c["t_env"])
        for cb in self.callbacks.on_evaluation:
            cb(self, metrics)
        return metrics


# ---- provenance ----------------------------------------------------------------------------------------

def git_commit() -> str:
    root = Path(__file__).resolve().parent.parent
    if not (root / "pyproject.toml").is_file():  # an installed package: not a checkout (site-packages)
        return "unknown"
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if sha.returncode != 0:
        return "unknown"
    return sha.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def package_versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": sys.version.split()[0]}
    for name in ("mask-repro", "torch", "numpy", "pettingzoo", "gymnasium", "mlflow", "ray", "optuna"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def run_tags(cfg: RunConfig, key: str) -> dict[str, str]:
    uses_k = get_algorithm(cfg.algo).uses_k
    tags = {
        schema.TAG_ALGO: cfg.algo, schema.TAG_ENV: cfg.env,
        schema.TAG_K: str(cfg.k_effective) if uses_k else "n/a",
        schema.TAG_N_AGENTS: str(cfg.n_agents), schema.TAG_SEED: str(cfg.seed),
        schema.TAG_ERASURE: repr(float(cfg.erasure_p)), schema.TAG_BUDGET: cfg.budget, schema.TAG_RUN_KEY: key,
        schema.TAG_GIT_COMMIT: git_commit(), schema.TAG_ROLE: "run",
        schema.TAG_RESULTS_VERSION: str(RESULTS_VERSION),
    }
    tags.update({schema.TAG_VERSIONS_PREFIX + k: v for k, v in package_versions().items()})
    return tags


def run_name(cfg: RunConfig) -> str:
    k = f"-k{cfg.k_effective}" if get_algorithm(cfg.algo).uses_k else ""
    p = f"-p{cfg.erasure_p:g}" if cfg.erasure_p < 1 else ""
    return f"{cfg.algo}{k}{p}-{cfg.env}-s{cfg.seed}"


def flat_params(cfg: RunConfig) -> dict[str, str]:
    out = {}
    for k, v in cfg.to_dict().items():
        if k == "env_params":
            spec = envs.spec(cfg.env, **cfg.env_params)
            for pk, pv in spec.params.items():
                out[f"env.{pk}"] = json.dumps(pv) if not isinstance(pv, str) else pv
        else:
            out[k] = v
    return out


# ---- the entry point -----------------------------------------------------------------------------------

def checkpoint_dir(experiment: str, key: str) -> Path:
    """``runs/checkpoints/<experiment>/<run key>/``; a name that is not a plain folder name
    (``tracking.check_name``) is refused, so nothing is ever written outside ``runs/``."""
    return tracking.home_path("checkpoints", tracking.check_name(experiment),
                              tracking.check_name(key, "run key"))


def train(cfg: RunConfig, experiment: str = schema.DEFAULT_EXPERIMENT, tags: dict[str, str] | None = None,
          progress: Callable[[Progress], None] | None = None, callbacks: Callbacks | None = None,
          retry_failed: bool = False) -> RunResult:
    """Run (or resume, or skip) one training run and record it in MLflow. See the module doc.

    The run is trained under its lease (``tracking.lease``: an exclusive lock on ``runs/leases/<run key>.lock``):
    if another process holds it (another sweep is training the same run key), nothing is done and the result
    has status HELD. ``retry_failed``: a run that FAILED by diverging is trained again (resumed from its last
    checkpoint into the same MLflow run, its failure tag removed) instead of being reported as failed."""
    key = run_key(cfg)
    ckpt_path = checkpoint_dir(experiment, key) / CHECKPOINT_NAME  # validates the experiment name first
    tracking.ensure_store()
    client = tracking.client()
    exp_id = tracking.get_or_create_experiment(experiment)
    with tracking.lease(key, note=f"experiment {experiment}") as held:
        if not held:
            return RunResult("", key, "HELD", {},
                             f"being trained by another process ({tracking.lease_holder(key) or 'unknown'})")
        return _train_leased(cfg, key, exp_id, ckpt_path, client, tags, progress, callbacks, retry_failed)


def _train_leased(cfg: RunConfig, key: str, exp_id: str, ckpt_path: Path, client,
                  tags: dict[str, str] | None, progress, callbacks, retry_failed: bool) -> RunResult:
    run = tracking.find_run(exp_id, key)
    if run is not None and run.info.status == "FINISHED":
        metrics = {k: v for k, v in run.data.metrics.items() if k.startswith(schema.TEST_PREFIX)}
        return RunResult(run.info.run_id, key, "SKIPPED", metrics)
    if run is not None and run.info.status == "FAILED" and not retry_failed:
        reason = run.data.tags.get(schema.TAG_FAILURE, "")
        if reason.startswith("diverged"):
            return RunResult(run.info.run_id, key, "FAILED", {}, reason)

    trainer = Trainer(cfg, callbacks)  # validates the environment before anything is recorded
    floor: dict[str, int] = {}  # per metric: the last step already in MLflow (resume: never log twice)
    if run is not None:
        run_id = run.info.run_id
        if ckpt_path.exists():
            trainer.load_state_dict(load_checkpoint(ckpt_path))
        for k in run.data.metrics:
            steps = tracking.metric_steps(run_id, k, c=client)
            if steps:
                floor[k] = max(steps)
        if schema.TAG_FAILURE in run.data.tags:  # a failed run tried again: the old reason no longer holds
            tracking.retry(client.delete_tag, run_id, schema.TAG_FAILURE)
        tracking.retry(client.update_run, run_id, status="RUNNING")
    else:
        all_tags = run_tags(cfg, key)
        all_tags.update(tags or {})
        run_id = tracking.create_run(exp_id, run_name(cfg), all_tags, c=client)
        tracking.log_params(run_id, flat_params(cfg), c=client)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "config.json"
            path.write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True))
            tracking.log_artifact(run_id, path, c=client)
    if tags:
        tracking.set_tags(run_id, tags, c=client)

    def log(metrics: dict[str, Any], step: int) -> None:
        clean = {k: float(v) for k, v in metrics.items()
                 if isinstance(v, (int, float)) and step > floor.get(k, -1)}
        if clean:
            tracking.log_metrics(run_id, clean, step, c=client)

    def checkpoint() -> None:
        _atomic_save(trainer.state_dict(), ckpt_path)

    try:
        final = trainer.run(log, checkpoint, _stop_watch(ckpt_path.parent / STOP_NAME, progress))
        checkpoint()
        _log_final_artifacts(trainer, run_id, client)
    except DivergenceError as exc:
        reason = f"diverged at t_env={trainer.counters['t_env']}: {exc}"
        tracking.set_terminated(run_id, "FAILED", reason, c=client)
        return RunResult(run_id, key, "FAILED", {}, reason)
    except RunStopped as exc:  # the driver asked for it (a pruned trial): keep what was done, resumable
        checkpoint()
        reason = f"stopped at t_env={trainer.counters['t_env']}: {exc}"
        tracking.set_tags(run_id, {schema.TAG_STOPPED_AT: str(trainer.counters["t_env"])}, c=client)
        tracking.set_terminated(run_id, "KILLED", reason, c=client)
        return RunResult(run_id, key, "STOPPED", {"t_env": float(trainer.counters["t_env"])}, reason)
    except KeyboardInterrupt:
        tracking.set_terminated(run_id, "KILLED", "interrupted", c=client)
        raise
    except BaseException as exc:
        tracking.set_terminated(run_id, "FAILED", f"{type(exc).__name__}: {exc}", c=client)
        raise
    tracking.set_terminated(run_id, "FINISHED", c=client)
    return RunResult(run_id, key, "FINISHED", {k: v for k, v in final.items() if isinstance(v, float)})


def _log_final_artifacts(trainer: Trainer, run_id: str, client) -> None:
    """The trained networks (no buffer) and one traced greedy episode (`mask.reports.traces` format)."""
    from mask.reports.traces import TRACE_ARTIFACT

    cfg = trainer.cfg
    with tempfile.TemporaryDirectory() as tmp:
        model = Path(tmp) / "model.pt"
        torch.save({"version": CHECKPOINT_VERSION, "config": cfg.to_dict(),
                    "learner": trainer.learner.state_dict()}, model)
        tracking.log_artifact(run_id, model, c=client)
    steps = trainer.evaluate(index=TRACE_EVAL_INDEX, trace=True)["trace_steps"]
    tracking.retry(client.log_dict, run_id, episode_trace(trainer, steps), TRACE_ARTIFACT)


def episode_trace(trainer: Trainer, steps: list[dict]) -> dict:
    """The ``mask.reports.traces`` dict of one evaluated episode (``evaluate(..., trace=True)["trace_steps"]``)."""
    from mask.reports.traces import make_trace

    cfg = trainer.cfg
    state = np.array([s["state"] for s in steps])
    macf = cfg.env == "macf"
    return make_trace(
        env=cfg.env, algo=cfg.algo, obs=np.array([s["obs"] for s in steps]),
        actions=np.array([s["actions"] for s in steps]), rewards=np.array([s["reward"] for s in steps]),
        scores=None if steps[0]["scores"] is None else np.array([s["scores"] for s in steps]),
        scheduled=np.array([s["scheduled"] for s in steps]), transmit=np.array([s["transmit"] for s in steps]),
        positions=state[:, [0, 2]] if macf else None, velocities=state[:, [1, 3]] if macf else None,
        t_env=trainer.counters["t_env"], seed=cfg.seed, k=cfg.k_effective if trainer.uses_k else None,
        erasure_p=cfg.erasure_p, dt=0.1 if macf else None,
        env_params={"goal": 2.5, "speed_limit": 1.0} if macf else None)
