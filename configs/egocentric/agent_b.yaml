# README Table 1 (ours): the paper's Observation Agent B: reward eq. (11), observation O + f_hat.
# The default run's PPO settings (configs/default.yaml) on the agent-centred window of that observation
# (gsljax.env.observations.egocentric_concentration), 1.54 M env steps. The table's rows are 3 seeds:
#   python -m gsljax.train --config configs/egocentric/agent_b.yaml --seeds 3 --out runs/agent_b
env:
  reward: concentration
  observation: egocentric_concentration
algorithm: ppo
lr: 3.0e-4
normalize_advantages: true
num_envs: 256
num_steps: 20
total_env_steps: 1536000
updates_per_chunk: 20
