# An agent for a noisy sensor (issue 40, docs/training.md "Reading again"): the sensors config
# (configs/robust/sensors.yaml: noise, gain error and an untold lag drawn per episode) learning on the tempered
# estimate it is scored on, paid the decrease of |f - f_hat|_1 on every step (a second reading of a cell as a
# first: the paper's eq. 11 pays a revisit 0, and its agents learnt never to read again), on the window lookahead
# H = 2 as a prior (gsljax.rl.prior). Against Greedy (300 held-out episodes, benchmarks/RESULTS.md): 24.8 +- 3.0
# ahead under additive noise of std 0.03, 3.2 behind in the matched world and 10.6 behind under an untold lag.
#   python -m gsljax.train --config configs/robust/noisy.yaml --out runs/noisy      # ~18 min on 2 CPU cores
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
