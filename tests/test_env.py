import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import ftadp_torch.envs  # noqa: F401  (registers the environment)
from ftadp_torch.envs import DelayedWMREnv


def test_check_env_passes():
    env = DelayedWMREnv(t_final=0.2)
    check_env(env, skip_render_check=True)


def test_registered_and_vectorised():
    env = gym.make("ftadp/DelayedWMR-v0", t_final=0.1)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (6,)
    # observation 2:4 is the paper's reference at t = 0
    np.testing.assert_allclose(obs[2:4], [1.2, 0.5], rtol=1e-6)
    venv = gym.make_vec("ftadp/DelayedWMR-v0", num_envs=3, vectorization_mode="sync", t_final=0.1)
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (3, 6)
    obs, rew, term, trunc, _ = venv.step(np.zeros((3, 2), dtype=np.float32))
    assert rew.shape == (3,) and (rew < 0).all()


def test_reward_is_minus_the_running_cost():
    env = DelayedWMREnv(t_final=0.05, x0_spread=0.0, delay=0.0)
    env.reset(seed=0)
    _, r, *_ = env.step(np.zeros(2, dtype=np.float32))
    # at rest against x_d = [1.2, 0.5] with u = 0 (so U = 0) the resistance decelerates
    # the robot by at most 1.1 m/s^2 and 0.5 rad/s^2 over the 0.01 s step, and x_d moves
    # by less than 3e-4: |z|^2 stays within [1.2^2 + 0.5^2, 1.2113^2 + 0.5053^2]
    assert 1.69 * 0.01 * (1 - 1e-3) <= -r <= (1.2113**2 + 0.5053**2) * 0.01
