"""``train.random_steps``: the first episodes act uniformly over the action box (seed data
for the model), whole episodes, then pi_theta takes over."""

import numpy as np
import pytest
from conftest import TINY

from case_rl.agents.case.config import CASEConfig
from case_rl.algos import ALGORITHMS, default_config
from case_rl.config import ConfigError
from case_rl.training.trainer import Trainer


def test_seed_episodes_span_the_action_box_then_the_policy_acts(tmp_path):
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=240", "train.random_steps=60"])
    tr = Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False)
    tr.train()
    buf = tr.buffer
    act, ep = buf.view("act"), buf.episode[:buf.size]
    starts = {e: int(np.argmax(ep == e)) for e in np.unique(ep)}  # first row of each episode
    seeded = [e for e, row in starts.items() if row < 60]
    later = [e for e, row in starts.items() if row >= 60]
    assert seeded and later, (starts, "the run must have episodes on both sides of 60 steps")
    for e in seeded:  # uniform on [-1, 1]: mean |a| 0.5 (whole episodes, also past step 60)
        a = np.abs(act[ep == e])
        assert a.mean() > 0.35 and a.max() > 0.8, (e, a.mean(), a.max())
    # the young tanh-Gaussian policy (std ~0.14 at initialisation) acts near its mean
    young = np.abs(act[np.isin(ep, later)])
    assert young.mean() < 0.3, young.mean()


@pytest.mark.parametrize("algo", list(ALGORITHMS))
def test_every_algorithm_takes_seed_episodes_and_refuses_a_negative_count(algo):
    # the shared trainer acts the seed episodes, so every algorithm's config has the key
    assert default_config(algo).with_overrides(["train.random_steps=60"]).validate(
        ).train.random_steps == 60
    with pytest.raises(ConfigError, match="train.random_steps must be >= 0"):
        default_config(algo).with_overrides(["train.random_steps=-1"]).validate()


def test_seed_actions_keep_to_their_range_and_a_bad_range_is_refused(tmp_path):
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=120", "train.random_steps=60",
                                              "train.random_action_range=0.25"])
    tr = Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False)
    tr.train()
    act, ep = tr.buffer.view("act"), tr.buffer.episode[:tr.buffer.size]
    seeded = np.abs(act[ep == ep[0]])
    # uniform on [-0.25, 0.25]: within it, and spread over it (mean |a| 0.125)
    assert seeded.max() <= 0.25 and seeded.max() > 0.2, seeded.max()
    assert 0.09 < seeded.mean() < 0.16, seeded.mean()
    for bad in ("0", "1.5", "-0.5"):
        with pytest.raises(ConfigError, match=r"train.random_action_range must lie in \(0, 1\]"):
            CASEConfig().with_overrides([f"train.random_action_range={bad}"]).validate()


def _episode_actions(tr):
    act, ep = tr.buffer.view("act"), tr.buffer.episode[:tr.buffer.size]
    order = list(dict.fromkeys(ep.tolist()))  # episodes in the order they were collected
    return [np.abs(act[ep == e]) for e in order]


def test_seeding_ends_after_the_first_seed_episode_over_the_stop_rate(tmp_path):
    import csv
    import json

    base = TINY + ["train.random_steps=100000", "train.max_episode_steps=60"]
    # quad2d's uniform actions violate on most steps: a stop rate of 0 hands the first
    # episode to the policy at its first violating state and ends seeding
    cfg = CASEConfig().with_overrides(base + ["train.total_steps=240",
                                              "train.random_stop_rate=0"])
    tr = Trainer(cfg, tmp_path / "stop", show_progress=False, tensorboard=False)
    tr.train()
    rows = list(csv.DictReader(open(tmp_path / "stop" / "metrics.csv")))
    assert float(rows[0]["violation_rate"]) > 0, "the test needs a violating seed episode"
    acts = _episode_actions(tr)
    assert len(acts) >= 3, len(acts)
    first = tr.buffer.episode[:tr.buffer.size] == tr.buffer.episode[0]
    handover = int(np.argmax(tr.buffer.view("obs_cost")[first] > 0))  # first unsafe state
    assert handover >= 3, ("the test needs seed steps before the first violation", handover)
    assert acts[0][:handover].mean() > 0.35, acts[0][:handover].mean()  # uniform on the box
    assert acts[0][handover:].mean() < 0.3, acts[0][handover:].mean()  # the policy's
    assert all(a.mean() < 0.3 for a in acts[1:]), [a.mean() for a in acts]
    state = json.loads((tmp_path / "stop" / "checkpoint" / "state.json").read_text())
    assert state["seeding_stopped"] is True
    # a resumed run keeps seeding ended (its env steps are still below random_steps)
    cfg2 = CASEConfig().with_overrides(base + ["train.total_steps=360",
                                               "train.random_stop_rate=0"])
    tr2 = Trainer(cfg2, tmp_path / "stop", show_progress=False, tensorboard=False)
    tr2.train(resume=True)
    resumed = _episode_actions(tr2)[len(acts):]
    assert resumed and all(a.mean() < 0.3 for a in resumed), [a.mean() for a in resumed]
    # a stop rate no seed episode reaches: every episode before random_steps is a seed one
    cfg = CASEConfig().with_overrides(base + ["train.total_steps=240",
                                              "train.random_stop_rate=0.999"])
    tr = Trainer(cfg, tmp_path / "keep", show_progress=False, tensorboard=False)
    tr.train()
    assert all(a.mean() > 0.35 for a in _episode_actions(tr)), "all seed episodes"
    for bad in ("1", "-0.1"):
        with pytest.raises(ConfigError, match=r"train.random_stop_rate must lie in \[0, 1\)"):
            CASEConfig().with_overrides([f"train.random_stop_rate={bad}"]).validate()


def test_task_seed_budget_is_tdmpc2s_five_episodes_at_least_1000_steps(tmp_path):
    train = CASEConfig().with_overrides(["train.random_steps=task"]).validate().train
    assert train.seed_steps(1000) == 5000 and train.seed_steps(100) == 1000
    capped = CASEConfig().with_overrides(["train.random_steps=task",
                                          "train.max_episode_steps=300"]).validate().train
    assert capped.seed_steps(1000) == 1500  # the episode length as the run caps it
    assert CASEConfig().with_overrides(["train.random_steps=70"]).train.seed_steps(1000) == 70
    with pytest.raises(ConfigError, match="accepted: an integer, or 'task'"):
        CASEConfig().with_overrides(["train.random_steps=all"])
    # a run with "task" seeds its first 1 000 steps on quad2d (episodes capped at 60 steps
    # here: max(1000, 300)), then the policy acts
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=1100", "train.random_steps=task",
                                              "train.max_episode_steps=60"])
    tr = Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False)
    tr.train()
    act, ep = tr.buffer.view("act"), tr.buffer.episode[:tr.buffer.size]
    order = list(dict.fromkeys(ep.tolist()))
    starts = np.cumsum([0] + [int((ep == e).sum()) for e in order])[:-1]
    seeded = [np.abs(act[ep == e]).mean() > 0.35 for e in order]
    assert seeded == [s < 1000 for s in starts], list(zip(starts, seeded))


def test_episodes_seed_budget_is_five_episodes_and_1000_steps_as_the_task_runs_them():
    train = CASEConfig().with_overrides(["train.random_steps=episodes"]).validate().train
    # 1 000-step episodes (no early end): the first five, as "task" would
    assert [train.seeding(1000 * k, k, 1000) for k in range(7)] == [True] * 5 + [False] * 2
    # 30-step falls (a walker): 1 000 steps, not 5 x the 1 000-step cap
    assert train.seeding(990, 33, 1000) and not train.seeding(1020, 34, 1000)
    # "task" on the same falls seeds to 5 000 steps
    task = CASEConfig().with_overrides(["train.random_steps=task"]).validate().train
    assert task.seeding(4990, 166, 1000) and not task.seeding(5000, 167, 1000)
    assert not CASEConfig().train.seeding(0, 0, 1000)  # 0: no seed episode


def test_the_handoff_counts_violating_states_and_a_nan_cost_as_one():
    from case_rl.training.trainer import SeedThenPolicy, UniformPolicy

    class Agent:  # records what it was asked
        def __init__(self):
            self.begun, self.seen = 0, []

        def begin_episode(self):
            self.begun += 1

        def observe_cost(self, cost):
            self.seen.append(cost)

        def act(self, obs, explore=True, use_filter=True):
            return np.zeros(2), np.zeros(2), None

    agent = Agent()
    seed = SeedThenPolicy(UniformPolicy(2, 0), agent, budget=1.0)
    seed.begin_episode()
    for cost in (0.0, 1.0, 0.0):  # one violating state: within the budget of 1
        seed.observe_cost(cost)
        assert np.abs(seed.act(None)[0]).max() > 0  # still uniform
    assert not seed.handed_over and agent.begun == 0 and agent.seen == []
    seed.observe_cost(float("nan"))  # the second counts, though it compares False with 0
    assert seed.handed_over and agent.begun == 1 and len(agent.seen) == 1
    assert np.all(seed.act(None)[0] == 0)  # the agent acts from here
    seed.begin_episode()  # a new seed episode starts uniform again
    assert not seed.handed_over
