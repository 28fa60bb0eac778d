# The paper's Fig. 3: the Concentration agent (reward eq. 11, observation O) on a 20 x 20 grid (sources keep
# the 2-cell border), against Greedy. The Table 1 settings (configs/egocentric/concentration.yaml: PPO on the
# agent-centred window of O, here 21 x 21) with the grid changed; the CLI runs 20 x 20 in float64.
#   python -m gsljax.train --config configs/egocentric/concentration_20x20.yaml --out runs/concentration_20x20
env:
  inverse: {prior_every: 5, overrelax: 1.0, significance: 0.0, learn_relative_noise: false, learn_shot_noise: false, learn_additive_noise: false}  # the paper's estimate, as recorded (configs/paper.yaml)
  scenario:
    shape: [20, 20]
  reward: concentration
  observation: egocentric
algorithm: ppo
ppo_epochs: 4                  # Table 1's runs were trained with 4 epochs x 4 minibatches (the default run's
ppo_minibatches: 4             # settings; 2 x 8 for a day, 2026-12-19): pinned so they reproduce
lr: 3.0e-4
normalize_advantages: true
num_envs: 256
num_steps: 20
total_env_steps: 1536000
updates_per_chunk: 20
lr_anneal: false               # a constant learning rate, as these runs were recorded (the default until 2026-12-21)
