"""The schemas of the configs (dataclasses merged onto the composed YAML by
:func:`ftadp_torch.config.validate`): every key a config group takes, its type and its
default, the same as the YAML's and the constructor's (``tests/test_defaults.py``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch

#: trainer.episode_guard's default: the error's factor of the large_transient status
EPISODE_GUARD = 10.0

#: The trainer's episode and policy-iteration keys at their "off" values: a frozen run
#: (the value check's rollouts, the class search's population, ``policy_cost``) is one
#: episode of one fixed policy, whatever the run it is made from.
ONE_POLICY = {
    "episodes": 1,
    "episode_spread": 0.0,
    "improve_every": 0,
    "improve_by": "critic",
    "improve_shared": False,
    "improve_step": 1.0,
    "episode_guard": EPISODE_GUARD,
    "improve_search": None,
    "episode_memory": 0,
    "improve_iterations": 1,
    "improve_tol": 0.0,
    "improve_shrink": False,
    "reference_spread": 0.0,
}


def one_policy(c) -> None:
    """Set a copied run config ``c`` (a ``DictConfig``) to run one policy, in place:
    :data:`ONE_POLICY` on the trainer's keys it has, and no nuisance regressors in the
    critic (``critic_basis.nuisance``, the off-policy solve's; the policy's value is the
    critic's weights)."""
    for key, off in ONE_POLICY.items():
        if key in c.trainer:
            c.trainer[key] = off
    if c.get("critic_basis") is not None and "nuisance" in c.critic_basis:
        c.critic_basis.nuisance = False


@dataclass
class ProbingConfig:
    amplitude: float = 0.0  # input units (N m for the robot)
    frequencies: list = field(default_factory=lambda: [1.0, 3.7, 7.3, 11.1])  # rad/s
    t_off: float = math.inf  # s
    decay: float | None = None  # s
    seed: int = 0


@dataclass
class ReplayConfig:
    size: int = 0  # slots of the critic's replay stack, 0 = off
    every: int = 10  # critic steps between recordings
    keep: str = "recent"  # recent (a ring) | largest (the windows of largest |Delta_phi|)
    solver: str = "gradient"  # gradient (the law (65) on the stack) | least_squares
    gain: float = 10.0  # 1/s, the least-squares form's rate (gain * dt < 2)
    actor_waits: bool = False  # the actor learns only once the stack spans the features
    rcond: float = 1e-6  # excited directions: Gram eigenvalues above rcond * the largest


@dataclass
class ExtrapolationConfig:
    points: int = 0  # points of the model-based Bellman error about the state, 0 = off
    spread: Any = 0.1  # the points' offsets' scale per state (units of the states)
    gain: float = 100.0  # 1/s, the critic's rate to the points' least squares (gain * dt < 2)
    rcond: float = 1e-6  # excited directions: Gram eigenvalues above rcond * the largest
    seed: int = 0  # the offsets' draw
    times: int = 1  # the points' times ahead of t, evenly over [0, horizon]
    horizon: float = 0.0  # s, at most t1hat - dt (the delayed block is known that far ahead)
    follow: bool = False  # the offsets scaled by max(|z|, floor), spread per unit of |z|
    floor: float = 1.0e-3  # with follow: the smallest scale, units of the states


@dataclass
class InitConfig:
    init: Any = "uniform"  # "uniform" | "zeros" | "lqr" | list of l values
    low: float = 0.0
    high: float = 1.0
    q_scale: float = 1.0  # init lqr: the LQR of Q1 * q_scale (1: of the ADP's own cost)


@dataclass
class ControllerConfig:
    _target_: str = "ftadp_torch.controller.FTADPController"
    b: float = 0.75
    l1: Any = 1.0
    eps: float = 10.0
    Q: Any = 1.0
    Q_delay: Any = 0.0
    R: Any = 1.0
    chi: float = 0.1
    t0: float = 10.0
    kappa: float | None = None
    window: float = 0.05
    delay_estimate: float | None = None
    alpha_c: float = 0.13
    alpha_a: float = 0.12
    eta: float = 0.0
    mode: str = "sliding"
    actor_leak_target: str = "zero"
    probing_correction: bool = True
    ft_value: bool = False
    n_lkf: int = 10
    Q3: float = 1.0
    learn_critic: bool = True
    learn_actor: bool = True
    probing: ProbingConfig = field(default_factory=ProbingConfig)
    replay: ReplayConfig = field(default_factory=lambda: ReplayConfig())
    extrapolation: ExtrapolationConfig = field(default_factory=ExtrapolationConfig)
    critic_init: InitConfig = field(default_factory=InitConfig)
    actor_init: InitConfig = field(default_factory=InitConfig)
    nominal: dict = field(default_factory=dict)
    basis_lr: float = 1e-3


@dataclass
class PIControllerConfig:
    _target_: str = "ftadp_torch.baselines.PIController"
    eps: float = 10.0  # input bound, input units
    kp: Any = 20.0  # 1/s, scalar or per state
    ki: Any = 100.0  # 1/s^2, scalar or per state
    Q: Any = 1.0  # weights of the logged utility
    R: Any = 1.0
    nominal: dict = field(default_factory=dict)


@dataclass
class LQRControllerConfig:
    _target_: str = "ftadp_torch.baselines.LQRController"
    eps: float = 10.0
    Q: Any = 100.0
    R: Any = 1.0
    operating_point: list | None = None  # units of the controlled states; None = x_d(0)
    feedforward: bool = True
    nominal: dict = field(default_factory=dict)


@dataclass
class NMPCControllerConfig:
    _target_: str = "ftadp_torch.nmpc.NMPCController"
    eps: float = 10.0  # input bound, input units
    Q: Any = 1.0  # the cost (8): state weight
    R: Any = 1.0  # input weight of U(u) (9), diagonal
    horizon: float = 1.0  # s, the prediction horizon
    interval: float = 0.05  # s, the input's interval and the solve period
    delay_estimate: float | None = None  # s; None = the nominal model's delay
    max_iter: int = 100  # IPOPT iterations per solve
    nominal: dict = field(default_factory=dict)


#: the schema of each controller ``_target_`` (the FTADP one is the default)
CONTROLLER_SCHEMAS = {
    "ftadp_torch.controller.FTADPController": ControllerConfig,
    "ftadp_torch.baselines.PIController": PIControllerConfig,
    "ftadp_torch.baselines.LQRController": LQRControllerConfig,
    "ftadp_torch.nmpc.NMPCController": NMPCControllerConfig,
}


@dataclass
class CostConfig:
    Q: Any = 1.0  # Q1 on z
    R: Any = 1.0  # diagonal input weight of U(u) (9)
    chi: float = 0.1  # discount, 1/s
    Q_delay: Any = 0.0  # Q2 on z(t - t1): the learning controller's; a baseline's is 0


@dataclass
class ValueCheckConfig:
    samples: int = 8  # initial states of the Monte Carlo check of the critic, 0 = off
    horizon: float = 30.0  # s, the rollouts' length (e^{-chi H} the tail left to the critic)
    spread: float = 0.2  # half-width of U(-s, s) about the run's x0 (units of the states)


@dataclass
class OptimumConfig:
    enabled: bool = False  # compute J* (CasADi, extra [opt]) for the run's x0 and horizon
    h: float = 0.01  # s, the optimum's interval
    starts: list = field(default_factory=lambda: [0.0, 5.0, 50.0])  # initial-guess gains
    hold: float = 0.0  # s, ftadp-optimum only: the run's own input up to it, then the optimum


@dataclass
class ClassOptimumConfig:  # ftadp-class-optimum: the cross-entropy search of the actor's weights
    enabled: bool = False  # also after each run: metrics class_optimum, class_gap
    population: int = 128  # weight vectors per generation (the robots of one batch)
    generations: int = 15
    elite: int = 16  # the cheapest, whose mean and spread the next generation is drawn from
    scale: float = 0.3  # first spread, relative to max(|w|, 1) of each initial weight
    seed: int = 0


@dataclass
class TrainerConfig:
    t_final: float = 15.0  # s
    dt: float = 1e-3  # s
    method: str = "rk4"
    batch_size: int = 1
    seed: int = 0
    device: str = "cpu"
    dtype: str = "float64"
    log_every: int = 100  # steps
    record_every: int = 10  # steps
    checkpoint_every: int = 0  # steps, 0 = only at the end
    resume: str | None = None
    x0: list | None = None  # initial controlled state, None = zeros
    x0_spread: float = 0.0  # half-width of U(-s, s) added per robot
    episodes: int = 1  # runs of t_final from x0 in one, the weights carried (learning curve)
    episode_spread: float = 0.0  # the episodes between the first and last from x0 + U(-s, s)
    improve_every: int = 0  # policy iteration: the actor takes the critic's weights every N
    episode_probing: str = "same"  # same | redraw: the probing's phases of each exploring one
    improve_by: str = "critic"  # critic (its weights) | off_policy (ftadp_torch.off_policy)
    improve_shared: bool = False  # off_policy: one policy for the batch (equations summed)
    improve_step: float = 1.0  # (0, 1]: the fraction of the step to the greedy policy taken
    improve_search: list | None = None  # fractions of the step, the cheapest-first taken
    episode_guard: float | None = EPISODE_GUARD  # off_policy: |z| <= max(g |z(0)|, 1) kept
    episode_memory: int = 0  # off_policy: earlier policies' episodes kept for the next solves
    improve_iterations: int = 1  # off_policy: policy-iteration steps per improvement, one data set
    improve_tol: float = 0.0  # those steps stop after the first whose move is below this; 0 = all
    improve_shrink: bool = False  # off_policy, shared: each step shrunk by its standard error
    reference_spread: float = 0.0  # s: robot b tracks x_d(t + b/B * spread); 0 = one reference
    num_threads: int | None = None  # torch intra-op threads; None = 1 below 256 robots
    backend: str = "auto"  # auto | eager | fused | compiled (see ftadp_torch.fused)
    compile_min_steps: int = 30000  # auto compiles from this many steps (run + value check)
    compile_chunk: int = 5  # steps per compiled graph (backend=compiled)
    compile_fixes: bool = True  # the compiler workarounds of compile_fixes.py (verified torch)
    shards: int | None = None  # blocks of robots on the torch threads (compiled, CPU)
    progress: bool = True
    figures: bool = True
    divergence_threshold: float = 1e6
    tail_fraction: float = 0.5
    settle_deltas: list = field(default_factory=lambda: [0.1, 0.05, 0.02, 0.01])
    objective: str = "cost"  # the metric a sweep's task returns (OBJECTIVES)
    value_check: ValueCheckConfig = field(default_factory=ValueCheckConfig)
    optimum: OptimumConfig = field(default_factory=OptimumConfig)
    class_optimum: ClassOptimumConfig = field(default_factory=ClassOptimumConfig)


@dataclass
class LoggerConfig:
    tensorboard: bool = True
    histograms_every: int = 1000  # steps, 0 = none
    robots_logged: int = 4  # per-robot scalars for the first robots


DTYPES = {"float64": torch.float64, "float32": torch.float32}
BACKENDS = ("auto", "eager", "fused", "compiled")
# the metrics a tuning sweeper may minimise (trainer.objective)
OBJECTIVES = (
    "cost",
    "rms_error_tail",
    "max_error_tail",
    "control_energy",
    "optimality_gap",
    "value_error",
    "actor_critic_gap",
    "greedy_gap",
)
