# VLM-RL (SAC) in towns with traffic lights and walkers: the paper's method (as vlm_rl) with the lights
# cycling (the stop-line BEV channel, red lights counted), 30 pedestrians (their BEV channel) and the
# offline model that also saw walkers. Not measured in training yet: a starting point, not a result.
name: vlm_rl_pedestrians
seed: 100
env:
  world: sim
  map: grid_small
  traffic: regular
  traffic_lights: observe
  pedestrians: 30
vlm:
  model: vlmrl-sandbox-pedestrians
reward:
  method: vlm_rl
  # The pedestrian model's own CLG window by the vlm_rl rule (docs/offline_vlm.md, "Thresholds"):
  # `vlmrl vlm calibrate --model vlmrl-sandbox-pedestrians` gave [-0.193, 0.109] on grid_small.
  params: {theta_min: -0.2, theta_max: 0.1}
algo:
  name: sac
  net_arch: [500, 300]
  sac:
    learning_rate: 1.0e-4
    learning_rate_final: 5.0e-7
