# @package _global_
# The shared off-policy policy iteration on the cubic z-factor monomials
# (policy_iteration_shared_cubic), its 20 robots spread over a fifth of the reference's
# period (trainer.reference_spread: robot b tracks x_d(t + b/20 * 25.13 s)), so that the
# solves see the policy's dependence on x_d over more than one 15 s stretch. docs/learning.md (Policy iteration)
# has its figures over three probing draws, beside the unspread experiment's.
defaults:
  - policy_iteration_shared_cubic
trainer:
  reference_spread: 25.132741228718345  # s: 8 pi, a fifth of the period 2 pi / 0.05
