# @package _global_
# SPEC section 9: the Vamvoudakis-Lewis (2010) plant; optimum [0.5, 0, 1].
# u = 0 is unstable for this plant: the initial weights U(0.5, 1.5) give a stabilising
# initial policy.
defaults:
  - override /system: vamvoudakis2010
  - override /reference: constant
check:
  optimum: [0.5, 0.0, 1.0]
critic_basis:
  inputs: [z]
controller:
  b: 1.0
  l1: 0.0
  eps: 100.0
  chi: 0.0
  kappa: 1.0
  window: 0.25
  delay_estimate: 0.0
  alpha_c: 500.0
  alpha_a: 2.0
  eta: 1.0
  actor_leak_target: critic
  probing: {amplitude: 1.5, frequencies: [0.5, 1.3, 2.9, 5.1], decay: 60.0}
  # off-policy experience replay by least squares, the actor waiting for a spanning stack
  replay: {size: 50, keep: largest, solver: least_squares, gain: 10.0, actor_waits: true,
           rcond: 1.0e-10}
  critic_init: {init: uniform, low: 0.5, high: 1.5}
  actor_init: {init: uniform, low: 0.5, high: 1.5}
trainer:
  t_final: 150.0
  dt: 0.01
  x0: [1.0, -1.0]
