import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import ftadp_torch.envs  # noqa: F401  (registers the environment)
from ftadp_torch.envs import DelayedWMREnv, DelayedWMRVectorEnv
from ftadp_torch.sim import Simulator
from ftadp_torch.systems import SinusoidReference, WheeledMobileRobot


def _no_warnings(check, *args, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check(*args, **kw)
    assert not caught, [str(w.message) for w in caught]


def test_gymnasium_and_sb3_checkers_pass_without_a_warning():
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    # through gym.make (a spec, so the render-mode checks run too)
    for mode in ("rgb_array", None):
        env = gym.make("ftadp/DelayedWMR-v0", t_final=0.2, render_mode=mode).unwrapped
        _no_warnings(check_env, env)
    _no_warnings(sb3_check_env, DelayedWMREnv(t_final=0.2), warn=True)


def test_registered_single_and_native_vector():
    env = gym.make("ftadp/DelayedWMR-v0", t_final=0.1)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (6,) and obs in env.observation_space
    # observation 2:4 is the paper's reference at t = 0
    np.testing.assert_allclose(obs[2:4], [1.2, 0.5], rtol=1e-6)
    venv = gym.make_vec(
        "ftadp/DelayedWMR-v0", num_envs=3, vectorization_mode="vector_entry_point", t_final=0.1
    )
    assert isinstance(venv, DelayedWMRVectorEnv)
    assert venv.robots is None or venv.robots.sim.x.shape[0] == 3
    obs, _ = venv.reset(seed=0)
    assert venv.robots.sim.x.shape == (3, 7)  # one tensor, not three simulators
    assert obs.shape == (3, 6) and obs in venv.observation_space
    obs, rew, term, trunc, _ = venv.step(np.zeros((3, 2), dtype=np.float32))
    assert rew.shape == (3,) and (rew < 0).all() and not term.any()


def test_native_vector_equals_gymnasiums_sync_vector_through_ends_and_autoresets():
    """Gymnasium's own SyncVectorEnv of single environments is the reference: the native
    vector form (one batched simulator, per-robot episode clocks and resets) gives the
    same observations, rewards, terminations, truncations and autoresets, robot by robot,
    over episodes that end at different times (a tight z_limit and random torques)."""
    kw = dict(t_final=0.25, z_limit=2.05, x0_spread=0.5)
    B = 4
    native = gym.make_vec("ftadp/DelayedWMR-v0", B, vectorization_mode="vector_entry_point", **kw)
    sync = gym.make_vec("ftadp/DelayedWMR-v0", B, vectorization_mode="sync", **kw)
    o1, _ = native.reset(seed=5)
    o2, _ = sync.reset(seed=5)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(0)
    ends = {"terminated": 0, "truncated": 0}
    for _ in range(70):
        a = rng.uniform(-1, 1, size=(B, 2)).astype(np.float32)
        r1, r2 = native.step(a), sync.step(a)
        # the same arithmetic on one row of a batch as on a batch of one
        np.testing.assert_allclose(r1[0], r2[0], rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(r1[1], r2[1], rtol=1e-12)
        np.testing.assert_array_equal(r1[2], r2[2])
        np.testing.assert_array_equal(r1[3], r2[3])
        ends["terminated"] += int(r1[2].sum())
        ends["truncated"] += int(r1[3].sum())
    # both kinds of end happened, so the autoreset of each was compared
    assert ends["terminated"] >= 1 and ends["truncated"] >= 1, ends


def test_divergence_ends_the_episode_finite_and_clipped():
    env = DelayedWMREnv(t_final=1.0, z_limit=2.05, x0_spread=0.0, delay=0.0)
    env.reset(seed=0)
    full = np.array([-1.0, -1.0], dtype=np.float32)  # both wheels backwards: z grows
    for _ in range(100):
        obs, r, term, trunc, info = env.step(full)
        if term:
            break
    assert term and not trunc and info == {"diverged": True}
    assert obs in env.observation_space and np.isfinite(obs).all()
    # the cost of staying at the limit for the rest of the episode
    assert r == pytest.approx(-(2.05**2) * (1.0 - env.steps * 0.01), rel=1e-12)
    assert 1 < env.steps < 100
    # a state gone to NaN: terminated with a finite observation inside the space
    env.reset(seed=0)
    env.robot.sim.x[:] = math.nan
    obs, r, term, _, _ = env.step(np.zeros(2, dtype=np.float32))
    assert term and np.isfinite(r) and obs in env.observation_space


def test_reward_is_minus_the_running_cost_with_the_saturation_term():
    """The reward of a step with a non-zero action: the z-part from a separate simulation of
    the same plant with the torque held, and U(u) of (9) in its closed form for R = 1,
    ``U(u) = 2 eps u atanh(u/eps) + eps^2 ln(1 - u^2/eps^2)`` per input, written here."""
    eps, a = 10.0, np.array([0.6, -0.3])
    env = DelayedWMREnv(t_final=0.05, x0_spread=0.0, delay=0.0, eps=eps)
    env.reset(seed=0)
    _, r, *_ = env.step(a.astype(np.float32))
    u = a.astype(np.float32).astype(np.float64) * eps * (1 - 1e-12)
    U = float(np.sum(2 * eps * u * np.arctanh(u / eps) + eps**2 * np.log1p(-((u / eps) ** 2))))
    plant, ref = WheeledMobileRobot(delay=0.0), SinusoidReference()
    held = torch.tensor(u).reshape(1, 2)
    sim = Simulator(plant, 1e-3, history=torch.zeros(1, 2), input=lambda t: held)
    z_cost = 0.0
    for _ in range(10):
        sim.step()
        z = sim.x[0, :2] - ref(sim.t)[0]
        z_cost += float(z @ z) * 1e-3
    assert U > 0.5  # the saturation term is a visible part of it
    assert -r == pytest.approx(z_cost + U * 0.01, rel=1e-12)


def test_rgb_frames_and_a_video():
    env = gym.make("ftadp/DelayedWMR-v0", t_final=0.1, render_mode="rgb_array")
    assert env.metadata["render_fps"] > 0
    env.reset(seed=0)
    first = env.render()
    for _ in range(5):
        env.step(np.ones(2, dtype=np.float32))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (300, 240, 3)
    assert not np.array_equal(first, frame)  # the path and the gauges moved
    native = DelayedWMRVectorEnv(num_envs=2, render_mode="rgb_array", t_final=0.1)
    native.reset(seed=0)
    frames = native.render()
    assert len(frames) == 2 and frames[0].shape == (300, 240, 3)
    assert DelayedWMREnv().render() is None  # no render_mode


def test_record_video_writes_an_episode(tmp_path):
    pytest.importorskip("moviepy", reason="RecordVideo writes through moviepy (extra [rl])")
    from gymnasium.wrappers import RecordVideo

    env = gym.make("ftadp/DelayedWMR-v0", t_final=0.2, render_mode="rgb_array")
    env = RecordVideo(
        env, str(tmp_path / "video"), episode_trigger=lambda e: True, disable_logger=True
    )
    env.reset(seed=0)
    done = False
    while not done:
        *_, term, trunc, _ = env.step(env.action_space.sample())
        done = term or trunc
    env.close()
    (video,) = (tmp_path / "video").glob("*.mp4")
    assert video.stat().st_size > 1000


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(control_dt=1e-4), "control_dt >= dt"),
        (dict(control_dt=0.0125, dt=0.01), "multiple of dt"),
        (dict(z_limit=1.0), "z_limit must be > 2"),
        (dict(render_mode="human"), "render_mode must be None or 'rgb_array'"),
    ],
)
def test_bad_settings_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        DelayedWMREnv(**kw)
