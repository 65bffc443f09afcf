"""The shipped sandbox VLMs (the configs' model unless a test names another): load offline, unit-norm
deterministic embeddings, frozen MiniLM text tower, a short training run that lowers the contrastive loss,
and the evaluation command."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vlmrl.cli import main
from vlmrl.config import DEFAULT_VLM_MODEL
from vlmrl.sandbox.captions import Place, Situation, caption_bank
from vlmrl.vlm.sandbox import SHIPPED_MODELS, model_folder
from vlmrl.vlm.sandbox.model import FROZEN_PREFIX, build_model, load_model, minilm_folder

MAX_SHIPPED_MB = 25.0


@pytest.fixture(scope="module")
def encoder():
    from vlmrl.vlm import load_encoder

    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("HF_HUB_OFFLINE", "1")
        patch.setenv("TRANSFORMERS_OFFLINE", "1")
        yield load_encoder(DEFAULT_VLM_MODEL, device="cpu")


@pytest.fixture(scope="module")
def frames():
    from vlmrl.maps import load_map
    from vlmrl.sandbox.scenes import SceneSampler

    sampler = SceneSampler(load_map("grid_small"))
    rng = np.random.default_rng(0)
    kinds = [Situation.CLEAR, Situation.COLLISION_REAR, Situation.IMMINENT_SIDE, Situation.TRAFFIC]
    return np.stack([sampler.render(sampler.sample(k, Place.ROAD, rng)) for k in kinds])


def test_shipped_weights_are_small_and_load_offline(encoder):
    from vlmrl.vlm.sandbox.model import SandboxEncoder

    for name in SHIPPED_MODELS:
        size_mb = sum(p.stat().st_size for p in model_folder(name).iterdir()) / 2**20
        assert size_mb <= MAX_SHIPPED_MB, name
    assert isinstance(encoder, SandboxEncoder) and encoder.name == DEFAULT_VLM_MODEL
    assert encoder.embed_dim == 384


def test_embeddings_are_unit_norm_and_deterministic(encoder, frames):
    images = encoder.encode_images(frames)
    again = encoder.encode_images(frames[::-1].copy())[::-1]
    assert images.shape == (len(frames), 384) and images.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(images, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(images, again, atol=1e-5)
    texts = encoder.encode_text(["A crash happened", "An empty road"])
    np.testing.assert_allclose(np.linalg.norm(texts, axis=1), 1.0, atol=1e-5)
    assert not np.allclose(images[0], images[1])


def test_text_tower_is_the_frozen_package_minilm(encoder):
    from safetensors.torch import load_file
    from sentence_transformers import SentenceTransformer

    texts = ["Two cars have collided with each other on the road", "The road is clear"]
    reference = SentenceTransformer(str(minilm_folder()), device="cpu").encode(
        texts, normalize_embeddings=True
    )
    text = encoder.model.text
    tokens = encoder.tokenizer(texts)
    mask = (tokens != text.config.pad_token_id).long()
    with torch.inference_mode():
        pooled = text.pooler(text.transformer(input_ids=tokens, attention_mask=mask), mask)
    pooled = torch.nn.functional.normalize(pooled, dim=-1).numpy()
    np.testing.assert_allclose(pooled, reference, atol=1e-5)
    package = load_file(str(minilm_folder() / "model.safetensors"))
    ours = {
        k.removeprefix(FROZEN_PREFIX): v
        for k, v in encoder.model.state_dict().items()
        if k.startswith(FROZEN_PREFIX)
    }
    for key, value in ours.items():
        torch.testing.assert_close(value, package[key], rtol=0, atol=0)


@pytest.fixture
def one_thread():
    """One torch thread: on a shared 2-core machine two spinning threads can be many times slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_caption_features_do_not_depend_on_the_padding_cut():
    """The training bank's MiniLM features, computed on batches cut to their longest caption, equal those of
    captions padded to the full context length (padding is masked out of attention and pooling)."""
    from vlmrl.sandbox.train import pooled_minilm_features
    from vlmrl.vlm.sandbox.model import DEFAULT_MODEL_CFG, tokenizer_for

    model, tokenizer = build_model(), tokenizer_for(DEFAULT_MODEL_CFG)
    texts = ["A crash", "Two cars have collided with each other on the road at a busy junction", "Nobody"]
    cut = pooled_minilm_features(model, tokenizer, texts, progress=False, batch=2)
    tokens = tokenizer(texts)
    mask = (tokens != model.text.config.pad_token_id).long()
    assert int(mask.sum(dim=1).max()) < tokens.shape[1]  # the cut is real
    with torch.inference_mode():
        padded = model.text.pooler(model.text.transformer(input_ids=tokens, attention_mask=mask), mask)
    torch.testing.assert_close(cut, padded, atol=1e-5, rtol=0)


def test_short_training_run_lowers_the_contrastive_loss(tmp_path, one_thread):
    from vlmrl.maps import load_map
    from vlmrl.sandbox.train import (
        CaptionTargets,
        SceneBatches,
        TrainSettings,
        contrastive_loss,
        train_sandbox,
    )
    from vlmrl.vlm.sandbox.model import DEFAULT_MODEL_CFG, tokenizer_for

    graph = load_map("grid_small")
    settings = TrainSettings(
        towns=["grid_small"], steps=16, batch_size=24, warmup_steps=3, lr=2e-3, captions_per_template=2
    )
    about = train_sandbox(settings, tmp_path, graphs=[graph], progress=False, log=lambda _: None)
    assert about["steps"] == 16
    torch.manual_seed(settings.seed)
    fresh = build_model().eval()  # the same initial weights the run started from
    assert not any(p.requires_grad for p in fresh.text.transformer.parameters())
    trained, config = load_model(tmp_path)
    assert config["vlmrl_sandbox"]["settings"]["towns"] == ["grid_small"]
    targets = CaptionTargets(trained, tokenizer_for(DEFAULT_MODEL_CFG), caption_bank(2), progress=False)
    pixels, situations, places = SceneBatches([graph], DEFAULT_MODEL_CFG, seed=123).draw(64)
    caption_ids = targets.sample(situations, places, np.random.default_rng(0))
    with torch.no_grad():
        before = float(contrastive_loss(fresh, pixels, situations, places, caption_ids, targets))
        after = float(contrastive_loss(trained, pixels, situations, places, caption_ids, targets))
    print(f"contrastive loss on a held-out batch: {before:.3f} before, {after:.3f} after")
    assert after < before - 0.05, (before, after)


def test_eval_command_prints_an_auc_per_goal_pair(capsys):
    assert (
        main(["vlm", "eval-sandbox", "--map", "grid_small", "--frames", "30", "--device", "cpu", "--json"])
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert [p["name"] for p in result["pairs"]] == ["paper", "paraphrase-1", "paraphrase-2", "paraphrase-3"]
    assert result["frames"] == {"clear": 12, "collision": 6, "imminent": 6, "safe_traffic": 6}
    assert all(0.0 <= p[k] <= 1.0 for p in result["pairs"] for k in ("auc", "auc_vs_safe_traffic"))
    walkers = ("pedestrian_hit", "pedestrian_imminent", "pedestrian_crossing", "pedestrian_sidewalk")
    assert result["pedestrian_frames"] == dict.fromkeys(walkers, 3)
    pedestrian_keys = {
        "auc_hit_vs_crossing",
        "auc_hit_vs_clear",
        "auc_hit_vs_sidewalk",
        "auc_imminent_vs_crossing",
        "auc_imminent_vs_clear",
    }
    for pair in result["pairs"]:
        assert set(pair["pedestrians"]) == pedestrian_keys
        assert all(0.0 <= auc <= 1.0 for auc in pair["pedestrians"].values())


def test_eval_rollouts_score_real_crashes_and_close_autopilot_traffic(capsys):
    argv = ["vlm", "eval-sandbox", "--map", "grid_small", "--frames", "20", "--rollouts", "1", "--json"]
    assert main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result["rollout_frames"]) == {
        "collision",
        "imminent",
        "last_second",
        "clear",
        "safe_traffic",
        "close_traffic",
        "queued_ahead",
    }
    assert result["rollout_frames"]["collision"] == 1
    assert result["rollout_frames"]["imminent"] <= result["rollout_frames"]["last_second"] <= 15
    paper = result["pairs"][0]
    for key in (
        "auc_vs_close_traffic",
        "auc_imminent_vs_close_traffic",
        "auc_last_second_vs_close_traffic",
        "auc_queued_ahead_vs_close_traffic",
    ):
        assert key in paper["rollouts"]
    bands = paper["rollouts"]["last_second_by_ego_speed"]
    assert [b["speed_kmh"] for b in bands] == [[0, 30], [30, 50], [50, 70], [70, None]]
    assert sum(b["frames"] for b in bands) == result["rollout_frames"]["last_second"]
    no_close_traffic = result["rollout_frames"]["close_traffic"] == 0
    for band in bands:  # a band's AUC exists exactly when it and close traffic hold frames
        assert (band["auc"] is None) == (band["frames"] == 0 or no_close_traffic)
    for kind, (low, mid, high) in paper["rollout_clg_percentiles"].items():
        assert -1.0 <= low <= mid <= high <= 1.0, kind  # half a difference of two cosines
    assert paper["rollout_clg_percentiles"]["collision"][1] < paper["rollout_clg_percentiles"]["clear"][1]


def test_eval_command_rejects_a_missing_goals_file(capsys, tmp_path):
    assert main(["vlm", "eval-sandbox", "--goals", str(tmp_path / "none.json"), "--frames", "24"]) == 2
    assert "goals file" in capsys.readouterr().err


@pytest.fixture(scope="module")
def held_out_scenes():
    """Rendered collision and passing-traffic frames on the model's held-out town."""
    from vlmrl.maps import load_map
    from vlmrl.sandbox.scenes import SceneSampler

    sampler = SceneSampler(load_map("grid_large"))
    rng = np.random.default_rng(7)
    kinds = {"collision": Situation.COLLISION_SIDE, "passing": Situation.PASSING}
    return {
        name: np.stack([sampler.render(sampler.sample(kind, Place.ROAD, rng)) for _ in range(24)])
        for name, kind in kinds.items()
    }


@pytest.mark.parametrize("config", ["vlm_rl", "vlm_rl_pos", "vlm_rl_neg"])
def test_config_windows_fit_the_shipped_model(config, encoder, held_out_scenes):
    """The CLG windows of the sandbox configs: a crash asks for (nearly) target speed 0, a car passing
    in the oncoming lane for (nearly) full speed; a retrained model with another scale fails here."""
    from vlmrl.config import load_config
    from vlmrl.rewards import reward_method_from_config

    method = reward_method_from_config(load_config(config))
    prompts = method.embed_prompts(encoder)
    normalised = {
        name: method.normalised(method.score(encoder.encode_images(frames), prompts)).mean()
        for name, frames in held_out_scenes.items()
    }
    assert normalised["collision"] < 0.25 and normalised["passing"] > 0.75, normalised


def test_vlm_sr_threshold_splits_crashes_from_passing_traffic(encoder, held_out_scenes):
    from vlmrl.config import load_config
    from vlmrl.rewards import reward_method_from_config

    method = reward_method_from_config(load_config("vlm_sr"))
    prompts = method.embed_prompts(encoder)
    success = {
        name: (method.score(encoder.encode_images(frames), prompts) > method.params.threshold).mean()
        for name, frames in held_out_scenes.items()
    }
    assert success["collision"] < 0.2 and success["passing"] > 0.8, success


def _rear_end_run(graph, seed: int, crash: bool):
    """The ego on a route of an empty town with one car standing 60 m along it: held at 23 km/h into the
    car (`crash`) or driven by the autopilot, which stops behind it; (frames, ended by a collision)."""
    from vlmrl.core.state import Termination
    from vlmrl.envs.autopilot import Autopilot
    from vlmrl.envs.driving_env import DrivingEnv
    from vlmrl.sim.world import SimWorld

    env = DrivingEnv(SimWorld(graph, seed=seed), traffic="empty", seed=seed)
    env.reset(seed=seed)
    plan = env.route
    lane = int(plan.lanes[60])
    along = np.linspace(0.0, graph.lane_length_m[lane], 400)
    s = along[np.argmin([np.linalg.norm(graph.lane_point(lane, x)[0] - plan.waypoints[60]) for x in along])]
    env.world.add_vehicle(list(dict.fromkeys(plan.lanes[60:].tolist())), float(s), desired_speed_ms=0.0)
    pilot, frames = Autopilot(), []
    for _ in range(400):
        action = pilot(env)
        if crash:
            action[1] = float(np.clip(1.5 * (23.0 / 3.6 - env.snapshot.ego_speed_ms), -1.0, 1.0))
        _, _, terminated, truncated, info = env.step(action)
        frames.append(env.vlm_frame().copy())
        if terminated or truncated:
            return frames, int(info["state"].termination) == Termination.COLLISION
    return frames, False


def test_target_speed_drops_before_rear_ending_a_standing_car(encoder):
    """The issue's case, on the held-out town: driving at 23 km/h into a standing car, the frame 0.4 s
    before contact asks for a clearly lower target speed (the vlm_rl config's window) than the autopilot
    waiting behind the same car, and the contact frame for about 0. One frame is one drawing, so each is
    judged by the median of three runs (the first model asked for full speed until contact: 1.0 at 2 s,
    1 s and 0.4 s)."""
    from vlmrl.config import load_config
    from vlmrl.maps import load_map
    from vlmrl.rewards import reward_method_from_config

    graph = load_map("grid_large")
    method = reward_method_from_config(load_config("vlm_rl"))
    prompts = method.embed_prompts(encoder)

    def normalised(frames):
        return method.normalised(method.score(encoder.encode_images(np.stack(frames)), prompts))

    before = []  # per run: 1 s, 0.4 s and 0 s before contact (15 Hz)
    for seed in (1, 2, 3):
        frames, crashed = _rear_end_run(graph, seed=seed, crash=True)
        assert crashed
        before.append(normalised([frames[-16], frames[-7], frames[-1]]))
    one_s, close, contact = np.median(before, axis=0)
    frames, crashed = _rear_end_run(graph, seed=1, crash=False)
    assert not crashed
    waiting = normalised(frames[-30:]).mean()
    assert close < one_s < 0.9 and close < waiting - 0.15, (before, waiting)
    assert contact < 0.1 and max(run[2] for run in before) < 0.2, before


def test_the_shipped_pedestrian_model_tells_a_hit_walker_from_one_crossing_ahead(held_out_scenes):
    """vlmrl-sandbox-pedestrians (vlm_rl_pedestrians' model) on its held-out town: the paper's pair scores a
    walker hit by the ego above one crossing safely ahead, and its config's window still asks for about 0
    in a car crash and about full speed beside passing traffic."""
    from vlmrl.config import load_config
    from vlmrl.maps import load_map
    from vlmrl.rewards import reward_method_from_config
    from vlmrl.sandbox.evaluate import pedestrian_frames, roc_auc
    from vlmrl.vlm import load_encoder

    config = load_config("vlm_rl_pedestrians")
    encoder = load_encoder(config.vlm.model, device="cpu")
    method = reward_method_from_config(config)
    prompts = method.embed_prompts(encoder)
    frames, situations = pedestrian_frames(load_map("grid_large"), 200, seed=3, progress=False)
    pick = np.isin(situations, [Situation.PEDESTRIAN_HIT, Situation.PEDESTRIAN_CROSSING])
    danger = -method.score(encoder.encode_images(frames[pick]), prompts)
    assert roc_auc(danger, situations[pick] == Situation.PEDESTRIAN_HIT) > 0.9
    normalised = {
        name: method.normalised(method.score(encoder.encode_images(scenes), prompts)).mean()
        for name, scenes in held_out_scenes.items()
    }
    assert normalised["collision"] < 0.25 and normalised["passing"] > 0.75, normalised


def test_the_queues_model_asks_for_less_speed_behind_a_standing_car_than_behind_a_moving_one():
    """vlmrl-sandbox-queues on its held-out town, the vlm_rl window: standing close behind a standing car
    scores clearly below following a moving one, which, like passing traffic, keeps about full speed.
    (The followers model: 0.93 queued, 0.91 following.)"""
    from vlmrl.config import load_config
    from vlmrl.maps import load_map
    from vlmrl.rewards import reward_method_from_config
    from vlmrl.sandbox.scenes import SceneSampler
    from vlmrl.vlm import load_encoder

    encoder = load_encoder("vlmrl-sandbox-queues", device="cpu")
    method = reward_method_from_config(load_config("vlm_rl"))
    prompts = method.embed_prompts(encoder)
    sampler, rng = SceneSampler(load_map("grid_large")), np.random.default_rng(7)
    normalised = {}
    for situation in (Situation.QUEUED, Situation.FOLLOWING, Situation.PASSING):
        frames = np.stack([sampler.render(sampler.sample(situation, Place.ROAD, rng)) for _ in range(24)])
        normalised[situation.name] = method.normalised(
            method.score(encoder.encode_images(frames), prompts)
        ).mean()
    assert normalised["QUEUED"] < 0.75, normalised
    assert min(normalised["FOLLOWING"], normalised["PASSING"]) > 0.85, normalised


def test_caption_centre_scores_orders_the_situations_as_the_paper_pair_means_them():
    """The captions' own ordering of the paper pair, through the shipped model's text projection: a clear
    road above distant traffic above an imminent rear-end above a rear-end crash."""
    from vlmrl.sandbox.centres import caption_centre_scores
    from vlmrl.sandbox.evaluate import load_goals
    from vlmrl.vlm.sandbox.model import tokenizer_for

    model, config = load_model(model_folder(DEFAULT_VLM_MODEL))
    goals = load_goals()[:1]
    scores = caption_centre_scores(model, tokenizer_for(config["model_cfg"]), goals, captions=caption_bank(1))
    paper = scores[goals[0].name]
    assert set(paper) == {s.name.lower() for s in Situation}
    assert paper["clear"] > paper["traffic"] > paper["imminent_rear"] > paper["collision_rear"], paper


def test_caption_centre_scores_refuses_a_model_without_captions(capsys):
    assert main(["vlm", "caption-centres", "--model", "ViT-B-32/laion2b_s34b_b79k"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a sandbox model" in err
