"""The training loop shared by every algorithm: collection, updates, greedy evaluation, and the state a
checkpoint holds.

Cadence (spec algorithms.md 1.3): B environment copies are stepped together (B = 1 is the original episode
runner); each time B episodes have been completed, `updates_per_collect` gradient steps are taken on batches of
whole episodes. Greedy evaluation runs every `test_interval` environment steps, starting at 0, on its own
environment copies, random streams and recurrent state, so it never changes the training stream.

Random streams (all derived from the config seed): network initialisation (torch.manual_seed), the training
environment (its own counter-based generator), exploration and channel noise (a NumPy PCG64 generator),
quantile fractions of the updates (a torch.Generator), replay sampling (the buffer's own generator), and per
evaluation a fresh generator seeded from (seed, evaluation index). All are checkpointed.

Around the loop, in their own modules: the MLflow run of a training run (``train()``: skip, resume, lease,
stop requests, final artifacts) in ``mask.tracked_run``; checkpoint files in ``mask.checkpoint``; git commit and
package versions in ``mask.provenance``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from mask import envs, schema
from mask.checkpoint import CHECKPOINT_VERSION, CheckpointError, from_tensor, to_tensor
from mask.config import RunConfig, run_key
from mask.learner import Learner
from mask.mac import Hidden, epsilon_greedy
from mask.parts.buffer import buffer_from_config, rng_from_state, rng_state
from mask.registry import get as get_algorithm
from mask.traces import grant_counts, grant_share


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
class Callbacks:
    """Hooks to extend a run without subclassing it (BenchMARL-style). Each receives the Trainer."""

    on_episode_end: list[Callable[..., None]] = field(default_factory=list)  # (trainer, metrics: dict)
    on_update: list[Callable[..., None]] = field(default_factory=list)  # (trainer, losses: dict)
    on_evaluation: list[Callable[..., None]] = field(default_factory=list)  # (trainer, test metrics: dict)


@dataclass
class Counters:
    """The trainer's position in its run (checkpointed as a dict of these fields)."""

    t_env: int = 0  # environment steps taken (all B copies)
    episodes: int = 0  # training episodes completed
    updates: int = 0  # gradient steps taken
    since_update: int = 0  # episodes completed since the last round of updates
    last_target: int = 0  # updates (or episodes) at the last target-network copy
    next_test: int = 0  # t_env of the next greedy evaluation
    next_log: int = 0  # t_env of the next training-metric log
    next_ckpt: int = 0  # t_env of the next checkpoint
    evals: int = 0  # greedy evaluations done (the evaluation index of the next one)


@dataclass
class Accumulators:
    """What the training metrics of one log interval are computed from (reset after each log)."""

    t_env: int  # counters at the start of the interval
    updates: int
    wall: float = field(default_factory=time.perf_counter)
    losses: dict[str, float] = field(default_factory=dict)  # sums of the learner's losses over the updates
    loss_counts: dict[str, int] = field(default_factory=dict)  # updates that returned each value
    returns: list[float] = field(default_factory=list)  # returns of the episodes completed
    scheduled: float = 0.0  # (step, agent) pairs granted a channel while acting
    transmitted: float = 0.0  # (step, agent) pairs that transmitted
    agent_steps: int = 0  # (step, agent) pairs acted
    collect_s: float = 0.0  # seconds spent collecting
    update_s: float = 0.0  # seconds spent in updates


NO_ACTION = -1  # the previous action at an episode's first step: its one-hot is all zeros (as in replay)


def _last_action_onehot(last_actions: np.ndarray, n_actions: int) -> torch.Tensor:
    """One-hot [B, N, A] of the previous actions; NO_ACTION (t = 0) gives zeros, as the learner replays it
    (``Learner._last_actions``) and as pymarl/EPyMARL ``_build_inputs`` and RiskQ's controller feed it."""
    return (torch.from_numpy(last_actions)[..., None] == torch.arange(n_actions)).float()


def derive_seed(*words: int) -> int:
    """A 32-bit seed derived from a tuple of integers (independent streams per purpose)."""
    return int(np.random.SeedSequence([int(w) for w in words]).generate_state(1)[0])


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
        self.buffer = buffer_from_config(cfg, s, seed=derive_seed(cfg.seed, 3))
        self.rng = np.random.default_rng(derive_seed(cfg.seed, 4))  # exploration and channel noise
        self.uses_k = get_algorithm(cfg.algo).uses_k
        b = cfg.num_envs
        self.obs, self.state = self.env.reset(seed=derive_seed(cfg.seed, 5))
        self.scratch = self.buffer.new_episode_arrays(b)
        self.ep_t = np.zeros(b, np.int64)
        self.ep_return = np.zeros(b, np.float64)
        self.hidden = self._zero_hidden(b)
        self.last_actions = np.full((b, self.n), NO_ACTION, np.int64)
        self.counters = Counters(next_ckpt=cfg.checkpoint_interval)
        self._reset_accumulators()

    # -- helpers ---------------------------------------------------------------------------------------
    def _zero_hidden(self, b: int) -> Hidden:
        enc = self.learner.mac.encoder
        return Hidden(
            torch.zeros(b * self.n, self.cfg.hidden_dim),
            torch.zeros(b * self.n, enc.hidden_dim) if enc is not None else None,
        )

    def _reset_accumulators(self) -> None:
        self.acc = Accumulators(t_env=self.counters.t_env, updates=self.counters.updates)

    def epsilon(self) -> float:
        c = self.cfg
        frac = min(1.0, self.counters.t_env / c.epsilon_anneal_steps)
        return max(c.epsilon_end, c.epsilon_start - (c.epsilon_start - c.epsilon_end) * frac)

    def _act(
        self,
        obs: np.ndarray,
        avail: np.ndarray,
        hidden: Hidden,
        last_actions: np.ndarray,
        epsilon: float,
        rng: np.random.Generator,
    ):
        """One decentralised step for B copies: returns actions [B, N], channel output, new hidden, noise."""
        b = obs.shape[0]
        noise = rng.random((b, self.n, 2), dtype=np.float32)
        mac = self.learner.mac
        last = _last_action_onehot(last_actions, self.a)[:, None] if mac.uses_last_action else None
        # inference mode, not only no_grad: the same ops without version counters and autograd metadata (~15%
        # cheaper per acting step here); the returned hidden state is an inference tensor (reset under it too)
        with torch.inference_mode():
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
        actions, ch, self.hidden, noise = self._act(
            self.obs, avail, self.hidden, self.last_actions, self.epsilon(), self.rng
        )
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
        self.acc.scheduled += float(ch.scheduled.sum())
        self.acc.transmitted += float(ch.transmit.sum())
        self.acc.agent_steps += b * self.n
        self.last_actions = actions
        c.t_env += b
        done = res.terminated | res.truncated
        if done.any():
            for i in np.flatnonzero(done):
                length = int(self.ep_t[i])
                sc["obs"][i, length] = res.final_obs[i]
                sc["state"][i, length] = res.final_state[i]
                sc["avail"][i, length] = True  # the bootstrap step's mask (all actions; see docs)
                self.buffer.add({k: v[i] for k, v in sc.items()}, length)
                metrics = {k: float(v[i]) for k, v in res.episode.items()}
                self.acc.returns.append(self.ep_return[i])
                for cb in self.callbacks.on_episode_end:
                    cb(self, metrics)
            self.ep_t[done], self.ep_return[done], self.last_actions[done] = 0, 0.0, NO_ACTION
            hidden_rows = torch.from_numpy(np.repeat(done, self.n))
            with torch.inference_mode():  # the acting hidden state is an inference tensor (``_act``)
                self.hidden.agent[hidden_rows] = 0
                if self.hidden.encoder is not None:
                    self.hidden.encoder[hidden_rows] = 0
            c.episodes += int(done.sum())
            c.since_update += int(done.sum())
        self.obs, self.state = res.obs, res.state
        self.acc.collect_s += time.perf_counter() - t0

    # -- learning --------------------------------------------------------------------------------------
    def maybe_update(self) -> None:
        cfg, c = self.cfg, self.counters
        while c.since_update >= cfg.num_envs:
            c.since_update -= cfg.num_envs
            if not self.buffer.can_sample(cfg.batch_size):
                continue
            for _ in range(cfg.updates_per_collect):
                t0 = time.perf_counter()
                inject = 0 < cfg.debug_nan_at_step <= c.t_env
                batch = self.buffer.sample(cfg.batch_size)
                wants = (
                    self.buffer.wants_priorities
                )  # asked for only then: the uniform buffer's update is as before
                losses = self.learner.update(
                    batch,
                    inject_nan=inject,
                    measure=c.updates % cfg.grad_share_interval == 0,
                    **({"priorities": True} if wants else {}),
                )
                if wants:
                    self.buffer.update_priorities(batch.index, self.learner.priorities)
                c.updates += 1
                since = c.updates if cfg.target_update_unit == "updates" else c.episodes
                if since - c.last_target >= cfg.target_update_interval:
                    self.learner.update_targets()
                    c.last_target = since
                # the gradient measurements come every grad_share_interval-th update: each value its own count
                for k, v in losses.items():
                    self.acc.losses[k] = self.acc.losses.get(k, 0.0) + v
                    self.acc.loss_counts[k] = self.acc.loss_counts.get(k, 0) + 1
                self.acc.update_s += time.perf_counter() - t0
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
        useful_fn = envs.facts(self.cfg.env).useful_agents
        grants = np.zeros(4, np.int64)  # traces.grant_counts over the test episodes' steps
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
                if useful_fn is not None:
                    grants += grant_counts(useful_fn(obs[active]), ch.scheduled[live][:, 0].numpy())
                if trace and active[0]:
                    steps.append(
                        {
                            "obs": obs[0],
                            "state": state[0],
                            "actions": actions[0],
                            "reward": res.reward[0],
                            "scores": None if ch.scores is None else ch.scores[0, 0].numpy(),
                            "scheduled": ch.scheduled[0, 0].numpy(),
                            "transmit": ch.transmit[0, 0].numpy(),
                        }
                    )
                finished = (res.terminated | res.truncated) & active
                for name, values in results.items():
                    values[finished] = res.episode[name][finished]
                active &= ~finished
                obs, state, last = res.obs, res.state, actions
        finally:
            mac.train()
        out: dict[str, Any] = {}
        for name, values in results.items():
            out[schema.test_mean(name)] = float(values.mean())
            out[schema.test_std(name)] = float(values.std())
        out[schema.M_TEST_SCHEDULED_RATE] = scheduled / max(agent_steps, 1.0)
        out[schema.M_TEST_COMM_RATE] = transmitted / max(agent_steps, 1.0)
        share = grant_share(grants, self.n) if useful_fn is not None else None
        if share is not None:
            out[schema.M_TEST_USEFUL_SHARE] = share.granted
            out[schema.M_TEST_USEFUL_CHANCE] = share.chance
            out[schema.M_TEST_CONTESTED_STEPS] = float(share.steps)
        if trace:
            out["trace_steps"] = steps
        return out

    def train_metrics(self) -> dict[str, float]:
        acc, c = self.acc, self.counters
        wall = max(time.perf_counter() - acc.wall, 1e-9)
        out = {
            schema.M_EPSILON: self.epsilon(),
            schema.M_EPISODES: c.episodes,
            schema.M_UPDATES: c.updates,
            schema.M_ENV_STEPS_PER_S: (c.t_env - acc.t_env) / wall,
            schema.M_UPDATES_PER_S: (c.updates - acc.updates) / wall,
            schema.M_COLLECT_S: acc.collect_s,
            schema.M_UPDATE_S: acc.update_s,
        }
        if acc.returns:
            out[schema.M_TRAIN_RETURN] = float(np.mean(acc.returns))
        if acc.agent_steps:
            out[schema.M_SCHEDULED_RATE] = acc.scheduled / acc.agent_steps
            out[schema.M_COMM_RATE] = acc.transmitted / acc.agent_steps
        for k, v in acc.losses.items():
            out[schema.train_metric(k)] = v / max(acc.loss_counts.get(k, 0), 1)
        return out

    # -- checkpoints -----------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "version": CHECKPOINT_VERSION,
            "run_key": self.key,
            "counters": dataclasses.asdict(self.counters),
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
            return {k: to_tensor(v) for k, v in self.env.get_state().items()}
        except NotImplementedError:  # a third-party environment behind the adapter
            return None

    def load_state_dict(self, state: dict) -> None:
        if state["run_key"] != self.key:
            raise CheckpointError(f"checkpoint belongs to run {state['run_key']}, not {self.key}")
        self.counters = Counters(**state["counters"])
        self.learner.load_state_dict(state["learner"])
        self.learner.optimiser.load_state_dict(state["optimiser"])
        self.buffer.load_state_dict(state["buffer"])
        self.rng = rng_from_state(state["rng"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        self._reset_accumulators()
        if state["env"] is None:  # the environment could not be saved: restart the episodes in progress
            self.obs, self.state = self.env.reset(seed=derive_seed(self.cfg.seed, 5, self.counters.t_env))
            return
        self.env.set_state({k: from_tensor(v) for k, v in state["env"].items()})
        self.obs, self.state = self.env.observations()
        self.scratch = {k: v.numpy().copy() for k, v in state["scratch"].items()}
        self.ep_t, self.ep_return = state["ep_t"].numpy().copy(), state["ep_return"].numpy().copy()
        self.hidden = Hidden(
            state["hidden_agent"].clone(),
            None if state["hidden_encoder"] is None else state["hidden_encoder"].clone(),
        )
        self.last_actions = state["last_actions"].numpy().copy()

    # -- the loop --------------------------------------------------------------------------------------
    def run(
        self,
        log: Callable[[dict[str, float], int], None],
        checkpoint: Callable[[], None],
        progress: Callable[[Progress], None] | None = None,
    ) -> dict[str, float]:
        """Train until t_max. `log(metrics, step)` receives every metric; `checkpoint()` saves."""
        cfg, c = self.cfg, self.counters
        last_test: dict[str, float] = {}
        last_progress = 0.0
        while True:
            if c.t_env >= c.next_test:
                last_test = self._evaluate_and_log(log)
            if c.t_env >= c.next_log and c.t_env > 0:
                log(self.train_metrics(), c.t_env)
                self._reset_accumulators()
                c.next_log = (c.t_env // cfg.log_interval + 1) * cfg.log_interval
            if c.t_env >= c.next_ckpt:
                c.next_ckpt = (c.t_env // cfg.checkpoint_interval + 1) * cfg.checkpoint_interval
                checkpoint()
            if c.t_env >= cfg.t_max:
                break
            self.collect_step()
            self.maybe_update()
            now = time.perf_counter()
            if progress is not None and now - last_progress > 2.0:
                last_progress = now
                wall = max(now - self.acc.wall, 1e-9)
                progress(
                    Progress(
                        self.key,
                        c.t_env,
                        cfg.t_max,
                        (c.t_env - self.acc.t_env) / wall,
                        c.episodes,
                        c.updates,
                        last_test,
                    )
                )
        if c.evals == 0 or c.next_test - cfg.test_interval < cfg.t_max:  # t_max off the test grid
            last_test = self._evaluate_and_log(log, force=True)
        return last_test

    def _evaluate_and_log(self, log, force: bool = False) -> dict[str, float]:
        c = self.counters
        metrics = self.evaluate(c.evals)
        c.evals += 1
        c.next_test = (c.t_env // self.cfg.test_interval + 1) * self.cfg.test_interval
        log(metrics, c.t_env)
        for cb in self.callbacks.on_evaluation:
            cb(self, metrics)
        return metrics
