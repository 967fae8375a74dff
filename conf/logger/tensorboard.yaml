tensorboard: true
histograms_every: 1000   # steps, 0 = none
robots_logged: 4         # robots with per-robot curves and full trajectories
