# @package _global_
# SPEC section 9: undelayed linear plant, regulation, l1 = 0, large eps (U -> u'Ru):
# the critic must learn kappa * x'Px with P from the Riccati equation.
defaults:
  - override /system: linear
  - override /reference: constant
check:
  optimum: riccati
critic_basis:
  inputs: [z]
controller:
  b: 1.0
  l1: 0.0
  eps: 100.0
  chi: 0.0
  kappa: 1.0
  window: 0.5
  delay_estimate: 0.0
  alpha_c: 500.0
  alpha_a: 2.0
  eta: 1.0
  actor_leak_target: critic
  probing: {amplitude: 2.0, decay: 30.0}
  # off-policy experience replay, solved by least squares; the actor improves only once
  # the stack spans the features (policy evaluation before improvement)
  replay: {size: 50, keep: largest, solver: least_squares, gain: 10.0, actor_waits: true,
           rcond: 1.0e-10}
  # a stabilising initial policy that is not the optimum: the LQR of 10 Q1
  critic_init: {init: lqr, q_scale: 10.0}
  actor_init: {init: lqr, q_scale: 10.0}
trainer:
  t_final: 100.0
  dt: 0.01
  x0: [1.0, -1.0]
  log_every: 100
