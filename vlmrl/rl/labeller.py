"""RewardLabeller: rewards for stored transitions, computed in batches on a thread of their own.

Transitions arrive as (keys, vehicle states, VLM frames) the moment the learner stores them. A worker
thread embeds the frames in batches (each frame once), scores them with the configured reward method,
synthesises the rewards with the states and hands (keys, rewards, scores) to a sink, which writes them
into the buffer. Frames are dropped as soon as their batch is labelled. The queue is bounded in
transitions: the environment waits only when it is full. Methods without a VLM take the same path
with no encoder, so every method's training loop does the same work around its reward.
Torch releases the GIL while it computes, so the worker runs alongside env stepping and SGD.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vlmrl.core.encoder import Encoder
from vlmrl.core.state import DrivingState
from vlmrl.rewards.base import RewardMethod

# sink(keys (n,) int64, rewards (n,) float32, scores (n,) float64 or None), called on the worker thread
RewardSink = Callable[[np.ndarray, np.ndarray, "np.ndarray | None"], None]

SCORE_WINDOW = 2_048  # recent semantic scores kept for the statistics


class LabellerError(RuntimeError):
    """The worker thread failed; raised in the thread that next submits or waits."""


@dataclass
class _Chunk:
    keys: np.ndarray
    state: DrivingState
    frames: np.ndarray | None


class RewardLabeller:
    """Labels transitions in submission order; `labelled` counts those whose rewards reached the sink."""

    def __init__(
        self,
        method: RewardMethod,
        encoder: Encoder | None = None,
        *,
        batch_size: int = 64,
        capacity: int = 1024,
        max_delay_s: float = 0.5,
        torch_threads: int = 1,
        sink: RewardSink | None = None,
    ) -> None:
        if method.needs_vlm and encoder is None:
            raise ValueError(f"reward method {method.name!r} needs a VLM encoder")
        self.method = method
        self.encoder = encoder if method.needs_vlm else None
        self.text_embeddings = method.embed_prompts(encoder) if self.encoder is not None else {}
        self.batch_size = batch_size
        self.capacity = capacity
        self.max_delay_s = max_delay_s
        self.torch_threads = torch_threads
        self.sink = sink
        self._chunks: deque[_Chunk] = deque()
        self._cond = threading.Condition()
        self._queued = 0  # transitions submitted and not yet labelled (including the batch in work)
        self._submitted = 0
        self._labelled = 0
        self._waiters = 0  # threads waiting for labels: the worker then stops waiting for a full batch
        self._closed = False
        self._error: BaseException | None = None
        self._scores: deque[float] = deque(maxlen=SCORE_WINDOW)
        self._rewards: deque[float] = deque(maxlen=SCORE_WINDOW)
        self._busy_s = 0.0
        self._embedded = 0
        self._batches = 0
        self.submit_wait_s = 0.0  # time the environment spent waiting for room in the queue
        self._thread = threading.Thread(target=self._run, name="reward-labeller", daemon=True)
        self._thread.start()

    @property
    def submitted(self) -> int:
        """Transitions submitted so far."""
        return self._submitted

    @property
    def labelled(self) -> int:
        """Transitions whose rewards have been written back so far."""
        return self._labelled

    @property
    def embedded(self) -> int:
        """Frames embedded so far."""
        return self._embedded

    @property
    def busy_s(self) -> float:
        """Seconds the worker spent embedding and computing rewards."""
        return self._busy_s

    @property
    def lag(self) -> int:
        """Transitions stored but not labelled yet."""
        return self._submitted - self._labelled

    def submit(self, keys: np.ndarray, state: DrivingState, frames: np.ndarray | None = None) -> None:
        """Queue n transitions (keys (n,), a batched state, frames (n, H, W, 3)); blocks while the queue is full."""
        keys = np.asarray(keys, dtype=np.int64).reshape(-1)
        n = len(keys)
        if len(state) != n or (self.encoder is not None and (frames is None or len(frames) != n)):
            raise ValueError(f"submit: {n} keys need {n} states" + (" and frames" if self.encoder else ""))
        chunk = _Chunk(keys, state, frames if self.encoder is not None else None)
        with self._cond:
            start = time.perf_counter()
            while self._queued > 0 and self._queued + n > self.capacity and not self._stopped():
                self._cond.wait()
            self.submit_wait_s += time.perf_counter() - start
            self._raise_if_failed()
            if self._closed:
                raise LabellerError("the reward labeller is closed")
            self._chunks.append(chunk)
            self._queued += n
            self._submitted += n
            self._cond.notify_all()

    def wait_for(self, count: int) -> None:
        """Block until at least `count` transitions are labelled."""
        with self._cond:
            self._waiters += 1
            self._cond.notify_all()
            try:
                while self._labelled < count:
                    self._raise_if_failed()
                    if self._closed and not self._thread.is_alive():
                        raise LabellerError("the reward labeller closed before labelling everything")
                    self._cond.wait(1.0)
            finally:
                self._waiters -= 1
            self._raise_if_failed()

    def flush(self) -> None:
        """Block until every submitted transition is labelled."""
        self.wait_for(self._submitted)

    def close(self) -> None:
        """Label what is queued, then stop the worker."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join()

    def stats(self) -> dict[str, float]:
        """Counters and recent statistics for logs and benchmarks."""
        with self._cond:
            scores = np.array(self._scores, dtype=float) if self._scores else None
            rewards = np.array(self._rewards, dtype=float) if self._rewards else np.zeros(1)
        stats = {
            "submitted": float(self._submitted),
            "labelled": float(self._labelled),
            "lag_transitions": float(self.lag),
            "batches": float(self._batches),
            "busy_s": self._busy_s,
            "frames_per_second": self._embedded / self._busy_s if self._busy_s > 0 else 0.0,
            "submit_wait_s": self.submit_wait_s,
            "reward_mean": float(rewards.mean()),
            "reward_std": float(rewards.std()),
        }
        if scores is not None:
            stats |= {
                "score_mean": float(scores.mean()),
                "score_std": float(scores.std()),
                "score_min": float(scores.min()),
                "score_max": float(scores.max()),
            }
        return stats

    # -- worker thread --------------------------------------------------------------------------------

    def _stopped(self) -> bool:
        return self._error is not None or (self._closed and not self._thread.is_alive())

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise LabellerError(f"reward labelling failed: {self._error!r}") from self._error

    def _run(self) -> None:
        import torch

        torch.set_num_threads(self.torch_threads)
        try:
            while (chunks := self._next_batch()) is not None:
                self._label(chunks)
                del chunks  # the frames go with it
        except BaseException as exc:  # handed to the training thread, which re-raises it
            with self._cond:
                self._error = exc
                self._cond.notify_all()

    def _next_batch(self) -> list[_Chunk] | None:
        """Whole chunks adding up to at least a batch, or fewer once someone waits, the queue idles or closes."""
        with self._cond:
            while not self._chunks:
                if self._closed:
                    return None
                self._cond.wait()
            deadline = time.monotonic() + self.max_delay_s
            while (
                sum(len(c.keys) for c in self._chunks) < self.batch_size
                and not self._closed
                and self._waiters == 0
                and (remaining := deadline - time.monotonic()) > 0
            ):
                self._cond.wait(remaining)
            taken: list[_Chunk] = []
            count = 0
            while self._chunks and count < self.batch_size:
                chunk = self._chunks.popleft()
                taken.append(chunk)
                count += len(chunk.keys)
            return taken

    def _label(self, chunks: list[_Chunk]) -> None:
        start = time.perf_counter()
        keys = np.concatenate([c.keys for c in chunks])
        state = DrivingState.stack([c.state for c in chunks]) if len(chunks) > 1 else chunks[0].state
        score = None
        if self.encoder is not None:
            frames = np.concatenate([c.frames for c in chunks]) if len(chunks) > 1 else chunks[0].frames
            embeddings = self.encoder.encode_images(frames)
            self._embedded += len(frames)
            del frames
            score = self.method.score(embeddings, self.text_embeddings)
        rewards = np.asarray(self.method.reward(score, state), dtype=np.float32).reshape(-1)
        if self.sink is not None:
            self.sink(keys, rewards, score)
        self._busy_s += time.perf_counter() - start
        with self._cond:
            if score is not None:
                self._scores.extend(np.asarray(score, dtype=float).reshape(-1).tolist())
            self._rewards.extend(rewards.tolist())
            self._batches += 1
            self._queued -= len(keys)
            self._labelled += len(keys)
            self._cond.notify_all()
