# The environment of the paper's task (Sec. IV-V), as used by `python -m gsljax.evaluate --config configs/env.yaml`.
# These values equal the library defaults (tests/test_configs.py keeps them in sync). Unknown keys are rejected.
env:
  scenario:            # paper Sec. V-A (see configs/core.yaml for the reasons)
    shape: [14, 14]
    min_sources: 1
    max_sources: 5
    border: 2
    min_strength: 0.1
    max_strength: 1.0
    max_wind: 1.0
    boundary: dirichlet
  inverse:             # chosen by benchmarks/sbl_defaults.py (configs/core.yaml)
    tau_s: 1000.0
    tau_m: 10000.0
    gamma0: 0.1
    iterations: 30     # only used by one-shot estimate(); the env runs one posterior per step
    prior_every: 5     # paper: gamma refreshed once every 5 steps
  # T_max: moves per episode. 200 (the paper's magnitudes suggest it): Greedy's mean normalised source error
  # is down to 1.1 % by t = 200, so longer episodes add almost nothing to E_source; Greedy/Random then comes out
  # at the paper's ratios (README "Model choices").
  t_max: 200
  reward: concentration      # one of model_free, concentration, sources, uncertainty, ground_truth
  observation: egocentric_model  # the main job's; or measurements, image, image_sources, image_concentration,
                             # image_ground_truth, compact, compact_model, compact_ground_truth, egocentric,
                             # egocentric_sources, egocentric_concentration, egocentric_ground_truth
  pixels_per_cell: 4         # a 58 x 58 image on 14 x 14: room for the agent line and the zero frame
  conc_scale: 0.6            # in units of max_strength: ~99.9th percentile of cell concentrations (0.57, 4096 default scenarios)
  # EMD of the sources reward (eq. 12): the exact dual (6 rungs of 2 Newton steps, p99 error 2 % vs POT on episode
  # estimates, ~30 us) rather than OTT Sinkhorn (~170 us, +0.1 cell entropic blur); benchmarks/emd.py.
  emd:
    solver: dual             # dual or sinkhorn
    epsilon: null            # null: the solver's default (dual 1/32, sinkhorn 0.05 cells)
    iterations: null         # null: the solver's default (dual 6 rungs, sinkhorn 100)
