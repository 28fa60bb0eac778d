# The README's main job: `python -m gsljax.train` with no --config runs exactly this (gsljax.train.DEFAULT_RUN;
# tests/test_configs.py keeps them equal). The best agent we have trained in about 15 minutes on the 2-core
# CPU: PPO on the compact observation with the inverse model's f_hat, u_hat and h as extra channels.
# Fields not given here keep the TrainConfig defaults (the paper's A3C hyperparameters: discount 0.95,
# entropy 0.01, value 0.5, GAE tau 1, max grad norm 50).
env:
  reward: concentration      # eq. (11)
  observation: compact_model # O, visited, agent, f_hat, u_hat, h as 14 x 14 channels
algorithm: ppo               # 4 epochs x 4 minibatches, clip 0.2
lr: 3.0e-4                   # after 307k env steps: running E_source 73 here vs 143 (unchanged) for A2C, lr 1e-4, compact
normalize_advantages: true
num_envs: 256
num_steps: 20                # the paper's forward steps
total_env_steps: 2560000     # ~11 min of training here (~4 000 env-steps/s with PPO), then ~5 min of evaluation
updates_per_chunk: 20
