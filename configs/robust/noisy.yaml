# An agent for a real sensor (issue 40, docs/training.md "Reading again"): the sensors config
# (configs/robust/sensors.yaml: noise, gain error and an untold lag drawn per episode) learning on the tempered
# estimate it is scored on, paid the decrease of |f - f_hat|_1 on every step plus 0.02 for a fresh cell
# (EnvParams.fresh_bonus: a second reading pays where the sensor makes it worth more; the paper's eq. 11 pays a
# revisit 0, and its agents learnt never to read again), on the window lookahead H = 2 as a prior
# (gsljax.rl.prior). Against Greedy (three seeds, 300 held-out episodes each, benchmarks/RESULTS.md): ahead by
# more than two standard errors in the matched world, under noise 0.01 and 0.05, the gain error, the plume and a
# told lag; level to 2 SE ahead under an untold lag.
#   python -m gsljax.train --config configs/robust/noisy.yaml --out runs/noisy      # 24 min on 2 CPU cores beside another run
env:
  reward: concentration_decrease
  observation: egocentric_model
  truth:
    randomize: true
    noise: 0.05
    gain_noise: 0.2
    lag: 1.0
train_noise_temper: 4.0
prior: lookahead
prior_horizon: 2
prior_criterion: window
