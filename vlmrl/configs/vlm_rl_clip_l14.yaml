# VLM-RL with OpenCLIP ViT-L-14-quickgelu (the paper's CLIP-size study).
# Hyper-parameters as the reference implementation (reference spec 4.1); unlisted keys keep the
# defaults of vlmrl/config.py (SAC: buffer 100k, batch 256, gamma 0.98, tau 0.02, train_freq and
# gradient_steps 64, learning_starts 10k, gSDE; PPO: n_steps 1024, batch 64, 10 epochs, ent_coef 0.05).
# The paper names the architecture, not the weights; `openai` (the original CLIP ViT-L/14) is our choice.
name: vlm_rl_clip_l14
seed: 100
env:
  world: sim
  map: grid_small
  traffic: regular
vlm:
  model: ViT-L-14-quickgelu/openai
reward:
  method: vlm_rl
algo:
  name: sac
  net_arch: [500, 300]
  sac:
    learning_rate: 1.0e-4
    learning_rate_final: 5.0e-7
