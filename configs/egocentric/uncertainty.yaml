# README Table 1 (ours): the uncertainty agent as trained for the table — the default run's settings
# (configs/default.yaml) with reward uncertainty, observation egocentric_model, 1.54 M env steps (~4 min here, ~10 min with
# the EMD reward), seed 0. Run: python -m gsljax.train --config configs/egocentric/uncertainty.yaml --out runs/uncertainty
env:
  reward: uncertainty
  observation: egocentric_model
algorithm: ppo
lr: 3.0e-4
normalize_advantages: true
num_envs: 256
num_steps: 20
total_env_steps: 1536000
updates_per_chunk: 20
