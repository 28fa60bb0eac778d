# Real sensors in training (issue 40, docs/reproduction.md "The default estimate under real sensors"): the main
# job (configs/default.yaml, the default estimate: q and σr learnt from the innovations, docs/model.md §5k)
# trained with the sensor drawn per episode, each error uniformly up to the strength below
# (gsljax.truth.TruthConfig, docs/model.md §10): additive noise, a log-normal gain error, a first-order lag not
# told. The wind, the diffusivity and the walls are the model's (the real-worlds issue's), and the filament plume
# is left out of training for its cost (3.9x the step's); the robustness study tests it unseen.
#   python -m gsljax.train --config configs/robust/sensors.yaml --out runs/sensors
env:
  reward: concentration
  observation: egocentric_model
  truth:
    randomize: true
    noise: 0.05            # additive sensor noise std up to 0.05 x conc_scale x max_strength (the study's strongest)
    gain_noise: 0.2        # log-normal gain sigma up to 0.2
    lag: 1.0               # sensor time constant up to 1 time unit (a move), not told
