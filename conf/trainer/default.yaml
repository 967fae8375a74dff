t_final: 15.0        # s
dt: 0.001            # s
method: rk4          # rk4 | euler
batch_size: 1        # robots in one batch
seed: 0
device: cpu          # cpu | cuda[:k]
dtype: float64       # float64 | float32
log_every: 100       # steps between TensorBoard scalars (and the divergence check)
record_every: 10     # steps between trajectory samples
checkpoint_every: 0  # steps, 0 = only at the end
resume: null         # a run directory to continue
x0: null             # initial controlled state, null = zeros (units of the plant)
x0_spread: 0.0       # each robot adds U(-s, s) per state
episodes: 1          # runs of t_final from the same x0, the weights carried from one to the next (metrics episode_cost: the learning curve); the outputs are the last one's
episode_spread: 0.0  # exploring starts: the episodes between the first and the last start at x0 + U(-s, s) per state (a draw per episode, seeded); the first and last from x0
episode_probing: same  # same | redraw: each exploring episode's probing noise with new phases (seeded with the episode; the first and last keep the run's own)
improve_by: critic   # how the policy is improved: critic (the actor takes the critic's weights) | off_policy (the actor's weights identified from the recorded episodes with the probing, a least-squares solve, Jiang & Jiang 2012; needs record_every=1, every robot logged; ftadp_torch/off_policy.py)
improve_shared: false  # with improve_by=off_policy: one policy for the whole batch, every robot's windows in one least-squares solve (the batch as parallel data collection); false: each robot its own
improve_step: 1.0    # (0, 1]: each improvement moves the actor this fraction of the way to the greedy policy (damped policy iteration: the same fixed points, an oscillating iteration damped); 1 = the full step
episode_guard: 10.0  # with improve_by=off_policy: a robot's episode enters the solve only if its error |z| stays <= max(guard |z(0)|, 1) (the large_transient rule; an episode a probed policy drove far off would outweigh the rest); >= 1, null = every finite episode
episode_memory: 0    # with improve_by=off_policy: each improvement also solves with up to this many episodes of the earlier policies (the off-policy equations hold on any applied input; Jiang & Jiang 2012 reuse one data set for every step); 0 = the episodes since the last improvement only; each kept episode holds (4n + m)(T/dt + 1)B numbers
improve_iterations: 1  # with improve_by=off_policy: policy-iteration steps each improvement takes on the same episodes (each step's equations formed for the policy the last one gave, as Jiang & Jiang 2012 iterate on one data set); 1 = one step per collection of data
improve_tol: 0.0     # with improve_iterations > 1: the steps stop after the first whose move |w_a' - w_a| / |w_a| is below this (Jiang & Jiang iterate until the step settles); 0 = every step
improve_shrink: false  # with improve_by=off_policy, improve_shared and two robots or more: each improvement's step shrunk by its split-half standard error s (greedy_gap_noise's measure), to max(0, 1 - (s/m)^2) of the way for a move m (positive-part James-Stein towards the current policy): a step the data do not resolve is not taken; the fractions in metrics policy_step
reference_spread: 0.0  # s: robot b of the batch tracks the reference shifted in time, x_d(t + b/B * spread) (robot 0 unshifted), so the episodes sample the reference's course and not one stretch of it; the policy costs, the value check and the line search track x_d(t); needs reference=sinusoid
improve_search: null  # e.g. [1.0, 0.5, 0.25]: each improvement takes the largest fraction of its step whose policy costs less from x0 than the current one (else none): a line search on the measured cost, policy_cost never rises; needs one policy (batch_size 1 or improve_shared), not with improve_step
improve_every: 0     # policy iteration (IRL PI): every N episodes the actor takes the critic's weights, the greedy policy (62) of the value learned; with controller.learn_actor=false each N episodes evaluate one policy by (65). 0 = off
num_threads: null     # torch threads; null = 1 below 256 robots
backend: auto         # auto (compiled where it pays, else fused where supported, else eager) | eager | fused | compiled
compile_min_steps: 30000  # auto compiles (cpu, a C++ compiler) from this many steps of the run and its value check (~a cold compilation's time in eager steps)
compile_fixes: true   # the workarounds of ftadp_torch/compile_fixes.py (on a verified torch; also FTADP_COMPILE_FIXES=0)
compile_chunk: 5      # steps per torch.compile graph of the batch layout (backend=compiled on a GPU, under 16 robots; cached)
shards: null          # blocks of robots (compiled, cpu), run by the torch threads at a time; null = a worker per thread from 64 robots each, blocks of <= 256
progress: true
figures: true
divergence_threshold: 1.0e6
tail_fraction: 0.5   # the "tail" of the tail metrics
settle_deltas: [0.1, 0.05, 0.02, 0.01]
objective: cost      # what a sweep's task returns (a tuning sweeper minimises it): cost | rms_error_tail | max_error_tail | control_energy | optimality_gap | value_error | actor_critic_gap | greedy_gap
value_check:          # the critic against Monte Carlo rollouts of its frozen policy (metrics value_error)
  samples: 8          # initial states about the run's x0, 0 = off
  horizon: 30.0       # s; the tail beyond it, e^{-chi H} L_hat / kappa, from the critic
  spread: 0.2         # half-width of U(-s, s) per state (units of the states)
optimum:              # J*, the numerical optimum of the run (CasADi, pip install 'ftadp_torch[opt]')
  enabled: false
  h: 0.01             # s, the interval of the piecewise-constant input
  starts: [0.0, 5.0, 50.0]  # gains of the initial guesses (the best solution is kept)
  hold: 0.0           # s, ftadp-optimum only: the config's own run up to it, then the optimum from the state and past it reached (the least cost of any input that agrees with the run's until then); 0 = J* itself
class_optimum:        # ftadp-class-optimum: the lowest cost of the actor's policy class, by a cross-entropy search
  enabled: false      # also after each run of the ADP: metrics class_optimum, class_gap
  population: 128     # weight vectors per generation (the robots of one batch)
  generations: 15
  elite: 16           # the cheapest, whose mean and per-weight spread draw the next generation
  scale: 0.3          # first spread, relative to max(|w|, 1) of each initial weight
  seed: 0
