"""SB3 buffers whose rewards come from a RewardLabeller: the learner only ever sees labelled rewards.

`LabelledReplayBuffer` (SAC) submits each stored row to the labeller and samples only rows whose
rewards are back, handling the ring's wrap-around. `LabelledRolloutBuffer` (PPO) collects a rollout's
labels and adds them to the rewards before returns and advantages are computed.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.buffers import DictReplayBuffer, DictRolloutBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples

from vlmrl.core.errors import UserError
from vlmrl.core.state import DrivingState
from vlmrl.rl.labeller import RewardLabeller

STATE_INFO_KEY = "state"  # the env's DrivingState after the step
FRAME_INFO_KEY = "vlm_frame"  # the RGB frame after the step, added by `LabellingInputs` for VLM methods
BREAK_SCAN_ROWS = 1024  # rows compared at a time when saving (a BEV chunk of about 25 MB)


def pop_labelling_inputs(infos: list[dict[str, Any]]) -> tuple[DrivingState, np.ndarray | None]:
    """The batched states and frames of one vec-env step; frames leave the infos (they are big)."""
    state = DrivingState.stack([info[STATE_INFO_KEY] for info in infos])
    frames = None
    if FRAME_INFO_KEY in infos[0]:
        frames = np.stack([info.pop(FRAME_INFO_KEY) for info in infos])
    return state, frames


class LabelledReplayBuffer(DictReplayBuffer):
    """A DictReplayBuffer whose rewards are written by a labeller; `sample` draws labelled rows only.

    Rows are numbered in storage order (`rows_added`); row g lives at position g % buffer_size and the
    labeller returns rewards in that order, so the labelled rows still in the ring are the contiguous
    range [max(0, rows_added - buffer_size), rows_labelled).
    """

    def __init__(self, *args: Any, n_steps: int = 1, gamma: float = 0.99, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if n_steps < 1:
            raise ValueError(f"n_steps must be at least 1, got {n_steps}")
        self.n_steps = n_steps
        self.gamma = gamma
        self.rows_added = 0
        self.transitions_labelled = 0
        self.labeller: RewardLabeller | None = None

    @property
    def rows_labelled(self) -> int:
        """Buffer rows (one transition per env) whose rewards are all written back."""
        return self.transitions_labelled // self.n_envs

    def attach(self, labeller: RewardLabeller) -> None:
        """Route this buffer's transitions through `labeller` and its rewards back here."""
        if labeller.capacity // self.n_envs + 1 >= self.buffer_size:
            raise ValueError(
                f"labeller queue ({labeller.capacity} transitions) must be shorter than the buffer "
                f"({self.buffer_size} rows x {self.n_envs} envs)"
            )
        labeller.sink = self._write_rewards
        self.labeller = labeller

    def add(  # type: ignore[override]
        self,
        obs: dict[str, np.ndarray],
        next_obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store one vector step (reward pending) and submit it to the labeller."""
        if self.labeller is None:
            raise RuntimeError("LabelledReplayBuffer.add before attach(labeller)")
        row = self.rows_added
        super().add(obs, next_obs, action, np.zeros_like(reward), done, infos)  # placeholder, never sampled
        self.rows_added += 1
        state, frames = pop_labelling_inputs(infos)
        self.labeller.submit(row * self.n_envs + np.arange(self.n_envs), state, frames)

    def _write_rewards(self, keys: np.ndarray, rewards: np.ndarray, scores: np.ndarray | None) -> None:
        rows, envs = np.divmod(keys, self.n_envs)
        self.rewards[rows % self.buffer_size, envs] = rewards
        self.transitions_labelled = int(keys[-1]) + 1  # keys arrive in order

    def labelled_rows(self) -> tuple[int, int]:
        """[first, end) global row numbers that are both in the ring and labelled."""
        return max(0, self.rows_added - self.buffer_size), self.rows_labelled

    def sample(self, batch_size: int, env: Any = None):  # type: ignore[override]
        """A batch drawn only from rows that are in the ring and labelled."""
        first, end = self.labelled_rows()
        if end <= first:
            if self.labeller is None:
                raise RuntimeError("no labelled transitions to sample and no labeller attached")
            self.labeller.wait_for((first + 1) * self.n_envs)
            first, end = self.labelled_rows()
        rows = np.random.randint(first, end, size=batch_size)
        if self.n_steps == 1:
            return self._get_samples(rows % self.buffer_size, env=env)
        return self._n_step_samples(rows, end, env)

    def _n_step_samples(self, rows: np.ndarray, end: int, env: Any) -> DictReplayBufferSamples:
        """Transitions from `rows` (global numbers) with n-step returns, as SB3's NStepReplayBuffer does.

        Each return sums gamma**k r_{t+k} up to n steps, stopping after the step that ended its episode
        (terminated or truncated) or at the last labelled row; `discounts` is gamma**(steps summed), the
        bootstrap from the next observation of the last step summed.
        """
        envs = np.random.randint(0, self.n_envs, size=len(rows))
        offsets = np.arange(self.n_steps)
        seq_rows = rows[:, None] + offsets
        seq_pos, seq_envs = seq_rows % self.buffer_size, envs[:, None]
        ended = (self.dones[seq_pos, seq_envs] > 0) | (self.timeouts[seq_pos, seq_envs] > 0)
        last = np.where(ended.any(axis=1), ended.argmax(axis=1), self.n_steps - 1)
        last = np.minimum(last, end - 1 - rows)  # rows beyond `end` have no reward yet
        summed = offsets[None, :] <= last[:, None]
        rewards = self._normalize_reward(self.rewards[seq_pos, seq_envs], env)
        returns = (rewards * self.gamma**offsets * summed).sum(axis=1, keepdims=True)
        first_pos, last_pos = seq_pos[:, 0], seq_pos[np.arange(len(rows)), last]
        done = self.dones[last_pos, envs] * (1 - self.timeouts[last_pos, envs])
        obs = self._normalize_obs({k: v[first_pos, envs] for k, v in self.observations.items()}, env)
        next_obs = self._normalize_obs({k: v[last_pos, envs] for k, v in self.next_observations.items()}, env)
        return DictReplayBufferSamples(
            observations={k: self.to_torch(v) for k, v in obs.items()},
            actions=self.to_torch(self.actions[first_pos, envs]),
            next_observations={k: self.to_torch(v) for k, v in next_obs.items()},
            dones=self.to_torch(done.reshape(-1, 1)),
            rewards=self.to_torch(returns.astype(np.float32)),
            discounts=self.to_torch((self.gamma ** (last + 1)).reshape(-1, 1).astype(np.float32)),
        )

    def save_to(self, directory: Path) -> None:
        """Write the used rows (one .npy per array) and buffer.json (counters, files, rows in each);
        every stored row must be labelled.

        A next observation is almost always the observation stored one row later, so only the others
        (episode ends, the newest row) are written, as `next_obs_KEY_where` (row, env) and
        `next_obs_KEY_values`: that halves the folder, and `load_from` rebuilds the rest exactly.
        """
        if self.rows_labelled != self.rows_added:
            raise RuntimeError("flush the labeller before saving the replay buffer")
        directory.mkdir(parents=True, exist_ok=True)
        used = self.buffer_size if self.full else self.pos
        files = {name: array[:used] for name, array in self._row_arrays().items()}
        for key, next_obs in self.next_observations.items():
            where = self._next_obs_breaks(key, used)
            files[f"next_obs_{key}_where"] = where
            files[f"next_obs_{key}_values"] = next_obs[where[:, 0], where[:, 1]]
        for name, array in files.items():
            np.save(directory / f"{name}.npy", array)
        meta = {
            "pos": self.pos,
            "full": self.full,
            "rows_added": self.rows_added,
            "n_envs": self.n_envs,
            "rows_used": used,
            "arrays": list(files),
            "rows": {name: len(array) for name, array in files.items()},
        }
        (directory / "buffer.json").write_text(json.dumps(meta))

    def load_from(self, directory: Path) -> None:
        """Restore what `save_to` wrote into this buffer (also a folder from before next observations were
        thinned, with whole `next_obs_KEY` arrays); UserError naming the file that is missing, unreadable
        or shaped for another buffer (the run cannot be resumed from it)."""
        try:
            meta = json.loads((directory / "buffer.json").read_text())
            pos, full, rows_added, n_envs = (
                int(meta["pos"]),
                bool(meta["full"]),
                int(meta["rows_added"]),
                int(meta["n_envs"]),
            )
            names = set(meta["arrays"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise UserError(f"replay buffer {directory / 'buffer.json'} cannot be read: {exc}") from None
        if n_envs != self.n_envs:
            raise UserError(
                f"replay buffer {directory} was saved with {n_envs} envs, this run has {self.n_envs}"
            )
        whole = self._row_arrays()
        whole |= {f"next_obs_{k}": v for k, v in self.next_observations.items() if f"next_obs_{k}" in names}
        loaded = {}
        for name, array in whole.items():
            saved = _load_array(directory / f"{name}.npy")
            if saved.shape[1:] != array.shape[1:] or len(saved) > len(array):
                raise UserError(
                    f"replay buffer {directory / name}.npy: saved shape {saved.shape} does not fit {array.shape}"
                )
            array[: len(saved)] = saved
            loaded[name] = len(saved)
        for key in self.next_observations:
            if f"next_obs_{key}" not in names:
                self._rebuild_next_obs(directory, key, loaded[f"obs_{key}"])
        self.pos, self.full, self.rows_added = pos, full, rows_added
        self.transitions_labelled = self.rows_added * self.n_envs

    def _row_arrays(self) -> dict[str, np.ndarray]:
        """The arrays saved whole, one row per buffer row: observations, actions, rewards, episode ends."""
        arrays = {f"obs_{k}": v for k, v in self.observations.items()}
        return arrays | {
            "actions": self.actions,
            "rewards": self.rewards,
            "dones": self.dones,
            "timeouts": self.timeouts,
        }

    def _rebuild_next_obs(self, directory: Path, key: str, used: int) -> None:
        """next_observations[key] from the observations one row later, then the saved breaks on top."""
        where = _load_array(directory / f"next_obs_{key}_where.npy")
        values = _load_array(directory / f"next_obs_{key}_values.npy")
        obs, next_obs = self.observations[key], self.next_observations[key]
        if used:
            next_obs[: used - 1] = obs[1:used]
            next_obs[used - 1] = obs[0]
        try:
            next_obs[where[:, 0], where[:, 1]] = values
        except (IndexError, ValueError) as exc:
            raise UserError(
                f"replay buffer {directory}/next_obs_{key}_*.npy do not fit this buffer: {exc}"
            ) from None

    def _next_obs_breaks(self, key: str, used: int) -> np.ndarray:
        """(row, env) pairs, int64 (n, 2), whose next observation differs from the observation of row
        (row + 1) % used: what `load_from` cannot rebuild from the observations."""
        obs, next_obs = self.observations[key], self.next_observations[key]
        breaks = [np.zeros((0, 2), np.int64)]
        for start in range(0, used, BREAK_SCAN_ROWS):
            stop = min(start + BREAK_SCAN_ROWS, used)
            successors = obs[np.arange(start + 1, stop + 1) % used]
            differs = (next_obs[start:stop] != successors).reshape(stop - start, self.n_envs, -1).any(axis=2)
            breaks.append(np.argwhere(differs).astype(np.int64) + [start, 0])
        return np.concatenate(breaks)


def _load_array(path: Path) -> np.ndarray:
    """A saved array, memory-mapped; UserError when it is missing or unreadable."""
    try:
        return np.load(path, mmap_mode="r")
    except (OSError, ValueError, EOFError) as exc:
        raise UserError(f"replay buffer {path} cannot be read: {exc}") from None


class LabelledRolloutBuffer(DictRolloutBuffer):
    """A DictRolloutBuffer that adds the labeller's rewards before computing returns and advantages.

    The env's own reward is 0 (`LabellingInputs`), so what SB3 stores is only its timeout bootstrap
    (gamma * V(terminal obs)); the label is added on top. Keys carry the rollout's generation, so labels
    of a rollout abandoned midway never leak into the next one.
    """

    GENERATION_SHIFT = 40

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._lock = threading.Lock()
        self.generation = 0
        self.labeller: RewardLabeller | None = None
        super().__init__(*args, **kwargs)

    def attach(self, labeller: RewardLabeller) -> None:
        """Receive this rollout's rewards from `labeller`."""
        labeller.sink = self._store_labels
        self.labeller = labeller

    def reset(self) -> None:
        """Empty the rollout; labels still in flight for the old one are ignored (generation)."""
        with self._lock:
            super().reset()
            self.labels = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
            self.generation += 1

    def submit_step(self, infos: list[dict[str, Any]]) -> None:
        """Send the step about to be stored at `pos` to the labeller."""
        if self.labeller is None:
            raise RuntimeError("LabelledRolloutBuffer.submit_step before attach(labeller)")
        state, frames = pop_labelling_inputs(infos)
        flat = self.pos * self.n_envs + np.arange(self.n_envs)
        self.labeller.submit((self.generation << self.GENERATION_SHIFT) + flat, state, frames)

    def _store_labels(self, keys: np.ndarray, rewards: np.ndarray, scores: np.ndarray | None) -> None:
        with self._lock:
            current = (keys >> self.GENERATION_SHIFT) == self.generation
            flat = keys[current] & ((1 << self.GENERATION_SHIFT) - 1)
            self.labels.reshape(-1)[flat] = rewards[current]

    def compute_returns_and_advantage(self, last_values: Any, dones: np.ndarray) -> None:
        """Wait for every label of the rollout, then SB3's GAE on the labelled rewards."""
        if self.labeller is None:
            raise RuntimeError("LabelledRolloutBuffer needs attach(labeller) before computing returns")
        self.labeller.flush()
        self.rewards += self.labels
        super().compute_returns_and_advantage(last_values, dones)
