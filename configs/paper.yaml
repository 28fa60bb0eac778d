# The paper's estimate (Sec. IV): gamma refreshed by one EM step every 5 measurements, the source map the
# posterior mean's non-negative part, a constant sensor noise. Table 1 and the figures of docs/reproduction.md were recorded with it
# (configs/agents, configs/egocentric and configs/robust pin it); the library's default estimate is
# configs/env.yaml's (docs/model.md §5d, §5j). The baselines of Table 1:
#   python -m gsljax.evaluate --config configs/paper.yaml --policy greedy random oracle
env:
  inverse:
    prior_every: 5
    refresh_iterations: 1
    overrelax: 1.0
    significance: 0.0
    learn_relative_noise: false
    learn_shot_noise: false
    learn_additive_noise: false
