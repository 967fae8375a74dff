# @package _global_
# policy_iteration_shared_cubic_nuisance on the whole quartic Gamma (the monomials of
# degrees 2 to 4 of the paper's Gamma, 486), those without a factor of z as nuisance
# regressors (critic_basis.nuisance): the whole quartic Gamma's solve and policies, the
# value on its part with a factor of z. Five improvements; about 10 min on two CPU
# cores. docs/learning.md (Policy iteration) has its figures (policy_cost, policy_cost_x0, value_error,
# greedy_gap).
defaults:
  - policy_iteration_shared_cubic_nuisance
critic_basis:
  degree: 4
