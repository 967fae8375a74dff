tensorboard: false
histograms_every: 0
robots_logged: 4
