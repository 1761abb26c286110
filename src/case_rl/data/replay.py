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
        # which episode each row belongs to (-1: never written): the model's open-loop
        # windows (model_windows) must not run across an episode boundary
        self.episode = np.full(capacity, -1, np.int64)
        self.episodes = 0
        self._ctg = None  # realized_cost_to_go's cache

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
        self.episode[idx] = self.episodes
        self.episodes += 1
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

    def out_of_bag(self, members: int, n: int):
        """Member i's held-out rows: up to ``n`` rows drawn without replacement from those
        its bootstrap left out (Poisson weight 0, ~37 % of D), never in its training
        batches. [members, n, ...] arrays, a [members, n] mask (0 pads a member with fewer
        than ``n`` such rows) and each member's count of such rows."""
        out = self.boot[: self.size] == 0
        idx = np.zeros((members, n), np.int64)
        mask = np.zeros((members, n), np.float32)
        counts = out.sum(0)
        for i in range(members):  # once per model phase, not per step
            rows = np.flatnonzero(out[:, i])
            if len(rows) > n:
                rows = self.rng.choice(rows, n, replace=False)
            idx[i, :len(rows)], mask[i, :len(rows)] = rows, 1.0
        batch = {k: self.data[k][idx] for k in FIELDS if k != "policy_act"}
        return batch, mask, counts

    def model_windows(self, updates: int, members: int, n: int, horizon: int):
        """[updates, members, n] windows of ``horizon`` consecutive steps of one episode,
        for the model's open-loop loss: start states [..., obs], actions [..., K, act],
        true next states [..., K, obs] and a mask [..., K] that is 0 from the step where
        the window would leave its episode (a window starting near an episode's end is
        shorter; starts are uniform over D, so every transition is seen)."""
        if self.size == 0:
            raise DataError("model_windows() on an empty replay buffer")
        # a window ends at its episode's end and at the newest row: positions count from
        # the oldest row, so a window never wraps from the newest rows into the oldest
        # (which could carry the same episode id when one episode fills the buffer)
        oldest = self.ptr if self.size == self.capacity else 0
        pos = self.rng.integers(0, self.size, size=(updates, members, n))[..., None] + \
            np.arange(horizon)
        idx = (oldest + pos) % self.capacity
        start = idx[..., 0]
        mask = (self.episode[idx] == self.episode[start][..., None]) & (pos < self.size)
        idx = np.where(mask, idx, start[..., None])  # masked steps read a valid row
        return (self.data["obs"][start], self.data["act"][idx], self.data["next_obs"][idx],
                mask.astype(np.float32))

    def recent_rows(self, n: int) -> np.ndarray:
        """Rows of the last ``n`` transitions added (all of D when it holds fewer)."""
        n = min(n, self.size)
        return (self.ptr - n + np.arange(n)) % self.capacity

    def start_states(self, updates: int, n: int, safe_only: bool, with_costs: bool = False,
                     realized_gamma: float | None = None, recent: int | None = None,
                     intervened: float = 0.0):
        """[updates, n, obs] real states; with ``safe_only`` only states with I(s) = 0;
        with ``with_costs`` also their I(s) ([updates, n]); with ``realized_gamma`` also
        what followed them (:meth:`realized_cost_to_go`: G_t [updates, n], its tail
        discount [updates, n] and s_T [updates, n, obs]); with ``recent`` only among the
        last ``recent`` transitions added, or, where none of those is safe and
        ``safe_only``, among all of D; with ``intervened`` > 0 that share of each row's
        ``n`` states (rounded) from the pool's states where the applied action differs
        from ``policy_act`` (a filter acted), where the pool holds any. No extra random
        draws at ``intervened`` = 0."""
        pool = np.arange(self.size) if recent is None else np.sort(self.recent_rows(recent))
        if safe_only:
            safe = pool[self.data["obs_cost"][pool] == 0.0]
            if safe.size == 0 and recent is not None:  # the policy violates everywhere now
                safe = np.flatnonzero(self.view("obs_cost") == 0.0)
            if safe.size == 0:
                raise DataError("no safe state (I(s) = 0) in the replay buffer to start "
                                   "the actor's rollouts from")
            pool = safe
        idx = pool[self.rng.integers(0, pool.size, size=(updates, n))]
        k = int(round(intervened * n))
        if k > 0:
            acted = pool[np.any(self.data["act"][pool] != self.data["policy_act"][pool], -1)]
            if acted.size:
                idx[:, :k] = acted[self.rng.integers(0, acted.size, size=(updates, k))]
        out = (self.data["obs"][idx],)
        if with_costs:
            out += (self.data["obs_cost"][idx],)
        if realized_gamma is not None:
            ctg, disc, end = self.realized_cost_to_go(realized_gamma)
            out += ((ctg[idx].astype(np.float32), disc[idx].astype(np.float32),
                     self.data["next_obs"][end[idx]]),)
        return out if len(out) > 1 else out[0]

    def realized_cost_to_go(self, gamma: float):
        """Per row t of D, what its own episode realized from s_t on: the discounted
        state costs G_t = sum_{k<T-t} gamma^k I(s_{t+k}) up to the episode's last row T-1,
        the discount gamma^(T-t) of what lies beyond it, and the row whose ``next_obs`` is
        s_T (where a safety critic bootstraps the rest: a time limit cut it, or the
        safety critic ignores the termination). Rows in D order; cached until D grows."""
        if self._ctg is not None and self._ctg[0] == (self.added, gamma):
            return self._ctg[1]
        from scipy.signal import lfilter  # a dependency of jax

        n = self.size
        order = np.arange(n) if n < self.capacity else (self.ptr + np.arange(n)) % n
        ids, costs = self.episode[order], self.data["obs_cost"][order].astype(np.float64)
        ctg, disc, end = np.zeros(n), np.zeros(n), np.zeros(n, np.int64)
        bounds = np.flatnonzero(np.diff(ids)) + 1
        for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, n]):
            ctg[lo:hi] = lfilter([1.0], [1.0, -gamma], costs[lo:hi][::-1])[::-1]
            disc[lo:hi] = gamma ** np.arange(hi - lo, 0, -1)
            end[lo:hi] = order[hi - 1]
        out = tuple(np.empty_like(a) for a in (ctg, disc, end))
        for o, a in zip(out, (ctg, disc, end)):
            o[order] = a
        self._ctg = ((self.added, gamma), out)
        return out

    def recent_cost_to_go(self, gamma: float, n: int) -> float:
        """The mean of :meth:`realized_cost_to_go`'s G_t over the last ``n`` rows added: the
        behaviour's realized constraint value (``actor.constraint_source=realized``). What
        lies past an episode's last row counts 0: unlike the safety critic, which ignores
        termination, this measure stops at a fall, and at a time limit it undercounts."""
        return float(self.realized_cost_to_go(gamma)[0][self.recent_rows(n)].mean())

    def state_dict(self) -> dict:
        out = {k: self.view(k).copy() for k in FIELDS}
        out.update(boot=self.boot[: self.size].copy(), ptr=self.ptr, size=self.size,
                   added=self.added, episode=self.episode[: self.size].copy(),
                   episodes=self.episodes)
        return out

    def load_state_dict(self, state: dict) -> None:
        n, self._ctg = int(state["size"]), None
        for k in FIELDS:
            # a checkpoint from before policy_act existed: CASE applied or filtered the
            # policy's action and never read the proposal, so the applied one stands in
            self.data[k][:n] = state[k] if k in state else state["act"]
        self.boot[:n] = state["boot"]
        self.size, self.ptr = n, int(state["ptr"])
        # a checkpoint from before the count existed had never wrapped (size < capacity)
        self.added = int(state["added"]) if "added" in state else n
        if "episode" in state:
            self.episode[:n], self.episodes = state["episode"], int(state["episodes"])
        else:
            self._infer_episodes()

    def _infer_episodes(self) -> None:
        """Episode ids for a checkpoint from before they were stored: within an episode
        each row's s_{t+1} is bit for bit the next row's s_t (both copy the same array);
        anywhere else a reset drew a new state."""
        order = np.arange(self.size)
        if self.size == self.capacity:
            order = (self.ptr + order) % self.capacity
        obs, nxt = self.data["obs"][order], self.data["next_obs"][order]
        new = np.concatenate([[True], np.any(nxt[:-1] != obs[1:], axis=-1)])
        self.episode[order] = np.cumsum(new) - 1
        self.episodes = int(np.sum(new)) if self.size else 0
