run:
  dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S}
sweep:
  dir: runs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
