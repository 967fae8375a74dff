# the same controller with b = 1: asymptotic (infinite-time) feedback
defaults:
  - ftadp
  - _self_
b: 1.0
