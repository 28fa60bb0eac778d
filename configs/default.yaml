# The README's main job: `python -m gsljax.train` with no --config runs exactly this: TrainConfig()
# (gsljax.actor_critic; tests/test_configs.py keeps them equal). The best agent we have trained in about 11 minutes on
# the 2-core CPU: PPO on the egocentric observation (the inverse model's f_hat, u_hat and h with the measurements, in a
# window centred on the agent). Fields not given here keep the TrainConfig defaults (the paper's A3C
# hyperparameters: discount 0.95, entropy 0.01, value 0.5, GAE tau 1, max grad norm 50).
env:
  reward: concentration        # eq. (11)
  observation: egocentric_model # 15 x 15 window on the agent: inside, O, visited, f_hat, u_hat, h
algorithm: ppo                 # clip 0.2
ppo_epochs: 2                  # 2 x 8: as many gradient steps per update as 4 x 4 (Table 1's runs), half the
ppo_minibatches: 8             # gradient flops; seed 0 0.854 vs 0.856 x Greedy, seed 1 0.878 vs 0.843 (2026-12-19)
lr: 3.0e-4
normalize_advantages: true
num_envs: 256
num_steps: 20                  # the paper's forward steps
total_env_steps: 5120000       # ~7 min of training here (~12 000-15 000 env-steps/s, one CPU device per core), then ~2 min of scoring
updates_per_chunk: 20
