# baseline: the same ADP with b = 1, asymptotic (infinite-time) feedback
defaults:
  - ftadp
  - _self_
b: 1.0
