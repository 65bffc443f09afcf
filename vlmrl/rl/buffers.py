"""SB3 buffers whose rewards come from a RewardLabeller: the learner only ever sees labelled rewards.

`LabelledReplayBuffer` (SAC) submits each stored row to the labeller and samples only rows whose
rewards are back, handling the ring's wrap-around. `LabelledRolloutBuffer` (PPO) collects a rollout's
labels and adds them to the rewards before returns and advantages are computed.
"""

from __future__ import annotations

import json
import threading
import warnings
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
BREAK_SCAN_ROWS = 1024  # rows compared at a time when loading whole next observations (25 MB of BEV)
SB3_MEMORY_WARNING = "This system does not have apparently enough memory"  # counts next observations too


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

    Next observations are not stored row by row, which halves the buffer's memory: a row's next
    observation is the observation stored one row later, except at an episode's end (SB3's VecEnv hands
    the terminal observation) and for the newest row. Only those are kept, as `breaks`.
    """

    def __init__(
        self,
        *args: Any,
        n_steps: int = 1,
        gamma: float = 0.99,
        crash_share: float = 0.0,
        crash_window_steps: int = 30,
        **kwargs: Any,
    ) -> None:
        if n_steps < 1:
            raise ValueError(f"n_steps must be at least 1, got {n_steps}")
        if not 0 <= crash_share <= 1 or crash_window_steps < 1:
            raise ValueError(
                f"crash_share must be in [0, 1] and crash_window_steps >= 1, got {crash_share}, "
                f"{crash_window_steps}"
            )
        with warnings.catch_warnings():  # SB3's estimate counts the next observations this buffer drops
            warnings.filterwarnings("ignore", message=SB3_MEMORY_WARNING)
            super().__init__(*args, **kwargs)
        self.n_steps = n_steps
        self.gamma = gamma
        self.crash_share = crash_share
        self.crash_window_steps = crash_window_steps
        # (row, env, first row of its episode) of each collision that ended an episode, oldest first
        self.crashes: list[tuple[int, int, int]] = []
        self.episode_starts = np.zeros(self.n_envs, np.int64)  # first row of each env's current episode
        self.rows_added = 0
        self.transitions_labelled = 0
        self.labeller: RewardLabeller | None = None
        self.next_observations = {}  # SB3's row-by-row copies, dropped: `next_observations_at` gives them
        # (position, env) -> the next observation, per key, where the next row's observation is not it
        self.breaks: dict[tuple[int, int], dict[str, np.ndarray]] = {}
        self._warn_if_larger_than_memory()

    def _warn_if_larger_than_memory(self) -> None:
        """SB3's warning (where psutil is installed, as SB3 has it) with this buffer's own size: observations
        once, plus actions, rewards and dones."""
        try:
            import psutil
        except ImportError:
            return
        arrays = [*self.observations.values(), self.actions, self.rewards, self.dones]
        needed = sum(array.nbytes for array in arrays)
        available = psutil.virtual_memory().available
        if needed > available:
            warnings.warn(
                f"the replay buffer needs {needed / 1e9:.2f} GB and this system has {available / 1e9:.2f} GB "
                "available: lower algo.sac.buffer_size",
                stacklevel=3,
            )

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
        """Store one vector step (reward pending) and submit it to the labeller (Box observations)."""
        if self.labeller is None:
            raise RuntimeError("LabelledReplayBuffer.add before attach(labeller)")
        row, pos = self.rows_added, self.pos
        if row:
            self._settle_breaks((pos - 1) % self.buffer_size, obs)
        for key, array in self.observations.items():
            array[pos] = np.array(obs[key])
        self.actions[pos] = np.array(action).reshape((self.n_envs, self.action_dim))
        self.rewards[pos] = 0.0  # a placeholder, never sampled
        self.dones[pos] = np.array(done)
        if self.handle_timeout_termination:
            self.timeouts[pos] = np.array([info.get("TimeLimit.truncated", False) for info in infos])
        for env in range(self.n_envs):  # kept until the next row shows whether it is needed
            self.breaks[(pos, env)] = {key: np.array(value[env]) for key, value in next_obs.items()}
        self.pos = (pos + 1) % self.buffer_size
        self.full = self.full or self.pos == 0
        self.rows_added += 1
        state, frames = pop_labelling_inputs(infos)
        self._track_episodes(row, np.asarray(done, bool).reshape(-1), np.asarray(state.collided, bool))
        self.labeller.submit(row * self.n_envs + np.arange(self.n_envs), state, frames)

    def _track_episodes(self, row: int, done: np.ndarray, collided: np.ndarray) -> None:
        """Record the crashes that `row` ends (dropping those the ring has overwritten) and where each env's
        next episode starts."""
        for env in np.flatnonzero(done & collided).tolist():
            self.crashes.append((row, env, int(self.episode_starts[env])))
        first = self.labelled_rows()[0]
        while self.crashes and self.crashes[0][0] < first:
            self.crashes.pop(0)
        self.episode_starts[done] = row + 1

    def _settle_breaks(self, pos: int, successor: dict[str, np.ndarray]) -> None:
        """Drop the breaks of the row at `pos` that the observations now stored after it reproduce."""
        for env in range(self.n_envs):
            stored = self.breaks[(pos, env)]
            if all(np.array_equal(stored[key], successor[key][env]) for key in stored):
                del self.breaks[(pos, env)]

    def next_observations_at(self, positions: np.ndarray, envs: np.ndarray) -> dict[str, np.ndarray]:
        """The next observations of the rows at `positions` (buffer positions) for envs `envs`."""
        successors = (positions + 1) % self.buffer_size
        next_obs = {key: array[successors, envs] for key, array in self.observations.items()}
        for i, row in enumerate(zip(positions.tolist(), envs.tolist(), strict=True)):
            for key, value in self.breaks.get(row, {}).items():
                next_obs[key][i] = value
        return next_obs

    def _write_rewards(self, keys: np.ndarray, rewards: np.ndarray, scores: np.ndarray | None) -> None:
        rows, envs = np.divmod(keys, self.n_envs)
        self.rewards[rows % self.buffer_size, envs] = rewards
        self.transitions_labelled = int(keys[-1]) + 1  # keys arrive in order

    def labelled_rows(self) -> tuple[int, int]:
        """[first, end) global row numbers that are both in the ring and labelled."""
        return max(0, self.rows_added - self.buffer_size), self.rows_labelled

    def sample(self, batch_size: int, env: Any = None):
        """A batch drawn only from rows that are in the ring and labelled."""
        first, end = self.labelled_rows()
        if end <= first:
            if self.labeller is None:
                raise RuntimeError("no labelled transitions to sample and no labeller attached")
            self.labeller.wait_for((first + 1) * self.n_envs)
            first, end = self.labelled_rows()
        rows = np.random.randint(first, end, size=batch_size)
        envs = np.random.randint(0, self.n_envs, size=batch_size)
        if self.crash_share:
            self._draw_crash_windows(rows, envs, first, end)
        if self.n_steps == 1:
            return self._get_samples(rows % self.buffer_size, envs, env=env)
        return self._n_step_samples(rows, envs, end, env)

    def _draw_crash_windows(self, rows: np.ndarray, envs: np.ndarray, first: int, end: int) -> None:
        """Overwrite the first `crash_share` of (rows, envs) with rows from the windows before labelled
        crashes still in the ring (none where there are none yet)."""
        labelled = [crash for crash in self.crashes if crash[0] < end]
        n = int(round(self.crash_share * len(rows)))
        if not labelled or not n:
            return
        crash_rows, crash_envs, starts = np.array(labelled, np.int64)[
            np.random.randint(len(labelled), size=n)
        ].T
        window = np.minimum(self.crash_window_steps, crash_rows - np.maximum(starts, first) + 1)
        rows[:n] = crash_rows - np.random.randint(0, window)
        envs[:n] = crash_envs

    def _get_samples(
        self, batch_inds: np.ndarray, envs: np.ndarray, env: Any = None
    ) -> DictReplayBufferSamples:  # type: ignore[override]
        """SB3's one-step samples of the rows at `batch_inds` for envs `envs`, next observations from
        `next_observations_at`."""
        obs = self._normalize_obs({k: v[batch_inds, envs] for k, v in self.observations.items()}, env)
        next_obs = self._normalize_obs(self.next_observations_at(batch_inds, envs), env)
        done = self.dones[batch_inds, envs] * (1 - self.timeouts[batch_inds, envs])
        return DictReplayBufferSamples(
            observations={k: self.to_torch(v) for k, v in obs.items()},
            actions=self.to_torch(self.actions[batch_inds, envs]),
            next_observations={k: self.to_torch(v) for k, v in next_obs.items()},
            dones=self.to_torch(done.reshape(-1, 1)),
            rewards=self.to_torch(self._normalize_reward(self.rewards[batch_inds, envs].reshape(-1, 1), env)),
        )

    def _n_step_samples(
        self, rows: np.ndarray, envs: np.ndarray, end: int, env: Any
    ) -> DictReplayBufferSamples:
        """Transitions from `rows` (global numbers) of `envs` with n-step returns, as SB3's NStepReplayBuffer
        does.

        Each return sums gamma**k r_{t+k} up to n steps, stopping after the step that ended its episode
        (terminated or truncated) or at the last labelled row; `discounts` is gamma**(steps summed), the
        bootstrap from the next observation of the last step summed.
        """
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
        next_obs = self._normalize_obs(self.next_observations_at(last_pos, envs), env)
        return DictReplayBufferSamples(
            observations={k: self.to_torch(v) for k, v in obs.items()},
            actions=self.to_torch(self.actions[first_pos, envs]),
            next_observations={k: self.to_torch(v) for k, v in next_obs.items()},
            dones=self.to_torch(done.reshape(-1, 1)),
            rewards=self.to_torch(returns.astype(np.float32)),
            discounts=self.to_torch((self.gamma ** (last + 1)).reshape(-1, 1).astype(np.float32)),
        )

    def save_to(self, directory: Path) -> None:
        """Write the used rows (one .npy per array), the breaks as `next_obs_KEY_where` (position, env) and
        `next_obs_KEY_values`, and buffer.json (counters, files, rows in each); every stored row must be
        labelled."""
        if self.rows_labelled != self.rows_added:
            raise RuntimeError("flush the labeller before saving the replay buffer")
        directory.mkdir(parents=True, exist_ok=True)
        used = self.buffer_size if self.full else self.pos
        files = {name: array[:used] for name, array in self._row_arrays().items()}
        where = np.array(sorted(self.breaks), dtype=np.int64).reshape(-1, 2)
        for key, array in self.observations.items():
            files[f"next_obs_{key}_where"] = where
            files[f"next_obs_{key}_values"] = (
                np.stack([self.breaks[(pos, env)][key] for pos, env in where.tolist()])
                if len(where)
                else np.zeros((0, *array.shape[2:]), array.dtype)
            )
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
            "crashes": self.crashes,
            "episode_starts": self.episode_starts.tolist(),
        }
        (directory / "buffer.json").write_text(json.dumps(meta))

    def load_from(self, directory: Path) -> None:
        """Restore what `save_to` wrote into this buffer (also a folder with whole `next_obs_KEY` arrays,
        from before next observations were thinned); UserError naming the file that is missing,
        unreadable or shaped for another buffer (the run cannot be resumed from it)."""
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
        used = 0
        for name, array in self._row_arrays().items():
            saved = _checked(directory / f"{name}.npy", array.shape[1:], len(array))
            array[: len(saved)] = saved
            used = len(saved)
        self.pos, self.full, self.rows_added = pos, full, rows_added
        self.transitions_labelled = self.rows_added * self.n_envs
        # buffers saved before crashes were recorded: none known, episodes taken to start at the resume
        self.crashes = [(int(r), int(e), int(s)) for r, e, s in meta.get("crashes", [])]
        self.episode_starts[:] = meta.get("episode_starts", rows_added)
        self.breaks.clear()
        if used:
            self._load_breaks(directory, names, used)

    def _load_breaks(self, directory: Path, names: set[str], used: int) -> None:
        """The breaks of a saved buffer: the saved next observations that the observation one row later
        (cyclically over the `used` rows, as saved) does not reproduce, and always the newest row's."""
        newest = (self.pos - 1) % self.buffer_size
        for key, array in self.observations.items():
            if f"next_obs_{key}" in names:  # whole arrays, from before thinning
                where, values = _breaks_of(
                    _checked(directory / f"next_obs_{key}.npy", array.shape[1:], used), array[:used]
                )
            else:
                where = _checked(directory / f"next_obs_{key}_where.npy", (2,), None)
                values = _checked(directory / f"next_obs_{key}_values.npy", array.shape[2:], None)
                fits = len(where) == len(values) and np.all((where >= 0) & (where < (used, self.n_envs)))
                if not fits:
                    raise UserError(f"replay buffer {directory}/next_obs_{key}_*.npy do not fit this buffer")
            for (pos, env), value in zip(where.tolist(), values, strict=True):
                self.breaks.setdefault((pos, env), {})[key] = np.array(value)
        for env in range(self.n_envs):
            self.breaks.setdefault((newest, env), {})
        for (pos, env), stored in self.breaks.items():
            for key, array in self.observations.items():
                if key not in stored:
                    stored[key] = np.array(array[(pos + 1) % used, env])

    def _row_arrays(self) -> dict[str, np.ndarray]:
        """The arrays saved whole, one row per buffer row: observations, actions, rewards, episode ends."""
        arrays = {f"obs_{k}": v for k, v in self.observations.items()}
        return arrays | {
            "actions": self.actions,
            "rewards": self.rewards,
            "dones": self.dones,
            "timeouts": self.timeouts,
        }


def _breaks_of(next_obs: np.ndarray, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(where (n, 2) int64 of (row, env), their next observations): the rows of whole `next_obs` that
    the observation one row later (cyclically) does not reproduce, compared BREAK_SCAN_ROWS at a time."""
    used, n_envs = obs.shape[:2]
    where = [np.zeros((0, 2), np.int64)]
    for start in range(0, used, BREAK_SCAN_ROWS):
        stop = min(start + BREAK_SCAN_ROWS, used)
        successors = obs[np.arange(start + 1, stop + 1) % used]
        differs = (next_obs[start:stop] != successors).reshape(stop - start, n_envs, -1).any(axis=2)
        where.append(np.argwhere(differs).astype(np.int64) + [start, 0])
    rows = np.concatenate(where)
    return rows, next_obs[rows[:, 0], rows[:, 1]]


def _checked(path: Path, row_shape: tuple[int, ...], max_rows: int | None) -> np.ndarray:
    """A saved array whose rows have `row_shape` and that has at most `max_rows` rows; UserError if not."""
    saved = _load_array(path)
    if saved.shape[1:] != tuple(row_shape) or (max_rows is not None and len(saved) > max_rows):
        raise UserError(f"replay buffer {path}: saved shape {saved.shape} does not fit rows of {row_shape}")
    return saved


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
