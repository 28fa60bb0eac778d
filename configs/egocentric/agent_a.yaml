# README Table 1 (ours): the paper's Observation Agent A: reward eq. (11), observation O + u_hat.
# The default run's PPO settings (configs/default.yaml) on the agent-centred window of that observation
# (gsljax.env.observations.egocentric_sources), 1.54 M env steps. The table's rows are 3 seeds:
#   python -m gsljax.train --config configs/egocentric/agent_a.yaml --seeds 3 --out runs/agent_a
env:
  reward: concentration
  observation: egocentric_sources
algorithm: ppo
lr: 3.0e-4
normalize_advantages: true
num_envs: 256
num_steps: 20
total_env_steps: 1536000
updates_per_chunk: 20
