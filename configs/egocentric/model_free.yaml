# README Table 1 (ours): the model_free agent as trained for the table — the default run's settings
# (configs/default.yaml) with reward model_free, observation egocentric_model, 1.54 M env steps (~4 min here, ~10 min with
# the EMD reward), seed 0. Run: python -m gsljax.train --config configs/egocentric/model_free.yaml --out runs/model_free
env:
  reward: model_free
  observation: egocentric_model
algorithm: ppo
lr: 3.0e-4
normalize_advantages: true
num_envs: 256
num_steps: 20
total_env_steps: 1536000
updates_per_chunk: 20
