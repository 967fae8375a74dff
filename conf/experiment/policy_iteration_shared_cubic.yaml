# @package _global_
# The shared off-policy policy iteration (policy_iteration_shared) on the monomials of
# degrees 2 and 3 of the paper's Gamma that have a factor of z (critic_basis.z_factor:
# 79 of 156; the others move no input, and in a critic they let the least squares trade
# the value's level for the transient's fit), eight improvements. docs/learning.md (Policy iteration) has its
# figures (policy_cost, the last policy from x0, value_error, greedy_gap).
defaults:
  - policy_iteration_shared
critic_basis:
  degree: 3
  z_factor: true
trainer:
  episodes: 9
  backend: fused  # the compiled rows form takes quadratic monomials only; its batch form is slower here
