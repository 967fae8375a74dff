# @package _global_
# experiment=compare on the default run's weights (experiment=tracking: Q1 = 1e4, the
# paper's Gamma, the LQR initial weights): every controller designed with and measured by
# the learning controller's own cost, against J* of each seed's initial state.
#   ftadp-compare --experiment compare_tracking --jobs 2
defaults:
  - compare
  - tracking
trainer:
  optimum: {starts: [0.0, 5.0, 50.0]}  # the default run's guesses
