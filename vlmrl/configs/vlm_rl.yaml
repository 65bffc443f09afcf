# VLM-RL (SAC): CLG reward with hierarchical synthesis, the paper's method.
# Hyper-parameters as the reference implementation (reference spec 4.1); unlisted keys keep the
# defaults of vlmrl/config.py (SAC: buffer 100k, batch 256, gamma 0.98, tau 0.02, train_freq and
# gradient_steps 64, learning_starts 10k, gSDE; PPO: n_steps 1024, batch 64, 10 epochs, ent_coef 0.05).
name: vlm_rl
seed: 100
env:
  world: sim
  map: grid_small
  traffic: regular
vlm:
  model: vlmrl-sandbox-followers
reward:
  method: vlm_rl
  # The offline model's own CLG window (docs/offline_vlm.md, "Thresholds"): theta_min at the median
  # score of its collision frames, theta_max at the median of the autopilot's close-traffic frames.
  # The reference's [-0.015, 0] is for OpenCLIP ViT-bigG-14 (the vlm_rl_clip_* configs keep it).
  params: {theta_min: -0.2, theta_max: 0.1}
algo:
  name: sac
  net_arch: [500, 300]
  sac:
    learning_rate: 1.0e-4
    learning_rate_final: 5.0e-7
