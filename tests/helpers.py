"""Builders shared by the tests."""

from __future__ import annotations

import math

import torch

from ftadp_torch.bases import PolynomialBasis
from ftadp_torch.bench import CFG
from ftadp_torch.controller import FTADPController, ProbingNoise
from ftadp_torch.networks import Actor, Critic
from ftadp_torch.systems import SinusoidReference, WheeledMobileRobot


def wmr_controller(batch=1, seed=0, delay=0.5, **kw):
    plant = WheeledMobileRobot(delay=delay)
    basis = PolynomialBasis(4, 2)
    inputs = ("z", "z_delayed")
    critic = Critic(basis, 2, inputs=inputs, batch_size=batch, seed=seed)
    actor = Actor(basis, 2, inputs=inputs, batch_size=batch, seed=seed + 10_000)
    args = dict(CFG)  # the benchmark's default controller settings
    args.update(kw)
    ctrl = FTADPController(
        WheeledMobileRobot(delay=delay), SinusoidReference(), critic, actor, **args
    )
    return plant, ctrl


def noise(amplitude=1.0, decay=None, seed=0):
    return ProbingNoise(amplitude=amplitude, decay=decay, t_off=math.inf, seed=seed)


def zeros(n):
    return torch.zeros(1, n)
