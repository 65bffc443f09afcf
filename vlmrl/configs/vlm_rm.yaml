# VLM-RM: baseline-target projection reward (Rocamonde et al.).
# Hyper-parameters as the reference implementation (reference spec 4.1); unlisted keys keep the
# defaults of vlmrl/config.py (SAC: buffer 100k, batch 256, gamma 0.98, tau 0.02, train_freq and
# gradient_steps 64, learning_starts 10k, gSDE; PPO: n_steps 1024, batch 64, 10 epochs, ent_coef 0.05).
name: vlm_rm
seed: 100
env:
  world: sim
  map: grid_small
  traffic: regular
vlm:
  model: vlmrl-sandbox-followers
reward:
  method: vlm_rm
algo:
  name: sac
  net_arch: [500, 300]
  sac:
    learning_rate: 1.0e-4
    learning_rate_final: 5.0e-7
