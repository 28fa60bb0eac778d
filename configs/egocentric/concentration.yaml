# README Table 1 (ours): the paper's Concentration agent: reward eq. (11), observation O (eq. 8).
# The default run's PPO settings (configs/default.yaml) on the agent-centred window of that observation
# (gsljax.env.observations.egocentric), 1.54 M env steps. The table's rows are 3 seeds:
#   python -m gsljax.train --config configs/egocentric/concentration.yaml --seeds 3 --out runs/concentration
env:
  reward: concentration
  observation: egocentric
algorithm: ppo
lr: 3.0e-4
normalize_advantages: true
num_envs: 256
num_steps: 20
total_env_steps: 1536000
updates_per_chunk: 20
