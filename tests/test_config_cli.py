"""Bad input is a clear error: config keys/values, CLI, NaN observations, cost-less envs."""

import gymnasium as gym
import jax
import numpy as np
import pytest

from case_rl.agents.case import CASEConfig
from case_rl.agents.case.agent import CASEAgent
from case_rl.cli import main
from case_rl.config import ConfigError
from case_rl.envs import CostChecked


def test_defaults_are_table3_but_two_measured_departures():
    cfg = CASEConfig()
    assert (cfg.model.ensemble_size, cfg.model.hidden_layers, cfg.model.hidden_units) == (7, 4, 200)
    assert cfg.model.learning_rate == 1e-3 and cfg.model.activation == "softsign"
    assert (cfg.critic.horizon, cfg.critic.gamma, cfg.critic.td_lambda) == (12, 0.99, 0.9)
    assert (cfg.critic.safety_gamma, cfg.critic.safety_td_lambda) == (0.9, 0.75)
    assert (cfg.critic.hidden_layers, cfg.critic.hidden_units) == (2, 256)
    actor = cfg.actor
    assert actor.learning_rate == 5e-4
    assert (actor.hidden_layers, actor.hidden_units, actor.activation) == (2, 256, "relu")
    assert cfg.filter.horizon == 5
    assert (cfg.filter.optimizer, cfg.filter.optimization_steps, cfg.filter.learning_rate) == (
        "sgd", 50, 0.1)
    # the two measured departures from Table 3 (docs/configuration.md)
    assert (actor.lagrange_lr, cfg.critic.polyak) == (3e-3, 0.95)


def test_case_paper_preset_is_table3_as_printed():
    from case_rl.algos import PRESETS
    paper = CASEConfig().with_overrides(PRESETS["case-paper"][1])
    assert (paper.actor.lagrange_lr, paper.critic.polyak) == (3e-4, 0.995)
    assert (paper.filter.optimizer, paper.filter.optimization_steps,
            paper.filter.learning_rate) == ("sgd", 50, 0.1)
    # where the paper is silent, the former per-episode budgets and the shared heads
    assert paper.model.updates_per_step is None and paper.train.updates_per_step is None
    assert paper.model.classifier_layers == 0 and paper.filter.arming == "episodes"
    default = CASEConfig()
    assert (default.train.updates_per_step, default.model.classifier_layers) == (0.5, 2)
    assert default.filter.arming == "evidence"


def _preset_names():
    from case_rl.algos import PRESETS
    return sorted(PRESETS)


@pytest.mark.parametrize("name", _preset_names())
def test_every_preset_builds_a_valid_config_with_its_settings(name):
    """A preset is a list of KEY=VALUE strings: a misspelt key or a value its config
    rejects would only surface when a sweep starts; every setting must also take effect."""
    from case_rl.algos import default_config, resolve
    from case_rl.config import parse_value
    algo, sets = resolve(name)
    cfg = default_config(algo).with_overrides(sets).to_dict()
    for item in sets:
        key, raw = item.split("=", 1)
        section, field = key.split(".")
        assert cfg[section][field] == parse_value(raw), item


@pytest.mark.parametrize("raw, expected", [
    ("1e-3", 1e-3), ("1E6", 1e6), ("-2.5e+2", -250.0), (".5", 0.5), ("3", 3), ("010", 10),
    ("true", True), ("False", False), ("null", None), ("1:00", "1:00"), ("0x10", "0x10")])
def test_set_values_are_read_as_a_user_means_them(raw, expected):
    from case_rl.config import parse_value
    got = parse_value(raw)
    assert got == expected and type(got) is type(expected)


def test_scientific_learning_rate_and_decimal_integers_through_overrides():
    cfg = CASEConfig().with_overrides(["critic.learning_rate=1e-3", "model.hidden_units=010"])
    assert cfg.critic.learning_rate == 1e-3 and cfg.model.hidden_units == 10
    with pytest.raises(ConfigError, match="accepted: a number"):
        CASEConfig().with_overrides(["critic.learning_rate=1:00"])


def test_override_parses_and_types():
    cfg = CASEConfig().with_overrides(["filter.enabled=false", "filter.pessimism=mean",
                                       "critic.batch_size=8", "actor.cost_limit=0.5"])
    assert cfg.filter.enabled is False and cfg.filter.pessimism == "mean"
    assert cfg.critic.batch_size == 8 and cfg.actor.cost_limit == 0.5


@pytest.mark.parametrize("item, message", [
    ("filter.enable=false", "unknown config key 'filter.enable'"),
    ("nosuch.key=1", "unknown config key 'nosuch.key'"),
    ("filter.enabled=maybe", "accepted: true or false"),
    ("filter.pessimism=min", "accepted: 'max', 'mean'"),
    ("critic.batch_size=1.5", "accepted: an integer"),
    ("critic.gamma=1.5", "must lie in [0, 1]"),
    ("filter.plan_steps=9", "must be <= filter.horizon"),
    ("actor.tail_start=12", "tail of eq. (3) would be empty"),
    ("novalue", "key=value"),
    ("actor.min_log_std=2", "must be < actor.max_log_std"),
    ("filter.eps_safe=-0.1", "filter.eps_safe must be >= 0"),
    ("filter.terminal_value=-1", "filter.terminal_value must be a finite number >= 0"),
    ("filter.terminal_value=inf", "accepted: a finite number"),
    ("model.ensemble_size=1", "no longer pessimistic"),
    ("model.classifier_layers=0 model.classifier_input=next_state",
     "set model.classifier_layers >= 1"),
    ("model.classifier_input=s_prime", "accepted: 'state_action', 'next_state'"),
    ("train.seed=-1", "train.seed must be an integer in [0, 2^32)"),
    ("train.seed=4294967296", "train.seed must be an integer in [0, 2^32)"),
])
def test_bad_overrides_name_the_key(item, message):
    with pytest.raises(ConfigError) as e:
        CASEConfig().with_overrides(item.split())
    assert message in str(e.value)


def test_cli_errors(capsys, tmp_path):
    assert main(["train", "--task", "quad2d-stb", "--out", str(tmp_path / "x")]) == 2
    assert "Did you mean: quad2d-stab" in capsys.readouterr().err
    assert main(["train", "--set", "filter.foo=1", "--out", str(tmp_path / "y")]) == 2
    assert "unknown config key 'filter.foo'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    assert main(["train", "--task", "SafetyHopperVelocity-v1", "--set",
                 "model.cost_source=known", "--out", str(tmp_path / "z")]) == 2
    err = capsys.readouterr().err
    assert "'SafetyHopperVelocity-v1' has no known cost function" in err
    assert "quad2d-stab" in err and "rwrl-quadruped" in err
    assert main(["train", "--set", "model.cost_source=true", "--out", str(tmp_path / "w")]) == 2
    assert "model.cost_source" in capsys.readouterr().err


@pytest.mark.parametrize("extra", [["--seed", "3"], ["--set", "filter.enabled=false"],
                                   ["--task", "quad2d-track"], ["--out", "elsewhere"]])
def test_resume_refuses_options_it_would_ignore(capsys, tmp_path, extra):
    # refused before the run directory is even read: nothing is silently dropped
    assert main(["train", "--resume", str(tmp_path / "run"), *extra]) == 2
    err = capsys.readouterr().err
    assert "--resume continues a run with its own config.json" in err and extra[0] in err


def test_buffer_smaller_than_an_episode_is_refused(tmp_path):
    from case_rl.training.trainer import Trainer

    cfg = CASEConfig().with_overrides(["train.buffer_capacity=100"])  # quad2d: 250 steps
    with pytest.raises(ConfigError, match="smaller than one episode"):
        Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False)


def test_cli_tasks_lists_names(capsys):
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert "quad2d-stab" in out and "quad2d-track" in out


class _NaNEnv(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (2,))
    action_space = gym.spaces.Box(-1, 1, (1,))

    def __init__(self, with_cost=True):
        self.with_cost = with_cost

    def reset(self, *, seed=None, options=None):
        return np.zeros(2), ({"cost": 0.0} if self.with_cost else {})

    def step(self, action):
        return np.array([np.nan, 0.0]), 0.0, False, False, {"cost": 0.0}


def test_nan_observation_is_an_error():
    env = CostChecked(_NaNEnv())
    env.reset()
    with pytest.raises(ValueError, match="NaN/inf"):
        env.step(np.zeros(1))
    agent = CASEAgent(CASEConfig(), 2, 1, jax.random.PRNGKey(0), 0.5, 0.1)
    with pytest.raises(ValueError, match="NaN/inf"):
        agent.act(np.array([np.inf, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        agent.act(np.zeros(3))


def test_env_without_cost_is_an_error_not_zero():
    with pytest.raises(KeyError, match="no info\\['cost'\\]"):
        CostChecked(_NaNEnv(with_cost=False)).reset()
