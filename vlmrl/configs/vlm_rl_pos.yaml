# VLM-RL-pos (ablation): the positive goal only.
# Hyper-parameters as the reference implementation (reference spec 4.1); unlisted keys keep the
# defaults of vlmrl/config.py (SAC: buffer 100k, batch 256, gamma 0.98, tau 0.02, train_freq and
# gradient_steps 64, learning_starts 10k, gSDE; PPO: n_steps 1024, batch 64, 10 epochs, ent_coef 0.05).
name: vlm_rl_pos
seed: 100
env:
  world: sim
  map: grid_small
  traffic: regular
vlm:
  model: vlmrl-sandbox-followers
reward:
  method: vlm_rl_pos
  # Window on sim(pos) for the offline model, by the vlm_rl rule (docs/offline_vlm.md, "Thresholds"):
  # the median of its collision frames and of the autopilot's close-traffic frames.
  params: {theta_min: -0.15, theta_max: 0.2}
algo:
  name: sac
  net_arch: [500, 300]
  sac:
    learning_rate: 1.0e-4
    learning_rate_final: 5.0e-7
