# The README's main job: `python -m gsljax.train` with no --config runs exactly this: TrainConfig()
# (gsljax.actor_critic; tests/test_configs.py keeps them equal). The best agent we have trained in about 12 minutes on the 2-core
# CPU: PPO on the egocentric observation (the inverse model's f_hat, u_hat and h with the measurements, in a
# window centred on the agent). Fields not given here keep the TrainConfig defaults (the paper's A3C
# hyperparameters: discount 0.95, entropy 0.01, value 0.5, GAE tau 1, max grad norm 50).
env:
  reward: concentration        # eq. (11)
  observation: egocentric_model # 15 x 15 window on the agent: inside, O, visited, f_hat, u_hat, h
algorithm: ppo                 # 4 epochs x 4 minibatches, clip 0.2
lr: 3.0e-4
normalize_advantages: true
num_envs: 256
num_steps: 20                  # the paper's forward steps
total_env_steps: 5120000       # ~9 min of training here (~10 000 env-steps/s, PPO, one CPU device per core), then ~3 min of scoring
updates_per_chunk: 20
