# Tune the finite-time ADP with Optuna (pip install 'ftadp_torch[sweeps]'):
#   ftadp-train -m hydra/sweeper=tune
#   ftadp-train -m hydra/sweeper=tune hydra.sweeper.n_trials=50 trainer.objective=rms_error_tail
# Each trial is one ftadp-train job; it returns trainer.objective (default the realised
# cost of (8), inf for a diverged or refused trial), which the study minimises.  A scalar
# l1 is one gain for both states.  Trials and their values: optimization_results.yaml in
# the sweep directory, and each job's metrics.json (ftadp-table reads them).
defaults:
  - optuna

direction: minimize
study_name: ftadp_tune
storage: null
n_trials: 20
n_jobs: 1
sampler:
  seed: 0
params:
  controller.b: interval(0.55, 1.0)
  controller.l1: tag(log, interval(1.0, 300.0))
  controller.alpha_c: tag(log, interval(0.01, 10.0))
  controller.alpha_a: tag(log, interval(0.01, 10.0))
