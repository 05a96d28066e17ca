"""Tests of mask.envs: PettingZoo API, hand-checked dynamics (spec sections 1-3), core/face equivalence,
seeding, checkpoint round trips and parameter validation."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

import mask.envs as E
from mask.envs.macf import ACCELERATIONS

SWARM = {
    "lengths": [3, 5, 4, 6, 2, 7, 3, 4, 5, 6, 2, 8, 4, 4, 3, 5, 6, 7, 3, 4],
    "group_ids": [0] * 5 + [1] * 5 + [2] * 5 + [3] * 5,
    "episode_limit": 18,
}
CONFIGS = [
    ("hallway_group", {}),
    ("hallway_group", SWARM),
    ("hallway_group", {"simultaneous": "retry"}),
    ("hallway", {}),
    ("hallway", {"lengths": [4, 6, 10], "episode_limit": 20}),
    ("macf", {}),
    ("macf", {"episode_limit": 25}),
]
IDS = [f"{n}-{i}" for i, (n, _) in enumerate(CONFIGS)]


def edit(core, **fields):
    """Overwrite some per-copy arrays of a core through get_state/set_state."""
    st = core.get_state()
    for k, v in fields.items():
        st[k] = np.broadcast_to(np.asarray(v, dtype=st[k].dtype), st[k].shape).copy()
    core.set_state(st)


def step1(core, *actions):
    return core.step(np.array([actions]))


# ---- PettingZoo contract --------------------------------------------------------------------------------
@pytest.mark.parametrize("name,params", CONFIGS, ids=IDS)
def test_parallel_api(name, params):
    parallel_api_test(E.make(name, **params), num_cycles=300)


@pytest.mark.parametrize("name,params", CONFIGS, ids=IDS)
def test_parallel_seed(name, params):
    parallel_seed_test(E.env_fn(name, **params), num_cycles=300)


@pytest.mark.parametrize("name,params", CONFIGS, ids=IDS)
def test_face_spaces_masks_and_episode_info(name, params):
    env = E.make(name, **params)
    sp = E.spec(name, **params)
    obs, infos = env.reset(seed=1)
    assert env.possible_agents == [f"agent_{i}" for i in range(sp.n_agents)]
    assert env.state().shape == env.state_space.shape == (sp.state_dim,)
    for a in env.agents:
        assert env.observation_space(a) is env.observation_space(a)
        assert env.observation_space(a).dtype == np.float64 and obs[a].shape == (sp.obs_dim,)
        assert np.array_equal(infos[a]["action_mask"], np.ones(sp.n_actions, dtype=np.int8))
    rng = np.random.default_rng(0)
    for _ in range(sp.episode_limit):
        _, _, term, trunc, infos = env.step({a: int(rng.integers(sp.n_actions)) for a in env.agents})
        assert env.state_space.contains(env.state())
        if any(term.values()) or any(trunc.values()):
            break
    assert not env.agents and set(infos["agent_0"]["episode"]) == set(sp.metric_names)
    assert all(term[a] != trunc[a] for a in term)


@pytest.mark.parametrize("name", E.ENV_NAMES)
def test_render_modes(name):
    env = E.make(name, render_mode="ansi")
    env.reset(seed=0)
    text = env.render()
    assert isinstance(text, str) and "t=0" in text
    env = E.make(name, render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and img.size < 200_000
    assert E.make(name).render() is None


@pytest.mark.parametrize("name,params", CONFIGS, ids=IDS)
def test_spec_matches_built_env(name, params):
    sp, core = E.spec(name, **params), E.make_batched(name, 3, **params)
    assert (sp.n_agents, sp.n_actions, sp.obs_dim, sp.state_dim, sp.episode_limit, sp.metric_names) == (
        core.n_agents,
        core.n_actions,
        core.obs_dim,
        core.state_dim,
        core.episode_limit,
        core.metric_names,
    )
    obs, state = core.reset(seed=0)
    assert obs.shape == (3, sp.n_agents, sp.obs_dim) and state.shape == (3, sp.state_dim)
    assert obs.dtype == state.dtype == np.float64
    assert core.avail_actions().shape == (3, sp.n_agents, sp.n_actions) and core.avail_actions().all()


# ---- Hallway Group (spec section 2) ----------------------------------------------------------------------
def open_loop_action(t, lengths, group_ids, arrival):
    """Spec 2.7 plan at step t (1-based): a group steps away max(L_g)-1 steps, then each member waits and
    walks L_i steps toward the goal so that the whole group arrives at step arrival[g]."""
    acts = []
    for _i, (L, g) in enumerate(zip(lengths, group_ids)):
        far = max(lengths[j] for j in range(len(lengths)) if group_ids[j] == g)
        if t <= far - 1:
            acts.append(2)
        elif arrival[g] - L < t <= arrival[g]:
            acts.append(1)
        else:
            acts.append(0)
    return acts


def test_open_loop_plan_wins_both_groups_every_seed():
    B, L, gid = 200, [3, 5, 4, 6, 10], [0, 0, 1, 1, 1]
    core = E.make_batched("hallway_group", B)
    core.reset(seed=list(range(B)))
    for t in range(1, 20):
        res = core.step(np.tile(open_loop_action(t, L, gid, arrival=(9, 19)), (B, 1)))
        if t == 9:
            assert np.all(res.reward == 1.0)
    assert res.terminated.all() and not res.truncated.any()
    assert np.all(res.episode["return"] == 2.0) and np.all(res.episode["win_group"] == 2.0)
    assert np.all(res.episode["battle_won"] == 1.0) and np.all(res.episode["length"] == 19)


def test_open_loop_plan_twenty_agents_four_groups():
    core = E.make_batched("hallway_group", 50, **SWARM)
    core.reset(seed=7)
    arrival = (11, 13, 15, 17)  # each group needs 2*max(L_g) - 1 steps: 11, 13, 15, 13
    for t in range(1, 18):
        res = core.step(np.tile(open_loop_action(t, SWARM["lengths"], SWARM["group_ids"], arrival), (50, 1)))
    assert (
        res.terminated.all() and np.all(res.episode["win_group"] == 4) and np.all(res.episode["return"] == 4)
    )


def test_member_arriving_early_fails_its_group():
    core = E.make_batched("hallway_group", 1)
    core.reset(seed=0)
    edit(core, pos=[[1, 3, 4, 4, 4]])
    res = step1(core, 1, 1, 0, 0, 0)  # agent 0 reaches the goal, its teammate does not
    assert res.reward[0] == 0 and not res.terminated[0]
    st = core.get_state()
    assert st["group_active"].tolist() == [[False, True]] and st["fails"][0] == 1
    assert st["agent_active"].tolist() == [[False, False, True, True, True]]
    res = step1(core, 2, 1, 0, 0, 0)  # the frozen members ignore their actions
    assert core.get_state()["pos"][0, :2].tolist() == [0, 2]
    assert res.obs[0, :, 1].tolist() == [0, 0, 1, 1, 1]


def test_one_group_wins_other_fails_idles_to_the_limit():
    core = E.make_batched("hallway_group", 1)
    core.reset(seed=0)
    edit(core, pos=[[1, 1, 1, 3, 3]])
    res = step1(core, 1, 1, 1, 0, 0)  # group 0 wins, group 1 fails in the same step
    assert res.reward[0] == 1.0 and not res.terminated[0]
    for _t in range(2, 21):
        res = step1(core, 1, 1, 1, 1, 1)
        assert res.reward[0] == 0.0
    assert res.truncated[0] and not res.terminated[0]
    assert (
        res.episode["win_group"][0] == 1
        and res.episode["battle_won"][0] == 0
        and res.episode["length"][0] == 20
    )


def test_simultaneous_arrival_as_shipped():
    core = E.make_batched("hallway_group", 1)
    core.reset(seed=0)
    edit(core, pos=[[1] * 5])
    res = step1(core, 1, 1, 1, 1, 1)
    assert res.reward[0] == -1.0 and not (res.terminated[0] or res.truncated[0])  # 2*R - 1.5*R*2
    st = core.get_state()
    assert st["pos"].tolist() == [[0] * 5] and st["agent_active"].all() and not st["group_active"].any()
    assert st["wins"][0] == 0
    assert res.obs[0].tolist() == [[0.0, 1.0]] * 5
    rng = np.random.default_rng(0)
    for t in range(2, 21):
        res = core.step(rng.integers(0, 3, (1, 5)))
        assert res.reward[0] == 0.0
        assert res.truncated[0] == (t == 20) and not res.terminated[0]
    assert res.episode["return"][0] == -1.0 and res.episode["win_group"][0] == 0
    assert res.episode["battle_won"][0] == 0


def test_simultaneous_arrival_on_the_limit_step_reports_uncorrected_win_group():
    core = E.make_batched("hallway_group", 1)
    core.reset(seed=0)
    edit(core, pos=[[1] * 5], t=[19])
    res = step1(core, 1, 1, 1, 1, 1)
    assert res.truncated[0] and res.reward[0] == -1.0
    assert res.episode["win_group"][0] == 2 and res.episode["battle_won"][0] == 0  # spec 2.5 edge case


def test_simultaneous_arrival_retry_option():
    core = E.make_batched("hallway_group", 1, simultaneous="retry")
    core.reset(seed=0)
    edit(core, pos=[[1, 2, 1, 1, 1]])
    step1(core, 0, 1, 0, 0, 0)  # agent 1 to 1: all at 1 now
    res = step1(core, 1, 1, 1, 1, 1)
    assert res.reward[0] == -1.0
    st = core.get_state()
    assert st["pos"].tolist() == [[1] * 5] and st["agent_active"].all() and st["group_active"].all()
    assert st["wins"][0] == 0
    assert step1(core, 1, 1, 0, 0, 0).reward[0] == 1.0  # group 0 alone
    res = step1(core, 0, 0, 1, 1, 1)  # then group 1
    assert res.terminated[0] and res.reward[0] == 1.0
    assert (
        res.episode["return"][0] == 1.0
        and res.episode["win_group"][0] == 2
        and res.episode["battle_won"][0] == 1
    )
    # on the limit step the retry reading records the corrected count
    core.reset(seed=0)
    edit(core, pos=[[1] * 5], t=[19])
    res = step1(core, 1, 1, 1, 1, 1)
    assert res.truncated[0] and res.episode["win_group"][0] == 0


def test_penalty_factor_and_reward_are_parameters():
    core = E.make_batched("hallway_group", 1, reward=10.0, penalty_factor=0.5)
    core.reset(seed=0)
    edit(core, pos=[[1] * 5])
    assert step1(core, 1, 1, 1, 1, 1).reward[0] == 2 * 10.0 - 0.5 * 10.0 * 2


def test_terminal_on_the_limit_step_is_a_termination():
    core = E.make_batched("hallway_group", 1)
    core.reset(seed=0)
    edit(
        core,
        pos=[[0, 0, 1, 1, 1]],
        agent_active=[[False, False, True, True, True]],
        group_active=[[False, True]],
        wins=[1],
        t=[19],
    )
    res = step1(core, 0, 0, 1, 1, 1)
    assert res.terminated[0] and not res.truncated[0] and res.episode["battle_won"][0] == 1


def test_reset_positions_uniform_and_never_the_goal():
    core = E.make_batched("hallway_group", 4000)
    obs, _ = core.reset(seed=3)
    pos = obs[:, :, 0]
    for i, L in enumerate([3, 5, 4, 6, 10]):
        counts = np.bincount(pos[:, i].astype(int), minlength=L + 1)
        assert counts[0] == 0 and len(counts) == L + 1
        assert np.all(np.abs(counts[1:] - 4000 / L) < 5 * np.sqrt(4000 / L))


# ---- Hallway (spec section 1) ------------------------------------------------------------------------------
def test_hallway_open_loop_plan_and_failure():
    core = E.make_batched("hallway", 100)
    core.reset(seed=list(range(100)))
    for t in range(1, 12):  # spec 1.6: away 5 steps, then walk in; all arrive at step 11 on [6, 6]
        res = core.step(np.full((100, 2), 2 if t <= 5 else 1))
    assert res.terminated.all() and np.all(res.reward == 1.0) and np.all(res.episode["battle_won"] == 1)
    assert np.all(res.episode["length"] == 11)
    core = E.make_batched("hallway", 1)
    core.reset(seed=0)
    edit(core, pos=[[1, 4]])
    res = step1(core, 1, 1)
    assert res.terminated[0] and res.reward[0] == 0 and res.episode["battle_won"][0] == 0
    assert res.final_obs[0].tolist() == [[0.0], [3.0]] and res.obs[0, :, 0].min() >= 1  # auto-reset
    core.reset(seed=0)
    for _t in range(16):
        res = step1(core, 2, 2)
    assert res.truncated[0] and not res.terminated[0] and res.episode["length"][0] == 16


# ---- MACF (spec section 3) ---------------------------------------------------------------------------------
def test_macf_action_grid():
    assert len(ACCELERATIONS) == 21 and not np.any(ACCELERATIONS == 0)
    assert ACCELERATIONS[0] == -1.0 and ACCELERATIONS[20] == pytest.approx(19 / 21)
    assert ACCELERATIONS[10] == pytest.approx(-1 / 21) and ACCELERATIONS[11] == pytest.approx(1 / 21)


def test_macf_first_step_full_throttle():
    core = E.make_batched("macf", 1)
    core.reset(seed=0)
    res = step1(core, 20, 20)
    a = (2 / 21) * 20 + (-1)
    x = 0.0 + 0.0 * 0.1 + 0.5 * a * 0.1 * 0.1  # = 0.0045238...
    expected = -1.0 - abs(x - 2.5) - abs(x - 2.5) + 1.0  # both cars at the same spot: proximity bonus
    assert res.reward[0] == expected and res.reward[0] == pytest.approx(-4.990952380952381, abs=1e-12)
    assert res.state[0].tolist() == [x, a * 0.1, x, a * 0.1]


def test_macf_cap_split_step():
    core = E.make_batched("macf", 1)
    core.reset(seed=0)
    # v = 1.75, a = 19/21: (1.8-1.75)/a = 0.05526 -> t1 = 0.06, t2 = 0.04 (hand-worked)
    edit(core, x=[[0.0, -5.0]], v=[[1.75, 0.0]])
    step1(core, 20, 10)
    a = 19 / 21
    st = core.get_state()
    assert st["v"][0, 0] == 1.8
    assert st["x"][0, 0] == pytest.approx(1.75 * 0.06 + 0.5 * a * 0.06**2 + 1.8 * 0.04, abs=1e-15)
    assert st["x"][0, 0] == pytest.approx(0.178628571428571, abs=1e-12)
    # half to even: with k = 11 and this v, ((1.8 - v)/a)*100 is exactly 2.5, so t1 = 0.02 (not 0.03)
    v, a = 1.7988095238095239, ACCELERATIONS[11]
    assert ((1.8 - v) / a) * 100 == 2.5
    edit(core, x=[[0.0, -5.0]], v=[[v, 0.0]], reached=[[False, False]])
    step1(core, 11, 10)
    assert core.get_state()["x"][0, 0] == 0.0 + (v * 0.02 + 0.5 * a * 0.02 * 0.02) + (1.8 * (0.1 - 0.02))
    # no lower speed bound: full braking from rest keeps going backwards
    core.reset(seed=0)
    for _ in range(30):
        step1(core, 0, 0)
    assert np.allclose(core.get_state()["v"], -3.0)


def test_macf_crash_frequency_at_the_cap():
    B, T = 1000, 100
    core = E.make_batched("macf", B)
    core.reset(seed=11)
    edit(core, x=np.full((B, 2), -1000.0), v=np.full((B, 2), 1.8))
    rewards = np.zeros(B)
    for _ in range(T):
        rewards += core.step(np.full((B, 2), 20)).reward
    st = core.get_state()
    n = 2 * B * T
    p = 0.4 * (1.8 - 1.0)
    assert np.all(st["v"] == 1.8) and st["overspeed"].sum() == n
    assert abs(st["crashes"].sum() / n - p) < 4 * np.sqrt(p * (1 - p) / n)
    # reversing faster than -1 is overspeed but never a crash
    core.reset(seed=11)
    edit(core, x=np.full((B, 2), 1000.0), v=np.full((B, 2), -1.5))
    for _ in range(10):
        core.step(np.full((B, 2), 10))
    st = core.get_state()
    assert st["overspeed"].sum() == 2 * B * 10 and st["crashes"].sum() == 0


def test_macf_observation_masking_beyond_range():
    core = E.make_batched("macf", 1)
    core.reset(seed=0)
    edit(core, x=[[0.0, 0.3]], v=[[0.5, -0.25]])  # exactly 0.3 apart: visible (the test is > 0.3)
    obs, state = core.observations()
    assert obs[0].tolist() == [[0.0, 0.5, 0.3, -0.25]] * 2 and state[0].tolist() == [0.0, 0.5, 0.3, -0.25]
    edit(core, x=[[1.0, 1.3]])  # 1.3 - 1.0 = 0.30000000000000004 in float64: masked, as in the original
    obs, state = core.observations()
    assert obs[0].tolist() == [[1.0, 0.5, 0.0, 0.0], [0.0, 0.0, 1.3, -0.25]]
    assert state[0].tolist() == [1.0, 0.5, 1.3, -0.25]


def test_macf_reach_snap_and_completion():
    core = E.make_batched("macf", 1)
    core.reset(seed=0)
    edit(core, x=[[2.5, 0.0]], v=[[0.0, 0.0]])
    res = step1(core, 10, 10)  # car 0 drifts to 2.49976: inside the window -> +5, not yet snapped
    a = ACCELERATIONS[10]
    x0, x1 = 2.5 + 0.0 * 0.1 + 0.5 * a * 0.1 * 0.1, 0.0 + 0.0 * 0.1 + 0.5 * a * 0.1 * 0.1
    assert res.reward[0] == -1.0 - abs(x0 - 2.5) + 5.0 - abs(x1 - 2.5)
    assert res.state[0, 0] == x0 and res.state[0, 1] == a * 0.1
    res = step1(core, 20, 10)  # snapped now; the action of car 0 is ignored; no second bonus
    assert res.state[0, :2].tolist() == [2.5, 0.0]
    assert res.reward[0] == -1.0 - 0.0 - abs(res.state[0, 2] - 2.5)
    edit(core, x=[[2.5, 2.5]], v=[[0.0, 0.0]])
    res = step1(core, 0, 10)  # car 1 reaches: +5, proximity +1, completion +10
    x1 = 2.5 + 0.0 * 0.1 + 0.5 * a * 0.1 * 0.1
    assert res.terminated[0] and res.reward[0] == -1.0 - 0.0 - abs(x1 - 2.5) + 5.0 + 1.0 + 10.0
    assert res.episode["reached"][0] == 2 and res.obs[0].tolist() == [[0.0] * 4] * 2  # auto-reset to rest


def test_macf_both_reach_on_the_limit_step_is_a_termination():
    core = E.make_batched("macf", 1)
    core.reset(seed=0)
    edit(core, x=[[2.5, 2.5]], v=[[0.0, 0.0]], t=[199])
    res = step1(core, 10, 10)
    assert res.terminated[0] and not res.truncated[0] and res.episode["length"][0] == 200


# ---- one core, two faces; seeding; checkpoints -------------------------------------------------------------
@pytest.mark.parametrize("name,params", CONFIGS, ids=IDS)
def test_batched_core_equals_faces(name, params):
    B, seeds = 3, [5, 17, 2**40 + 3]
    core = E.make_batched(name, B, **params)
    faces = [E.make(name, **params) for _ in range(B)]
    obs, state = core.reset(seed=seeds)
    for b, f in enumerate(faces):
        o, _ = f.reset(seed=seeds[b])
        assert np.array_equal(np.stack(list(o.values())), obs[b]) and np.array_equal(f.state(), state[b])
    rng = np.random.default_rng(1)
    episodes = 0
    for _ in range(3 * core.episode_limit):
        actions = rng.integers(0, core.n_actions, (B, core.n_agents))
        res = core.step(actions)
        for b, f in enumerate(faces):
            o, r, term, trunc, info = f.step({a: actions[b, i] for i, a in enumerate(f.agents)})
            assert np.array_equal(np.stack(list(o.values())), res.final_obs[b])
            assert r["agent_0"] == res.reward[b] and term["agent_0"] == res.terminated[b]
            assert trunc["agent_0"] == res.truncated[b] and np.array_equal(f.state(), res.final_state[b])
            if not f.agents:
                episodes += 1
                assert info["agent_0"]["episode"] == {m: res.episode[m][b] for m in core.metric_names}
                o, _ = f.reset()
                assert np.array_equal(np.stack(list(o.values())), res.obs[b])
                assert np.array_equal(f.state(), res.state[b])
    assert episodes >= B


@pytest.mark.parametrize("name", E.ENV_NAMES)
def test_seeding(name):
    a, b = E.make_batched(name, 1), E.make_batched(name, 1)
    rng = np.random.default_rng(0)
    acts = rng.integers(0, a.n_actions, (60, 1, a.n_agents))
    assert all(np.array_equal(x, y) for x, y in zip(a.reset(seed=9), b.reset(seed=9)))
    for act in acts:
        ra, rb = a.step(act), b.step(act)
        assert np.array_equal(ra.obs, rb.obs) and np.array_equal(ra.reward, rb.reward)
    # an int seed for B copies: copy 0 is the B = 1 episode; the other copies get their own streams
    many, one = E.make_batched(name, 4), E.make_batched(name, 1)
    obs_many, _ = many.reset(seed=9)
    obs_one, _ = one.reset(seed=9)
    assert np.array_equal(obs_many[0], obs_one[0])
    keys = many.get_state()["key"]
    assert len(set(keys.tolist())) == 4


def test_different_seeds_give_different_episodes():
    core = E.make_batched("hallway_group", 2)
    obs, _ = core.reset(seed=[1, 2])
    assert not np.array_equal(obs[0], obs[1]) or not np.array_equal(core.reset(seed=[3, 4])[0][0], obs[0])
    o1, _ = core.reset(seed=[1, 2])
    assert np.array_equal(o1, obs)


@pytest.mark.parametrize("name,params", CONFIGS, ids=IDS)
def test_get_state_set_state_round_trip(name, params):
    core = E.make_batched(name, 8, **params)
    core.reset(seed=4)
    rng = np.random.default_rng(2)
    for _ in range(37):
        core.step(rng.integers(0, core.n_actions, (8, core.n_agents)))
    snap = core.get_state()
    acts = rng.integers(0, core.n_actions, (2 * core.episode_limit, 8, core.n_agents))

    def run(env):
        out = []
        for act in acts:
            r = env.step(act)
            out.append(
                (
                    r.obs.copy(),
                    r.reward.copy(),
                    r.terminated.copy(),
                    r.truncated.copy(),
                    {k: v.copy() for k, v in r.episode.items()},
                )
            )
        return out

    first = run(core)
    core.set_state(snap)
    fresh = E.make_batched(name, 8, **params)
    fresh.set_state(snap)
    for other in (run(core), run(fresh)):
        for x, y in zip(first, other):
            assert all(np.array_equal(p, q) for p, q in zip(x[:4], y[:4]))
            assert all(np.array_equal(x[4][k], y[4][k]) for k in x[4])
    with pytest.raises(ValueError, match="shape"):
        E.make_batched(name, 3, **params).set_state(snap)


# ---- validation -----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "name,params,needle",
    [
        ("hallway_group", {"lengths": [3, 0, 4, 6, 10]}, "lengths"),
        ("hallway_group", {"lengths": [3, 5]}, "group_ids"),
        ("hallway_group", {"group_ids": [0, 0, 2, 2, 2]}, "group_ids"),
        ("hallway_group", {"group_ids": [0, 0, -1, 1, 1]}, "group_ids"),
        ("hallway_group", {"episode_limit": 0}, "episode_limit"),
        ("hallway_group", {"episode_limit": 2.5}, "episode_limit"),
        ("hallway_group", {"reward": float("nan")}, "reward"),
        ("hallway_group", {"simultaneous": "fixed"}, "simultaneous"),
        ("hallway_group", {"n_agents": 5}, "n_agents"),
        ("hallway_group", {"foo": 1}, "foo"),
        ("hallway", {"lengths": []}, "lengths"),
        ("hallway", {"group_ids": [0, 0]}, "group_ids"),
        ("macf", {"episode_limit": -3}, "episode_limit"),
        ("macf", {"n_agents": 3}, "n_agents"),
        ("nope", {}, "unknown environment"),
    ],
)
def test_bad_parameters_raise(name, params, needle):
    for build in (E.make, E.spec, lambda n, **p: E.make_batched(n, 2, **p)):
        with pytest.raises(ValueError, match=needle):
            build(name, **params)


def test_bad_calls_raise():
    core = E.make_batched("macf", 2)
    core.reset(seed=0)
    with pytest.raises(ValueError, match="actions"):
        core.step(np.zeros((2, 3), dtype=int))
    with pytest.raises(ValueError, match="actions"):
        core.step(np.full((2, 2), 21))
    with pytest.raises(ValueError, match="num_envs"):
        E.make_batched("macf", 0)
    with pytest.raises(ValueError, match="seed"):
        core.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="render_mode"):
        E.make("macf", render_mode="human")


def macf_reference_step(x, v, reached, k, u):
    """Spec 3.3/3.3a for one copy, written as the original's scalar loop (pure Python floats)."""
    r = -1.0
    for i in range(2):
        if reached[i]:
            x[i], v[i] = 2.5, 0.0
            continue
        a = (2 / 21) * k[i] + (-1)
        if v[i] + a * 0.1 >= 1.8:
            t1 = float(np.round(((1.8 - v[i]) / a) * 100)) / 100
            t2 = 0.1 - t1
            x[i] = x[i] + (v[i] * t1 + 0.5 * a * t1 * t1) + (1.8 * t2)
            v[i] = 1.8
        else:
            x[i] = x[i] + v[i] * 0.1 + 0.5 * a * 0.1 * 0.1
            v[i] = v[i] + a * 0.1
    for i in range(2):
        r -= abs(x[i] - 2.5)
        if not reached[i] and abs(x[i] - 2.5) < 0.01:
            reached[i] = True
            r += 5
        if abs(v[i]) > 1 and u[i] <= 0.4 * (v[i] - 1):
            r -= 1
    if abs(x[0] - x[1]) <= 0.3:
        r += 1
    done = all(reached)
    if done:
        r += 10
    return r, done


def test_macf_matches_a_scalar_reference_bit_for_bit():
    from mask.envs import rng as R

    core = E.make_batched("macf", 1)
    core.reset(seed=123)
    gen = np.random.default_rng(5)
    x, v, reached = [0.0, 0.0], [0.0, 0.0], [False, False]
    reaches = crashes = caps = 0
    for t in range(3000):
        mode = (t // 50) % 3  # random, full throttle, a braking controller aimed at the goal
        if mode == 0:
            k = gen.integers(0, 21, 2)
        elif mode == 1:
            k = np.array([20, 19])
        else:
            k = np.array([0 if xi + vi * abs(vi) / 2 > 2.5 else 20 for xi, vi in zip(x, v)])
        st = core.get_state()
        u = R.uniform(st["key"], st["counter"], 2)[0]
        res = core.step(k[None])
        before = sum(reached)
        r, done = macf_reference_step(x, v, reached, k, u)
        assert res.reward[0] == r and res.terminated[0] == done
        reaches += sum(reached) - before
        caps += v.count(1.8)
        crashes += int(core.get_state()["crashes"][0] > st["crashes"][0])
        if done or res.truncated[0]:
            x, v, reached = [0.0, 0.0], [0.0, 0.0], [False, False]
        else:
            assert res.state[0].tolist() == [x[0], v[0], x[1], v[1]]
    assert reaches > 0 and crashes > 0 and caps > 0  # every branch was exercised


# ---- calibration against the numbers measured on the original code ---------------------------------------
def first_episodes(name, num_envs, policy, **params):
    """Metrics of the first episode of each of ``num_envs`` copies under ``policy(rng, core)``."""
    core = E.make_batched(name, num_envs, **params)
    core.reset(seed=1)
    gen = np.random.default_rng(0)
    out = {m: np.full(num_envs, np.nan) for m in core.metric_names}
    for _ in range(core.episode_limit):
        res = core.step(policy(gen, core))
        fresh = (res.terminated | res.truncated) & np.isnan(out["length"])
        for m, values in out.items():
            values[fresh] = res.episode[m][fresh]
    return out


def uniform_policy(gen, core):
    return gen.integers(0, core.n_actions, (core.num_envs, core.n_agents))


def test_calibration_random_actions_hallway():
    # spec 1.6: win rate ~0.0098 on [6, 6] (20k episodes); 2.7: mean return 0.022 (5,000 episodes)
    won = first_episodes("hallway", 20_000, uniform_policy)["battle_won"]
    se = np.sqrt(2 * 0.0098 * (1 - 0.0098) / 20_000)  # both estimates have this sampling error
    assert abs(won.mean() - 0.0098) < 4 * se
    ret = first_episodes("hallway_group", 20_000, uniform_policy)["return"]
    se = np.sqrt(ret.var() / 20_000 + ret.var() / 5_000)
    assert abs(ret.mean() - 0.022) < 4 * se


def test_calibration_macf_constant_actions():
    # spec 3.8: constant k = 10 drifts backwards with return -2279 (deterministic: no overspeed forward)
    m = first_episodes("macf", 1, lambda g, c: np.full((1, 2), 10))
    assert m["return"][0] == pytest.approx(-2279.38, abs=0.01) and m["crashes"][0] == 0
    # constant k = 20: return -5804 with 110 crashes in one episode of the original
    m = first_episodes("macf", 200, lambda g, c: np.full((200, 2), 20))
    assert abs(m["crashes"].mean() - 110) < 4 * m["crashes"].std() and abs(m["return"].mean() + 5804) < 40
