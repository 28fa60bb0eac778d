# The main job: `python -m gsljax.train` with no --config runs exactly this: TrainConfig()
# (gsljax.rl.actor_critic; tests/test_configs.py keeps them equal). The best agent we have trained in about 11 minutes on
# the 2-core CPU: PPO on the egocentric observation (the inverse model's f_hat, u_hat and h with the measurements, in a
# window centred on the agent). Fields not given here keep the TrainConfig defaults (the paper's A3C
# hyperparameters: discount 0.95, entropy 0.01, value 0.5, GAE tau 1, max grad norm 50).
env:
  reward: concentration        # eq. (11)
  observation: egocentric_model # 15 x 15 window on the agent: inside, O, visited, f_hat, u_hat, h
algorithm: ppo                 # clip 0.2
ppo_epochs: 4                  # 4 x 4 (Table 1's runs): over seeds 0-2 (2026-12-19) 0.836 +- 0.009 x Greedy, where
ppo_minibatches: 4             # 2 x 8 (half the gradient flops, 10-40 % less training) gave 0.864 +- 0.007
lr: 3.0e-4
lr_anneal: true                # falling linearly to 0: seeds 0-5 0.818 ± 0.004 x Greedy, constant 0.833 ± 0.012
normalize_advantages: true
num_envs: 256
num_steps: 20                  # the paper's forward steps
total_env_steps: 5120000       # 7-11 min of training here (one CPU device per core), then 1.5-2.5 min of scoring
updates_per_chunk: 20
train_noise_temper: 1.0        # learns on the untempered estimate; scored and deployed on env.inverse's (tempered 4,
                               # docs/model.md §5k): trained tempered, seed 1 scored +0.58 +- 0.21 worse
