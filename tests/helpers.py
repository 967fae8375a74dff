"""Builders shared by the tests."""

from __future__ import annotations

import math

import torch

from ftadp_torch.bases import PolynomialBasis
from ftadp_torch.controller import FTADPController, ProbingNoise
from ftadp_torch.networks import Actor, Critic
from ftadp_torch.systems import SinusoidReference, WheeledMobileRobot


def wmr_controller(batch=1, seed=0, delay=0.5, **kw):
    plant = WheeledMobileRobot(delay=delay)
    basis = PolynomialBasis(4, 2)
    inputs = ("z", "z_delayed")
    critic = Critic(basis, 2, inputs=inputs, batch_size=batch, seed=seed)
    actor = Actor(basis, 2, inputs=inputs, batch_size=batch, seed=seed + 10_000)
    args = dict(
        dt=1e-3,
        eps=10.0,
        b=0.75,
        l1=[100.0, 5.0],
        chi=0.1,
        t0=10.0,
        window=0.05,
        alpha_c=0.13,
        alpha_a=0.12,
        eta=0.0,
    )
    args.update(kw)
    ctrl = FTADPController(
        WheeledMobileRobot(delay=delay), SinusoidReference(), critic, actor, **args
    )
    return plant, ctrl


def noise(amplitude=1.0, decay=None, seed=0):
    return ProbingNoise(amplitude=amplitude, decay=decay, t_off=math.inf, seed=seed)


def zeros(n):
    return torch.zeros(1, n)
