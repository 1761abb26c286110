"""Replay buffer D (host memory, numpy): the data layer every agent reads from.

``sample(n)`` gives plain minibatches (model-free learners); ``model_batches`` gives the
ensemble's per-member minibatches with their bootstrap weights; ``start_states`` gives
real states to start imagined rollouts from.
"""

from __future__ import annotations

import numpy as np

from case_rl.errors import DataError, InputError

FIELDS = ("obs", "act", "reward", "cost", "obs_cost", "terminated", "next_obs", "policy_act")


class ReplayBuffer:
    """Transitions (s_t, a_t, r_t, I(s_{t+1}), I(s_t), d_t, s_{t+1}, a_t^pi).

    ``act`` is the applied action; ``policy_act`` the task policy's proposal, which differs
    where a safety mechanism replaced it (Recovery RL's task policy learns from it).
    ``cost`` is the cost the env reported for the step (the state after it);
    ``obs_cost`` is I(s_t), used to pick the safe start states of eq. (3). Each
    transition gets a Poisson(1) weight per ensemble member when it is added: member i
    trains on its own fixed bootstrap resample of D.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, members: int,
                 rng: np.random.Generator):
        self.capacity, self.size, self.ptr = capacity, 0, 0
        self.added = 0  # transitions ever added (size stops at capacity)
        self.rng = rng
        f32 = np.float32
        self.data = {
            "obs": np.zeros((capacity, obs_dim), f32), "act": np.zeros((capacity, act_dim), f32),
            "reward": np.zeros((capacity,), f32), "cost": np.zeros((capacity,), f32),
            "obs_cost": np.zeros((capacity,), f32), "terminated": np.zeros((capacity,), f32),
            "next_obs": np.zeros((capacity, obs_dim), f32),
            "policy_act": np.zeros((capacity, act_dim), f32),
        }
        self.boot = np.zeros((capacity, members), f32)

    def add_episode(self, episode: dict[str, np.ndarray]) -> None:
        """Append an episode's transitions; without ``policy_act`` the applied actions are
        the proposals (nothing replaced them)."""
        if "policy_act" not in episode:
            episode = {**episode, "policy_act": episode["act"]}
        n = len(episode["obs"])
        for k in FIELDS:
            if len(episode[k]) != n:
                raise InputError(f"episode field {k!r} has {len(episode[k])} rows, expected {n}")
        idx = (self.ptr + np.arange(n)) % self.capacity
        for k in FIELDS:
            self.data[k][idx] = episode[k]
        self.boot[idx] = self.rng.poisson(1.0, size=(n, self.boot.shape[1]))
        self.ptr = int((self.ptr + n) % self.capacity)
        self.size = int(min(self.size + n, self.capacity))
        self.added += n

    def view(self, key: str) -> np.ndarray:
        return self.data[key][: self.size]

    def sample(self, n: int, batches: int | None = None) -> dict[str, np.ndarray]:
        """``n`` transitions drawn uniformly with replacement ([batches, n, ...] when
        ``batches`` is given: a whole update phase in one host->device copy)."""
        if self.size == 0:
            raise DataError("sample() on an empty replay buffer")
        shape = (n,) if batches is None else (batches, n)
        idx = self.rng.integers(0, self.size, size=shape)
        return {k: self.data[k][idx] for k in FIELDS}

    def model_batches(self, updates: int, members: int, batch: int):
        """[updates, members, batch, ...] minibatches (independent per member) + weights."""
        idx = self.rng.integers(0, self.size, size=(updates, members, batch))
        batches = {k: self.data[k][idx] for k in FIELDS if k != "policy_act"}
        weights = self.boot[idx, np.arange(members)[None, :, None]]
        return batches, weights

    def start_states(self, updates: int, n: int, safe_only: bool, with_costs: bool = False):
        """[updates, n, obs] real states; with ``safe_only`` only states with I(s) = 0;
        with ``with_costs`` also their I(s) ([updates, n])."""
        if safe_only:
            pool = np.flatnonzero(self.view("obs_cost") == 0.0)
            if pool.size == 0:
                raise DataError("no safe state (I(s) = 0) in the replay buffer to start "
                                   "the actor's rollouts from")
        else:
            pool = np.arange(self.size)
        idx = pool[self.rng.integers(0, pool.size, size=(updates, n))]
        if with_costs:
            return self.data["obs"][idx], self.data["obs_cost"][idx]
        return self.data["obs"][idx]

    def state_dict(self) -> dict:
        out = {k: self.view(k).copy() for k in FIELDS}
        out.update(boot=self.boot[: self.size].copy(), ptr=self.ptr, size=self.size,
                   added=self.added)
        return out

    def load_state_dict(self, state: dict) -> None:
        n = int(state["size"])
        for k in FIELDS:
            # a checkpoint from before policy_act existed: CASE applied or filtered the
            # policy's action and never read the proposal, so the applied one stands in
            self.data[k][:n] = state[k] if k in state else state["act"]
        self.boot[:n] = state["boot"]
        self.size, self.ptr = n, int(state["ptr"])
        # a checkpoint from before the count existed had never wrapped (size < capacity)
        self.added = int(state["added"]) if "added" in state else n
