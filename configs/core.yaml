# Core numerics: the scenario distribution (paper Sec. V-A) and the SBL inverse model (docs/model.md §5).
# Loaded by `python -m gsljax --config configs/core.yaml`; these values equal the library defaults
# (tests/test_configs.py keeps them in sync). Unknown keys are rejected.
scenario:
  shape: [14, 14]
  min_sources: 1
  max_sources: 5
  border: 2          # sources avoid a 2-cell border
  min_strength: 0.1
  max_strength: 1.0
  max_wind: 1.0      # each wind component ~ U[-1, 1]
  boundary: dirichlet
inverse:
  # Chosen by benchmarks/sbl_defaults.py (256 held-out scenarios, random walks of 30 and 100 steps):
  # tau_s 1000 / tau_m 1e4 / gamma0 0.1 gave the lowest EMD(u_hat, u) at both lengths
  # (1.84 ± 0.08 at T=100, vs 2.12 for tau_s 100, 2.54 for tau_s 10); float32 stays within 6e-4 of float64.
  tau_s: 1000.0
  tau_m: 10000.0
  gamma0: 0.1
  iterations: 30     # 30 beat 10 (2.01) and 3 (2.23) at T=100; one-shot cost is linear in it
  prior_every: 3     # gamma refreshed every 3 measurements (the paper: 5; docs/model.md §5d, §10)
  learn_tau_m: false # true: tau_m learnt from the residuals by EM with gamma, at most tau_m (docs/model.md §5h)
  refresh_iterations: 1  # SBL iterations per gamma refresh (§5d; the paper: 1)
  overrelax: 2.0    # gamma <- gamma (E[u^2]/gamma)^omega, omega in [1, 2] (§5d; the paper: 1, EM)
  significance: 0.15 # source map: rates kept where > 0.15 posterior sds (§5j; the paper: 0)
  relative_noise: 0.0  # a reading's noise std as a share of its concentration (§5k): the prior when learnt
  learn_relative_noise: true  # learnt from the readings' innovations (§5k; the paper: a constant noise)
  shot_noise: 0.0  # a reading's noise variance per unit of its concentration (§5k): the prior when learnt
  learn_shot_noise: true  # learnt with relative_noise from the innovations (§5k; the paper: none)
  learn_additive_noise: true  # a constant noise beyond 1/tau_m learnt with them (§5k; the paper: none)
  noise_temper: 4.0  # the learnt terms weigh the readings times this, >= 1 (a tempered likelihood, §5k)
