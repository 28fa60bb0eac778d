# Concentration Agent on the 20 x 20 grid of the paper's Fig. 3 (sources keep the 2-cell border).
#   python -m gsljax.train --config configs/agents/concentration_20x20.yaml --out runs/concentration_20x20
env:
  inverse: {prior_every: 5, overrelax: 1.0, significance: 0.0, learn_relative_noise: false, learn_shot_noise: false, learn_additive_noise: false}  # the paper's estimate, as recorded (configs/paper.yaml)
  scenario:
    shape: [20, 20]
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
