# @package _global_
# The shared off-policy policy iteration (policy_iteration_shared) on the whole cubic
# Gamma (the monomials of degrees 2 and 3 of the paper's Gamma, 156), with the 77 that
# have no factor of z as nuisance regressors (critic_basis.nuisance): in the least
# squares, as on the whole cubic Gamma (the same solve, so the same policies), and not
# in the value that the critic reports (those monomials move no input, and the solve
# gives them what the transient's fit leaves over). Five improvements. docs/learning.md (Policy iteration) has
# its figures (policy_cost, the last policy from x0, value_error, greedy_gap).
defaults:
  - policy_iteration_shared
critic_basis:
  degree: 3
  nuisance: true
trainer:
  backend: fused  # the compiled rows form takes quadratic monomials only
