# @package _global_
# Off-policy policy iteration on the default run (trainer.improve_by=off_policy, beyond the
# paper; ftadp_torch/off_policy.py): the paper's Gamma, from the LQR policy. Each policy
# runs 20 episodes with probing noise in the inputs' directions (new phases each) and
# exploring starts,
# both laws off; the windows of those episodes are solved in least squares for its value
# (w_c) and for the weights of its greedy policy (w_a'), identified from how the probing
# changed the value (Jiang & Jiang 2012); the actor takes w_a'. Twice; at the end the
# critic is solved for the last policy alone (value_error, actor_critic_gap of that policy).
# metrics policy_cost: each policy's cost from x0, run alone (probing off).
defaults:
  - tracking
learning: false
controller:
  probing: {amplitude: 5.0, frequencies: [20.0, 47.0, 93.0, 151.0]}  # N m, rad/s
  replay: {every: 5, rcond: 1.0e-4}  # windows every 5 steps; Tikhonov towards the policy
trainer:
  episodes: 41
  episode_spread: 0.2
  improve_every: 20
  improve_by: off_policy
  episode_probing: redraw  # each exploring episode its own probing noise
  record_every: 1
