# @package _global_
# Off-policy policy iteration with one policy for a batch of robots (trainer.improve_shared,
# beyond the paper): the setting of policy_iteration_off_policy, but each evaluation is one
# episode of 20 robots at once, from x0 + U(-0.2, 0.2) per state, each with its own probing
# phases; all their windows in one least-squares solve, the one solution given to every
# robot. Five improvements, then the critic solved for the last policy.
# metrics policy_cost: each policy's cost from x0 (trainer.x0), run alone (probing off).
defaults:
  - policy_iteration_off_policy
logger:
  robots_logged: 20
trainer:
  batch_size: 20
  x0_spread: 0.2
  episodes: 6
  episode_spread: 0.0
  improve_every: 1
  improve_shared: true
