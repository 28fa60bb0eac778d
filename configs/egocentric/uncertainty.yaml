# docs/reproduction.md Table 1 (ours): the paper's Uncertainty agent: reward eq. (15), observation O.
# The default run's PPO settings as Table 1 was trained (4 epochs x 4 minibatches) on the agent-centred
# window of that observation
# (gsljax.env.observations.egocentric), 1.54 M env steps. The table's rows are 3 seeds:
#   python -m gsljax.train --config configs/egocentric/uncertainty.yaml --seeds 3 --out runs/uncertainty
env:
  inverse: {prior_every: 5, overrelax: 1.0, significance: 0.0, learn_relative_noise: false, learn_shot_noise: false, learn_additive_noise: false}  # the paper's estimate, as recorded (configs/paper.yaml)
  reward: uncertainty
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
