# Domain randomisation (issue 18, docs/reproduction.md "When the world is not the model"): the main job's agent
# (TrainConfig(), configs/default.yaml: PPO 4 epochs x 4 minibatches) trained in
# worlds drawn per episode, each mismatch uniformly up to the strength below (gsljax.truth.TruthConfig,
# docs/model.md §10). The filament plume and a finer truth grid are left out of training (3.9x and 1.5x
# the step's cost); the robustness study tests them unseen.
#   python -m gsljax.train --config configs/robust/randomised.yaml --out runs/randomised
env:
  inverse: {prior_every: 5, overrelax: 1.0, significance: 0.0, learn_relative_noise: false, learn_shot_noise: false, learn_additive_noise: false}  # the paper's estimate, as recorded (configs/paper.yaml)
  reward: concentration
  observation: egocentric_model
  truth:
    randomize: true
    wind_direction: 30.0   # degrees, either way
    wind_speed: 0.2        # told speed x (1 +- up to 0.2)
    diffusivity: 0.6       # true / assumed = 2^(+- up to 0.6): up to x/÷ 1.52
    walls: 1               # 0 or 1 unknown zero-flux wall
    noise: 0.02            # additive sensor noise std up to 0.02 x conc_scale x max_strength
    gain_noise: 0.2        # log-normal gain sigma up to 0.2
    lag: 1.0               # sensor time constant up to 1 time unit (a move)
ppo_epochs: 4        # the main job's PPO (2 x 8 for a day, 2026-12-19): pinned so the recorded run
ppo_minibatches: 4   # reproduces
lr_anneal: false               # a constant learning rate, as these runs were recorded (the default until 2026-12-21)
