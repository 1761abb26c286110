"""The model's training phase after an episode, shared by CASE and the model-based
baselines: refit the normaliser on D, then bootstrap-weighted NLL steps (appendix B)."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.config import ModelConfig
from case_rl.core.checks import all_finite
from case_rl.errors import TrainingDivergedError
from case_rl.models.dynamics import fit_stats, member_nll, model_train

EXTREME_DATA = 1e12  # rewards or observations beyond this overflow any network's update
MODEL_CHUNK = 50  # model steps per jitted call when model.updates_per_step is set

_model_train = eqx.filter_jit(model_train)
_all_finite = eqx.filter_jit(all_finite)
_member_nll = eqx.filter_jit(member_nll)


@eqx.filter_jit
def keep_improved(best, new, improved):
    """Member i of ``new`` where ``improved[i]``, else of ``best`` (array leaves have the
    ensemble axis first)."""
    b_arr, static = eqx.partition(best, eqx.is_array)
    n_arr, _ = eqx.partition(new, eqx.is_array)
    pick = jax.tree_util.tree_map(
        lambda b, n: jnp.where(improved.reshape((-1,) + (1,) * (b.ndim - 1)), n, b),
        b_arr, n_arr)
    return eqx.combine(pick, static)


class HeldOut:
    """The early stop of a model phase: each member scored on the rows its bootstrap
    left out; the best snapshot per member is kept, the phase's start included."""

    def __init__(self, net, stats, buffer, cfg: ModelConfig):
        batch, mask, counts = buffer.out_of_bag(cfg.ensemble_size, cfg.holdout_rows)
        self.batch = {k: jnp.asarray(v) for k, v in batch.items()}
        self.mask, self.stats, self.cfg = jnp.asarray(mask), stats, cfg
        # a member with no held-out row yet cannot be scored: it always takes the new step
        self.unscored = jnp.asarray(counts == 0)
        self.best_net, self.best = net, self.score(net)
        self.since = 0  # chunks since any member improved

    def score(self, net):
        return _member_nll(net, self.stats, self.batch, self.mask, self.cfg)

    def step(self, net) -> bool:
        """Takes the chunk's result; True when the phase should stop."""
        nll = self.score(net)
        improved = (nll < self.best) | self.unscored
        self.best_net = keep_improved(self.best_net, net, improved)
        self.best = jnp.where(improved, nll, self.best)
        self.since = 0 if bool(jnp.any(improved)) else self.since + 1
        return self.since >= self.cfg.early_stopping_patience


def owed_chunks(rate: float, added: int, new: int, chunk: int) -> list[int]:
    """The whole chunks of ``chunk`` steps that ``rate`` x (env steps so far) completed
    during the ``new`` env steps just collected (``added``: all ever collected): a budget
    per env step, run in fixed-size jitted calls, exact over a run."""
    due = math.floor(rate * added / chunk) - math.floor(rate * (added - new) / chunk)
    return [chunk] * due


def model_steps(cfg: ModelConfig, added: int, new: int) -> list[int]:
    """The model's NLL steps after an episode, as the lengths of the jitted calls that run
    them: ``[updates_per_episode]``; or, with ``updates_per_step`` r, the whole chunks of
    MODEL_CHUNK steps that r x (env steps so far) completed during the ``new`` steps of
    this episode (one compiled shape for every episode length; exact over a run).
    ``added``: transitions ever added to the buffer, this episode's included."""
    if cfg.updates_per_step is None:
        return [cfg.updates_per_episode]
    return owed_chunks(cfg.updates_per_step, added, new, MODEL_CHUNK)


def data_scale_hint(buffer) -> str:
    """A sentence when D holds rewards or observations of extreme magnitude (the data,
    not a learning rate, is then the cause of a divergence), else ""."""
    big = {k: float(np.max(np.abs(buffer.view(k)))) if buffer.size else 0.0
           for k in ("reward", "obs")}
    bad = [f"{'rewards' if k == 'reward' else 'observations'} reach |x| = {v:.3g}"
           for k, v in big.items() if v > EXTREME_DATA]
    return ("; the data are the cause: the replay buffer's " + " and ".join(bad) +
            ", which overflow the networks at any learning rate: rescale the env's outputs"
            ) if bad else ""


def train_model_phase(net, opt_state, buffer, cfg: ModelConfig, new: int):
    """(net, stats, opt_state, last NLL (nan when no step was due), steps taken), or
    TrainingDivergedError on a non-finite NLL or parameter. ``new``: the env steps of the
    episode just added."""
    stats = fit_stats(buffer.view("obs"), buffer.view("act"), buffer.view("next_obs"),
                      buffer.view("reward"))
    last, steps = float("nan"), 0
    chunks = model_steps(cfg, buffer.added, new)
    held = (HeldOut(net, stats, buffer, cfg)
            if cfg.early_stopping_patience is not None and chunks else None)
    for n in chunks:
        batches, weights = buffer.model_batches(n, cfg.ensemble_size, cfg.batch_size)
        windows = (buffer.model_windows(n, cfg.ensemble_size, cfg.rollout_batch,
                                        cfg.rollout_horizon)
                   if cfg.rollout_horizon > 1 else None)
        net_new, opt_new, losses = _model_train(net, opt_state, stats, batches, weights, cfg,
                                                windows)
        losses = np.asarray(losses)
        if not (np.all(np.isfinite(losses)) and bool(_all_finite(net_new))):
            raise TrainingDivergedError(
                "model: non-finite NLL or parameters after this episode's model update "
                "(the parameters also take model.rollout_horizon's open-loop term) "
                f"(last losses {losses[-3:]}); lower model.learning_rate "
                f"(now {cfg.learning_rate}){data_scale_hint(buffer)}")
        net, opt_state, last, steps = net_new, opt_new, float(losses[-1]), steps + n
        if held is not None and held.step(net):
            break
    if held is not None:
        net = held.best_net  # the optimiser's moments stay the last step's (as MBPO)
    return net, stats, opt_state, last, steps
