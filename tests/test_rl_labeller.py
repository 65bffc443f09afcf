"""RewardLabeller and the labelled SB3 buffers: every transition labelled once and in order, the learner
only ever samples labelled rows (across ring wrap-around), the queue applies back-pressure, and the
rewards are exactly the reward method's values for the same inputs."""

from __future__ import annotations

import json
import threading
import time
import warnings

import numpy as np
import pytest
import torch

from vlmrl.core.state import DrivingState
from vlmrl.envs.spaces import action_space, observation_space
from vlmrl.rewards import create_reward_method
from vlmrl.rl.buffers import FRAME_INFO_KEY, STATE_INFO_KEY, LabelledReplayBuffer, LabelledRolloutBuffer
from vlmrl.rl.labeller import RewardLabeller
from vlmrl.vlm.open_clip_backend import TINY_TEST_ARCH, OpenClipEncoder

OBS_SPACE = observation_space((2, 8, 8), 15)
ACT_SPACE = action_space()


def states(n: int, offset: int = 0) -> DrivingState:
    """n distinct states: speed identifies the index (reward_fn5 pays speed/20 below 20 km/h)."""
    state = DrivingState.zeros(n)
    state.speed_kmh = ((np.arange(n) + offset) % 19 + 0.5).astype(float)
    return state


def one_state(index: int) -> DrivingState:
    """A single-step state (0-d fields, as the env produces) for transition `index`."""
    return DrivingState(**{name: value[0] for name, value in vars(states(1, index)).items()})


def expected_fn5(index: np.ndarray) -> np.ndarray:
    return ((np.asarray(index) % 19 + 0.5) / 20.0).astype(np.float32)


class Recorder:
    """A sink that keeps what it receives; `gate` (when set) holds the worker inside the sink."""

    def __init__(self, gate: threading.Event | None = None) -> None:
        self.keys: list[int] = []
        self.rewards: list[float] = []
        self.gate = gate

    def __call__(self, keys, rewards, scores) -> None:
        if self.gate is not None:
            self.gate.wait()
        self.keys.extend(keys.tolist())
        self.rewards.extend(rewards.tolist())


@pytest.fixture(scope="module")
def tiny_encoder() -> OpenClipEncoder:
    return OpenClipEncoder.random_init(TINY_TEST_ARCH, seed=0, device="cpu", precision="fp32")


def test_every_transition_labelled_once_in_order_with_the_methods_values():
    method = create_reward_method("reward_fn5")
    sink = Recorder()
    labeller = RewardLabeller(method, batch_size=16, capacity=64, sink=sink)
    sizes = np.random.default_rng(0).integers(1, 7, 120)
    start = 0
    for size in sizes:
        labeller.submit(np.arange(start, start + size), states(size, start))
        start += size
    labeller.flush()
    labeller.close()
    assert sink.keys == list(range(start))
    np.testing.assert_allclose(sink.rewards, expected_fn5(np.arange(start)), rtol=1e-6)
    assert labeller.labelled == labeller.submitted == start and labeller.lag == 0


def test_vlm_rewards_equal_score_then_reward_on_the_same_frames(tiny_encoder):
    method = create_reward_method("vlm_rl")
    sink = Recorder()
    labeller = RewardLabeller(method, tiny_encoder, batch_size=8, capacity=32, sink=sink)
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (40, 64, 64, 3), dtype=np.uint8)
    state = states(40)
    for i in range(0, 40, 4):
        labeller.submit(np.arange(i, i + 4), states(4, i), frames[i : i + 4])
    labeller.flush()
    labeller.close()
    embeddings = tiny_encoder.encode_images(frames)
    score = method.score(embeddings, method.embed_prompts(tiny_encoder))
    expected = method.reward(score, state)
    assert sink.keys == list(range(40))
    np.testing.assert_allclose(sink.rewards, expected, atol=1e-5)
    stats = labeller.stats()
    assert stats["frames_per_second"] > 0 and {"score_mean", "score_min", "score_max"} <= stats.keys()


def test_full_queue_blocks_the_submitter_until_a_batch_is_labelled():
    gate = threading.Event()
    sink = Recorder(gate)
    labeller = RewardLabeller(create_reward_method("tirl"), batch_size=4, capacity=8, sink=sink)
    labeller.submit(np.arange(4), states(4))  # the worker takes these and waits in the sink
    labeller.submit(np.arange(4, 8), states(4))  # queue full: 8 transitions not yet labelled
    blocked = threading.Thread(target=labeller.submit, args=(np.arange(8, 10), states(2)))
    blocked.start()
    time.sleep(0.3)
    assert blocked.is_alive() and labeller.submitted == 8
    gate.set()
    blocked.join(timeout=5)
    assert not blocked.is_alive() and labeller.submitted == 10
    labeller.flush()
    labeller.close()
    assert sink.keys == list(range(10)) and labeller.submit_wait_s > 0.2


def test_worker_error_reaches_the_training_thread():
    def broken_sink(keys, rewards, scores):
        raise ValueError("disk full")

    labeller = RewardLabeller(create_reward_method("tirl"), batch_size=2, sink=broken_sink)
    labeller.submit(np.arange(2), states(2))
    with pytest.raises(RuntimeError, match="disk full"):
        labeller.flush()


def replay_step(row: int, n_envs: int):
    """obs/next_obs whose state[0] carries the row number, and infos carrying the DrivingStates."""
    obs = {key: np.zeros((n_envs, *space.shape), space.dtype) for key, space in OBS_SPACE.spaces.items()}
    obs["state"][:, 0] = row
    infos = [{STATE_INFO_KEY: one_state(row * n_envs + env)} for env in range(n_envs)]
    actions = np.zeros((n_envs, 2), np.float32)
    return obs, obs, actions, np.zeros(n_envs, np.float32), np.zeros(n_envs, np.float32), infos


def test_replay_buffer_samples_only_labelled_rows_across_wrap_around():
    n_envs = 2
    buffer = LabelledReplayBuffer(100, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=n_envs)
    size = buffer.buffer_size  # rows: SB3 sizes the buffer in transitions over all envs
    assert size == 50
    gate = threading.Event()
    gate.set()
    labeller = RewardLabeller(create_reward_method("reward_fn5"), batch_size=4, capacity=16)
    buffer.attach(labeller)
    sink = labeller.sink

    def gated_sink(keys, rewards, scores):
        gate.wait()
        sink(keys, rewards, scores)

    labeller.sink = gated_sink
    for row in range(120):  # 2.4 laps of the ring
        buffer.add(*replay_step(row, n_envs))
    labeller.flush()
    gate.clear()  # from now on labels are held back: new rows stay unlabelled
    for row in range(120, 126):
        buffer.add(*replay_step(row, n_envs))
    first, end = buffer.labelled_rows()
    assert (first, end) == (126 - size, 120)
    for _ in range(20):
        sample = buffer.sample(64)
        rows = sample.observations["state"][:, 0].numpy().astype(int)
        assert rows.min() >= first and rows.max() < end
        # each sampled reward is the label of its own transition (one of the row's two envs)
        reward = sample.rewards.numpy().ravel()
        candidates = np.stack([expected_fn5(rows * n_envs), expected_fn5(rows * n_envs + 1)])
        assert np.all(np.isclose(candidates, reward).any(axis=0))
    gate.set()
    labeller.flush()
    assert buffer.labelled_rows() == (126 - size, 126)
    positions = np.arange(126 - size, 126) % size
    np.testing.assert_allclose(
        buffer.rewards[positions],
        expected_fn5(np.arange(126 - size, 126)[:, None] * n_envs + np.arange(n_envs)),
    )
    labeller.close()


def test_replay_buffer_waits_for_the_first_labels_instead_of_sampling_placeholders():
    buffer = LabelledReplayBuffer(100, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1)
    gate = threading.Event()
    labeller = RewardLabeller(create_reward_method("reward_fn5"), batch_size=1, capacity=8)
    buffer.attach(labeller)
    sink = labeller.sink
    labeller.sink = lambda keys, rewards, scores: (gate.wait(), sink(keys, rewards, scores))
    buffer.add(*replay_step(0, 1))
    threading.Timer(0.3, gate.set).start()
    started = time.perf_counter()
    sample = buffer.sample(8)
    assert time.perf_counter() - started > 0.2
    np.testing.assert_allclose(sample.rewards.numpy().ravel(), expected_fn5(np.zeros(8, int)))
    labeller.close()


def test_replay_buffer_save_and_load_round_trip(tmp_path):
    buffer = LabelledReplayBuffer(30, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1)
    labeller = RewardLabeller(create_reward_method("reward_fn5"), batch_size=4, capacity=8)
    buffer.attach(labeller)
    for row in range(40):
        buffer.add(*replay_step(row, 1))
    labeller.flush()
    buffer.save_to(tmp_path / "rb")
    restored = LabelledReplayBuffer(30, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1)
    restored.load_from(tmp_path / "rb")
    assert (restored.pos, restored.full, restored.rows_added) == (buffer.pos, buffer.full, 40)
    assert restored.labelled_rows() == buffer.labelled_rows() == (10, 40)
    np.testing.assert_array_equal(restored.rewards, buffer.rewards)
    np.testing.assert_array_equal(restored.observations["state"], buffer.observations["state"])
    labeller.close()


def episodes_step(step: int, n_envs: int, rng: np.random.Generator):
    """A vector step of episodes 7 steps long (env e's offset by e): obs t, next obs t + 1, and at an
    episode's end a terminal observation unlike the next episode's first (as SB3's VecEnv gives)."""
    t = step + np.arange(n_envs)  # under 250 in these tests, so t + 1 fits the uint8 BEV
    ends = t % 7 == 6
    obs = {
        key: np.broadcast_to(t.reshape(-1, *[1] * len(space.shape)), (n_envs, *space.shape)).astype(
            space.dtype
        )
        for key, space in OBS_SPACE.spaces.items()
    }
    next_obs = {key: value + 1 for key, value in obs.items()}
    for key in next_obs:
        next_obs[key][ends] = 200 + rng.integers(0, 3)
    infos = [{STATE_INFO_KEY: one_state(step * n_envs + env)} for env in range(n_envs)]
    actions = rng.uniform(-1, 1, (n_envs, 2)).astype(np.float32)
    return obs, next_obs, actions, np.zeros(n_envs, np.float32), ends.astype(np.float32), infos


def next_observations_of_every_row(buffer: LabelledReplayBuffer, used: int) -> dict[str, np.ndarray]:
    """The buffer's next observations of its `used` rows, shaped (used, n_envs, ...)."""
    pos, env = np.meshgrid(np.arange(used), np.arange(buffer.n_envs), indexing="ij")
    found = buffer.next_observations_at(pos.ravel(), env.ravel())
    return {key: value.reshape(used, buffer.n_envs, *value.shape[1:]) for key, value in found.items()}


@pytest.mark.parametrize("steps", [23, 130])  # part of a lap, and 2.6 laps of the 50-row ring
def test_the_buffer_keeps_only_the_next_observations_it_cannot_rebuild_in_memory_and_on_disk(tmp_path, steps):
    n_envs, rng = 2, np.random.default_rng(0)
    buffer = LabelledReplayBuffer(100, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=n_envs)
    labeller = RewardLabeller(create_reward_method("reward_fn5"), batch_size=4, capacity=16)
    buffer.attach(labeller)
    size = buffer.buffer_size
    truth = {
        key: np.zeros((size, n_envs, *space.shape), space.dtype) for key, space in OBS_SPACE.spaces.items()
    }
    for step in range(steps):
        obs, next_obs, *rest = episodes_step(step, n_envs, rng)
        buffer.add(obs, next_obs, *rest)
        for key in truth:
            truth[key][step % size] = next_obs[key]
    labeller.flush()
    used = size if buffer.full else buffer.pos
    ends = int(buffer.dones[:used].sum())
    assert ends <= len(buffer.breaks) <= ends + n_envs  # the episode ends, and the newest row of each env
    assert buffer.next_observations == {}
    for key, value in next_observations_of_every_row(buffer, used).items():
        np.testing.assert_array_equal(value, truth[key][:used])

    buffer.save_to(tmp_path / "rb")
    saved = np.load(tmp_path / "rb" / "next_obs_bev_values.npy")
    assert len(saved) == len(buffer.breaks)
    restored = LabelledReplayBuffer(100, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=n_envs)
    restored.load_from(tmp_path / "rb")
    for key in OBS_SPACE.spaces:
        np.testing.assert_array_equal(restored.observations[key][:used], buffer.observations[key][:used])
    for key, value in next_observations_of_every_row(restored, used).items():
        np.testing.assert_array_equal(value, truth[key][:used])
    for name in ("actions", "rewards", "dones"):
        np.testing.assert_array_equal(getattr(restored, name), getattr(buffer, name))

    legacy = tmp_path / "legacy"  # a folder written before next observations were thinned
    legacy.mkdir()
    arrays = {f"obs_{k}": v for k, v in buffer.observations.items()}
    arrays |= {f"next_obs_{k}": v for k, v in truth.items()}
    arrays |= {name: getattr(buffer, name) for name in ("actions", "rewards", "dones", "timeouts")}
    for name, array in arrays.items():
        np.save(legacy / f"{name}.npy", array[:used])
    meta = json.loads((tmp_path / "rb" / "buffer.json").read_text())
    meta = {k: meta[k] for k in ("pos", "full", "rows_added", "n_envs", "rows_used")} | {
        "arrays": list(arrays)
    }
    (legacy / "buffer.json").write_text(json.dumps(meta))
    old = LabelledReplayBuffer(100, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=n_envs)
    old.load_from(legacy)
    for key, value in next_observations_of_every_row(old, used).items():
        np.testing.assert_array_equal(value, truth[key][:used])
    old.attach(resumed := RewardLabeller(create_reward_method("reward_fn5"), batch_size=4, capacity=16))
    obs, next_obs, *rest = episodes_step(steps, n_envs, rng)  # the resumed run goes on
    old.add(obs, next_obs, *rest)
    assert len(old.breaks) <= ends + 2 * n_envs
    resumed.close()
    labeller.close()


def rollout_infos(step: int, n_envs: int) -> list[dict]:
    return [{STATE_INFO_KEY: one_state(step * n_envs + env)} for env in range(n_envs)]


def test_rollout_labels_are_added_before_advantages_and_stale_ones_dropped():
    n_envs, n_steps = 2, 16
    buffer = LabelledRolloutBuffer(
        n_steps, OBS_SPACE, ACT_SPACE, device="cpu", gamma=0.9, gae_lambda=1.0, n_envs=n_envs
    )
    gate = threading.Event()
    labeller = RewardLabeller(create_reward_method("reward_fn5"), batch_size=4, capacity=64)
    buffer.attach(labeller)
    sink = labeller.sink
    labeller.sink = lambda keys, rewards, scores: (gate.wait(), sink(keys, rewards, scores))
    # an abandoned rollout: its labels arrive after reset() and must not land in the next one
    for step in range(3):
        buffer.submit_step(rollout_infos(100 + step, n_envs))
    buffer.reset()
    gate.set()
    labeller.flush()
    assert not buffer.labels.any()
    obs = {key: np.zeros((n_envs, *space.shape), space.dtype) for key, space in OBS_SPACE.spaces.items()}
    bootstrap = np.full(n_envs, 0.25, np.float32)  # what SB3 adds for a timeout: gamma * V(terminal obs)
    for step in range(n_steps):
        buffer.submit_step(rollout_infos(step, n_envs))
        buffer.add(
            obs, np.zeros((n_envs, 2)), bootstrap, np.zeros(n_envs), torch.zeros(n_envs), torch.zeros(n_envs)
        )
    buffer.compute_returns_and_advantage(torch.zeros(n_envs), np.ones(n_envs))
    labels = expected_fn5(np.arange(n_steps)[:, None] * n_envs + np.arange(n_envs))
    np.testing.assert_allclose(buffer.rewards, labels + bootstrap, rtol=1e-6)
    # with gae_lambda = 1, zero values and dones at the end: the last step's return is its reward
    np.testing.assert_allclose(buffer.returns[-1], labels[-1] + bootstrap, rtol=1e-6)
    labeller.close()


def test_frames_leave_the_infos_once_submitted(tiny_encoder):
    buffer = LabelledReplayBuffer(10, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1)
    labeller = RewardLabeller(create_reward_method("vlm_rl"), tiny_encoder, batch_size=2, capacity=4)
    buffer.attach(labeller)
    obs, next_obs, actions, rewards, dones, infos = replay_step(0, 1)
    infos[0][FRAME_INFO_KEY] = np.zeros((32, 32, 3), np.uint8)
    buffer.add(obs, next_obs, actions, rewards, dones, infos)
    assert FRAME_INFO_KEY not in infos[0]
    labeller.flush()
    assert buffer.labelled_rows() == (0, 1)
    labeller.close()


def test_a_100k_replay_buffer_of_the_default_observation_fits_in_3_gb():
    from vlmrl.render.bev import BEV_CHANNELS, BEV_SPEC

    space = observation_space((len(BEV_CHANNELS), BEV_SPEC.size_px, BEV_SPEC.size_px), 15)
    buffer = LabelledReplayBuffer(100_000, space, ACT_SPACE, device="cpu")  # zero pages: nothing resident yet
    total = sum(array.nbytes for array in buffer._row_arrays().values())  # next observations: breaks only
    assert total <= 3e9, f"{total / 1e9:.2f} GB"


def test_replay_buffer_n_step_returns_stop_at_episode_ends_and_unlabelled_rows():
    n_envs, n_steps, gamma = 2, 3, 0.9
    buffer = LabelledReplayBuffer(
        60, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=n_envs, n_steps=n_steps, gamma=gamma
    )
    labeller = RewardLabeller(create_reward_method("reward_fn5"), batch_size=4, capacity=16)
    buffer.attach(labeller)
    sink, gate = labeller.sink, threading.Event()
    labeller.sink = lambda keys, rewards, scores: (gate.wait(), sink(keys, rewards, scores))
    gate.set()

    def ended(row: int, env: int) -> tuple[bool, bool]:
        """(done, timeout): env 0 terminates every 7th row, env 1 is truncated every 5th."""
        return (row % 7 == 6, False) if env == 0 else (row % 5 == 4, row % 5 == 4)

    def add(row: int) -> None:
        obs = {key: np.zeros((n_envs, *space.shape), space.dtype) for key, space in OBS_SPACE.spaces.items()}
        next_obs = {key: value.copy() for key, value in obs.items()}
        obs["state"][:, 0], obs["state"][:, 1] = row, np.arange(n_envs)
        next_obs["state"][:, 0] = row + 1000
        done = np.array([ended(row, env)[0] for env in range(n_envs)], np.float32)
        infos = [
            {STATE_INFO_KEY: one_state(row * n_envs + env), "TimeLimit.truncated": ended(row, env)[1]}
            for env in range(n_envs)
        ]
        buffer.add(
            obs, next_obs, np.zeros((n_envs, 2), np.float32), np.zeros(n_envs, np.float32), done, infos
        )

    for row in range(75):  # 2.5 laps of the 30-row ring
        add(row)
    labeller.flush()
    gate.clear()  # the next rows stay unlabelled: returns must stop before them
    for row in range(75, 78):
        add(row)
    end = buffer.labelled_rows()[1]
    assert end == 75

    def expected(row: int, env: int) -> tuple[float, int, float, float]:
        """(return, last row summed, bootstrap discount, done) by the definition, one step at a time."""
        ret, k = 0.0, 0
        while True:
            ret += gamma**k * float(expected_fn5(np.array((row + k) * n_envs + env)))
            done, timeout = ended(row + k, env)
            if done or k == n_steps - 1 or row + k + 1 >= end:
                return ret, row + k, gamma ** (k + 1), float(done and not timeout)
            k += 1

    for _ in range(10):
        sample = buffer.sample(64)
        rows = sample.observations["state"][:, 0].numpy().astype(int)
        envs = sample.observations["state"][:, 1].numpy().astype(int)
        for i, (row, env) in enumerate(zip(rows, envs, strict=True)):
            ret, last, discount, done = expected(row, env)
            assert sample.rewards[i, 0].item() == pytest.approx(ret, rel=1e-5)
            assert sample.next_observations["state"][i, 0].item() == last + 1000
            assert sample.discounts[i, 0].item() == pytest.approx(discount, rel=1e-6)
            assert sample.dones[i, 0].item() == done
    gate.set()
    labeller.close()


def test_replay_buffer_memory_warning_counts_only_what_it_stores(monkeypatch):
    """SB3 warns when obs + next obs exceed the available memory; this buffer stores the observations once."""
    import psutil

    probe = LabelledReplayBuffer(1000, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1)
    stored = sum(a.nbytes for a in [*probe.observations.values(), probe.actions, probe.rewards, probe.dones])
    observations = sum(a.nbytes for a in probe.observations.values())
    real = psutil.virtual_memory()
    # SB3's own count (observations twice) exceeds both; only the second is too little for this buffer
    for available, warned in ((stored + observations // 2, False), (stored - 1, True)):
        monkeypatch.setattr(psutil, "virtual_memory", lambda a=available: real._replace(available=a))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            LabelledReplayBuffer(1000, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1)
        messages = [str(w.message) for w in caught]
        assert not any("apparently enough memory" in m for m in messages), messages
        assert any("lower algo.sac.buffer_size" in m for m in messages) == warned, messages


def crash_episodes_step(row: int, n_envs: int = 2):
    """A vector step where env 0's episodes end every 10th row, in a collision except on rows 49 and 51
    (a crash 2 rows into its episode), and env 1's every 10th row without one."""
    obs, next_obs, actions, rewards, _, infos = replay_step(row, n_envs)
    obs["state"][:, 1] = np.arange(n_envs)
    crash = row % 10 == 9 and row != 49 or row == 51
    done = np.array([crash or row == 49, row % 10 == 9], np.float32)
    infos[0][STATE_INFO_KEY].collided = np.asarray(crash)
    return obs, next_obs, actions, rewards, done, infos


def test_crash_share_draws_that_share_of_each_batch_from_the_windows_before_collisions(tmp_path):
    n_envs, window = 2, 4
    buffer = LabelledReplayBuffer(
        120, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=n_envs, crash_share=0.5, crash_window_steps=window
    )
    labeller = RewardLabeller(create_reward_method("reward_fn5"), batch_size=4, capacity=16)
    buffer.attach(labeller)
    for row in range(75):  # 1.25 laps of the 60-row ring: the crash at row 9 is evicted
        buffer.add(*crash_episodes_step(row, n_envs))
    labeller.flush()
    crashes = [(19, 0, 10), (29, 0, 20), (39, 0, 30), (51, 0, 50), (59, 0, 52), (69, 0, 60)]
    assert buffer.crashes == crashes  # the one at row 9 left with its row (first is 15)
    first, end = buffer.labelled_rows()
    windows = {(row, 0) for row in range(16, 20)} | {(row, 0) for row in range(26, 30)}
    # the crash at 51 came 2 rows into its episode; 9's window is evicted, 19's is whole (first is 15)
    windows |= {(row, 0) for row in (36, 37, 38, 39, 50, 51, 56, 57, 58, 59, 66, 67, 68, 69)}
    drawn: list[set[tuple[int, int]]] = [set(), set()]
    for _ in range(200):
        sample = buffer.sample(64)
        rows = sample.observations["state"][:, 0].numpy().astype(int).tolist()
        envs = sample.observations["state"][:, 1].numpy().astype(int).tolist()
        assert min(rows) >= first and max(rows) < end
        pairs = list(zip(rows, envs, strict=True))
        drawn[0] |= set(pairs[:32])
        drawn[1] |= set(pairs[32:])
    assert drawn[0] == windows  # every row of every window, and nothing else
    assert len(drawn[1] - windows) > 50  # the other half uniformly over rows and envs
    buffer.save_to(tmp_path / "rb")
    restored = LabelledReplayBuffer(
        120, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=n_envs, crash_share=0.5, crash_window_steps=window
    )
    restored.load_from(tmp_path / "rb")
    assert restored.crashes == buffer.crashes == crashes
    np.testing.assert_array_equal(restored.episode_starts, [70, 70])
    labeller.close()


def test_crash_share_samples_uniformly_until_the_first_crash_is_labelled():
    buffer = LabelledReplayBuffer(100, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1, crash_share=0.5)
    labeller = RewardLabeller(create_reward_method("reward_fn5"), batch_size=1, capacity=8)
    buffer.attach(labeller)
    for row in range(8):
        buffer.add(*replay_step(row, 1))
    labeller.flush()
    rows = np.concatenate([buffer.sample(64).observations["state"][:, 0].numpy() for _ in range(20)])
    assert set(rows.astype(int).tolist()) == set(range(8))
    labeller.close()
