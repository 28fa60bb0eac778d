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
    layout: open       # the floor: open (the paper's) or rooms (configs/rooms.yaml; docs/model.md §2)
  inverse:             # chosen by benchmarks/sbl_defaults.py (configs/core.yaml)
    tau_s: 1000.0
    tau_m: 10000.0
    gamma0: 0.1
    iterations: 30     # only used by one-shot estimate(); the env runs one posterior per step
    prior_every: 3     # gamma refreshed every 3 measurements (the paper: 5; docs/model.md §5d, §10)
    learn_tau_m: false # true: tau_m learnt from the residuals (EM, at most tau_m; docs/model.md §5h)
    refresh_iterations: 1  # SBL iterations per gamma refresh (§5d; the paper: 1)
    overrelax: 2.0    # gamma <- gamma (E[u^2]/gamma)^omega, omega in [1, 2] (§5d; the paper: 1, EM)
    significance: 0.15 # source map: rates kept where > 0.15 posterior sds (§5j; the paper: 0)
    relative_noise: 0.0  # a reading's noise std as a share of its concentration (§5k): the prior when learnt
    learn_relative_noise: true  # learnt from the readings' innovations (§5k; the paper: a constant noise)
    shot_noise: 0.0  # a reading's noise variance per unit of its concentration (§5k): the prior when learnt
    learn_shot_noise: true  # learnt with relative_noise from the innovations (§5k; the paper: none)
    learn_additive_noise: true  # a constant noise beyond 1/tau_m learnt with them (§5k; the paper: none)
    noise_temper: 4.0  # the learnt terms weigh the readings times this, >= 1 (a tempered likelihood, §5k)
  # T_max: moves per episode. 200 (the paper's magnitudes suggest it): Greedy's mean normalised source error
  # is down to 1.1 % by t = 200, so longer episodes add almost nothing to E_source; Greedy/Random then comes out
  # at the paper's ratios (docs/inverse.md "Model choices").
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
  # The world the robot measures in (docs/model.md §10; `python -m gsljax.robustness`). These defaults are the
  # matched world: the truth is the model's own steady field. Strengths of each mismatch, drawn per episode at
  # the strength with a random sign (randomize: false) or uniformly up to it (randomize: true, domain
  # randomisation for training).
  truth:
    wind_direction: 0.0      # degrees between the true wind and the wind the robot is told
    wind_speed: 0.0          # relative error of the told speed (< 0.4)
    diffusivity: 0.0         # log2 of true / assumed diffusivity (<= 0.9)
    walls: 0                 # zero-flux walls on random sides that the model does not know (0-2)
    refine: 1                # the truth solved on a grid this many times finer (1-4)
    plume: steady            # or filaments: a time-varying plume of filaments hopping with the wind
    meander: 0.0             # filaments: std of the wind direction's meander, degrees
    meander_time: 4.0        # its correlation time (time unit: a cell's diffusion time h^2/K)
    dwell: 0.0               # filaments: time the robot averages a reading over (0: instantaneous)
    move_time: 1.0           # time a move takes
    filament_dt: 0.25        # the filaments' step on the truth grid (<= 1/4)
    filament_age: 64.0       # filaments older than this are dropped
    release_every: 2         # a source releases a filament every this many steps
    noise: 0.0               # additive sensor noise, std in units of conc_scale * max_strength
    gain_noise: 0.0          # log-normal gain error sigma (mean 1)
    lag: 0.0                 # sensor time constant (first-order response; 0: none)
    saturation: .inf         # readings clipped at this, in units of conc_scale * max_strength
    randomize: false
  map_known: true           # with a floor of walls (scenario.layout rooms): the model is told them (false: map-blind)
