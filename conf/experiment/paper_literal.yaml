# @package _global_
# The paper's printed values exactly (section 4): Q = I, R = 1, alpha_c = 0.13,
# alpha_a = 0.12, lambda = 0.05 (read as the IRL window T), gamma = 0.10 (read as chi),
# initial weights rand (U(0, 1)), the paper's Gamma, and l1 = R^-1 / (2 eps) as (14)
# defines it (0.05 with eps = 10). The paper's "rand(1, 4)" (four neurons) does not fit a
# quadratic basis of the eight entries of Gamma (36 features); the draw is U(0, 1) on all.
critic_basis:
  inputs: [z, xd, z_delayed, xd_delayed]
controller:
  Q: 1.0
  R: 1.0
  l1: 0.05
  alpha_c: 0.13
  alpha_a: 0.12
  window: 0.05
  chi: 0.1
  critic_init: {init: uniform, low: 0.0, high: 1.0}
  actor_init: {init: uniform, low: 0.0, high: 1.0}
trainer:
  optimum: {enabled: true}
