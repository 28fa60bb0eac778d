# Concentration Agent: reward eq. (11) (decrease of |f - f_hat|_1), observation I1 (eq. 8 as an image).
# Paper Sec. IV-C / V: A3C hyperparameters (lr 1e-4, discount 0.95, entropy 0.01, value 0.5, GAE tau 1,
# 20 forward steps, max grad norm 50) are set here (the TrainConfig defaults
# are the main job's PPO settings); run with
#   python -m gsljax.train --config configs/agents/concentration.yaml --out runs/concentration
env:
  inverse: {prior_every: 5, overrelax: 1.0, significance: 0.0, learn_relative_noise: false, learn_shot_noise: false, learn_additive_noise: false}  # the paper's estimate, as recorded (configs/paper.yaml)
  reward: concentration
  observation: image
network: image_centred    # per-cell features re-centred on the agent (gsljax.rl.networks; the paper names no network)
algorithm: a2c
lr: 1.0e-4
gamma: 0.95
gae_lambda: 1.0
ent_coef: 0.01
vf_coef: 0.5
max_grad_norm: 50.0
normalize_advantages: false
num_envs: 256
num_steps: 20
total_env_steps: 20000000
lr_anneal: false               # a constant learning rate, as these runs were recorded (the default until 2026-12-21)
