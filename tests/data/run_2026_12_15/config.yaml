env:
  scenario:
    shape:
    - 5
    - 5
    min_sources: 1
    max_sources: 1
    border: 1
    min_strength: 0.1
    max_strength: 1.0
    max_wind: 1.0
    boundary: dirichlet
  inverse:
    tau_s: 1000.0
    tau_m: 10000.0
    gamma0: 0.1
    iterations: 30
    prior_every: 5
  t_max: 8
  reward: sources
  observation: compact
  pixels_per_cell: 4
  conc_scale: 0.6
  emd_solver: dual
  emd_epsilon: null
  emd_iterations: null
algorithm: ppo
num_envs: 4
num_steps: 4
total_env_steps: 32
updates_per_chunk: 2
lr: 0.0001
gamma: 0.95
gae_lambda: 1.0
ent_coef: 0.01
vf_coef: 0.5
max_grad_norm: 50.0
ppo_epochs: 4
ppo_minibatches: 2
ppo_clip: 0.2
normalize_advantages: false
network: auto
eval_episodes: 0
seed: 0
seeds: 1
