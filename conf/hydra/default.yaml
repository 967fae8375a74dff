run:
  dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S}
sweep:
  dir: runs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
  name: train        # the job's log: train.log in the run directory
