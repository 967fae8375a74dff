# @package _global_
# baseline: the ADP whose basis ignores the delay: Gamma = psi(t) only (z and x_d), the
# controller keeps no delayed buffer; everything else is the finite-time ADP
defaults:
  - ftadp@controller
  - _self_
controller:
  delay_estimate: 0.0
critic_basis:
  inputs: [z]
