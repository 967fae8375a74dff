# @package _global_
# Policy iteration on the default run (trainer.improve_every, beyond the paper): the actor
# frozen, the critic law (65) evaluates its policy over 20 episodes (exploring starts, and
# probing noise in the inputs' directions with the residual's correction, so the critic
# learns its gradient across the trajectories, which the greedy input reads), then the
# actor takes the critic's weights, the greedy policy (62) of the value learned: twice.
# metrics policy_cost: each policy's cost from x0, run alone (learning and probing off).
# The critic on quartic monomials of z, from the LQR policy (zeros on the other monomials);
# on the paper's Gamma the same steps raise the cost:
#   ftadp-train experiment=policy_iteration critic_basis.inputs=[z,xd,z_delayed,xd_delayed] critic_basis.degree=2
defaults:
  - tracking
critic_basis:
  inputs: [z]
  degree: 4
controller:
  learn_actor: false
  alpha_c: 1000.0
  probing: {amplitude: 5.0, frequencies: [20.0, 47.0, 93.0, 151.0]}  # N m, rad/s
trainer:
  episodes: 41
  episode_spread: 0.2
  improve_every: 20
