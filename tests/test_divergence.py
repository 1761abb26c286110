"""A diverging update stops the run naming its component, and nothing non-finite reaches
a checkpoint, final_params.eqx, an export or a deployed action."""

import hashlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY

from case_rl.agents.case import CASEConfig
from case_rl.errors import CaseRLError, TrainingDivergedError
from case_rl.training.checkpoint import find, validate
from case_rl.training.trainer import Trainer


class SnapshotTrainer(Trainer):
    """Records the checkpoint's file hashes before every episode."""

    def train_episode(self):
        ckpt = find(self.out_dir)
        self.snapshot = None if ckpt is None else {
            f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in ckpt.iterdir()}
        return super().train_episode()


@pytest.mark.parametrize("key, component", [
    ("model.learning_rate", "model"),
    ("critic.learning_rate", "critics"),
    ("actor.learning_rate", "actor"),
    ("actor.lagrange_lr", "lambda"),
])
def test_divergence_names_component_and_keeps_last_checkpoint(tmp_path, key, component):
    # updates start after episode 2, so episode 1 has been checkpointed when they diverge
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=2000", f"{key}=1e30",
                                              "train.warmup_episodes=2",
                                              "actor.cost_limit=0.0"])
    trainer = SnapshotTrainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False)
    with pytest.raises(TrainingDivergedError, match=rf"diverged .*: {component}:") as err:
        trainer.train()
    assert isinstance(err.value, CaseRLError)
    assert not (tmp_path / "run" / "final_params.eqx").exists()
    ckpt = find(tmp_path / "run")
    assert ckpt is not None, "the run should have checkpointed the episode before"
    assert "last good checkpoint" in str(err.value)
    validate(ckpt)
    after = {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in ckpt.iterdir()}
    assert after == trainer.snapshot  # byte-identical to the checkpoint before the episode
    # the agent in memory is still the last finite one
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(
        eqx.filter(trainer.agent.params, eqx.is_array))]
    assert all(np.all(np.isfinite(x)) for x in leaves)


def test_lambda_above_its_bound_is_reported(tmp_path):
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=2000", "actor.lagrange_lr=1.0",
                                              "actor.cost_limit=0.0", "actor.max_lagrange=1e-6"])
    trainer = Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False)
    with pytest.raises(TrainingDivergedError, match="exceeds actor.max_lagrange"):
        trainer.train()


def test_export_refuses_non_finite_parameters(tmp_path):
    from conftest import tiny_run

    from case_rl.experiments.evaluate import load_agent
    from case_rl.experiments.export import export_agent

    run = tiny_run(tmp_path / "run", steps=80)
    final = run / "final_params.eqx"
    agent, _ = load_agent(run)
    bad = eqx.tree_at(lambda p: p.policy.layers[0].bias, agent.params,
                      jnp.full_like(agent.params.policy.layers[0].bias, jnp.nan))
    eqx.tree_serialise_leaves(final, bad)
    with pytest.raises(TrainingDivergedError, match="NaN/inf"):
        export_agent(run, tmp_path / "policy.zip")
    assert not (tmp_path / "policy.zip").exists()


def test_deploy_never_returns_a_non_finite_action():
    from case_rl.deploy import DeployedPolicy, DeployError

    class NaNDecision:  # stands in for a compiled decision whose parameters overflowed
        @staticmethod
        def call(obs):
            return (np.full(2, np.nan, np.float32), np.zeros(2, np.float32), np.bool_(False),
                    np.float32(0.0))

    policy = DeployedPolicy.__new__(DeployedPolicy)
    policy.meta, policy.obs_dim, policy.act_dim = {"task": "t"}, 3, 2
    policy._act = policy._policy = NaNDecision()
    with pytest.raises(DeployError, match="non-finite action"):
        policy.act(np.zeros(3))
