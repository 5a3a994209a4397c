"""``mann_torch.envs.StrictFeedbackEnv``: gymnasium's checker, the integration against SciPy,
seeding, episode ends, errors, and the core importing without gymnasium."""

import itertools
import subprocess
import sys
import warnings
from importlib.util import find_spec

import numpy as np
import pytest
import torch
from helpers import ROOT, third_order_plant
from sampled import paper_plant_rhs, plant_interval, sampled_loop
from scipy.integrate import solve_ivp

import mann_torch as mt

HAS_GYM = find_spec("gymnasium") is not None
needs_gym = pytest.mark.skipif(not HAS_GYM, reason="gymnasium is not installed: pip install -e '.[gym]'")
STATE_TOL = 1e-9  # the environment's dopri5 at rtol 1e-10 against DOP853 at 1e-12


def squared_error_integral(x, u, t0, t1, schedule, y_d=0.1):
    """``int_{t0}^{t1} (x_1 - y_d)^2 dt`` along the NumPy plant from ``x`` ``(1, 2)`` with ``u`` held."""

    def rhs(t, z, s, b):
        return np.append(paper_plant_rhs(t, z[:2], u, s, b), (z[0] - y_d) ** 2)

    z = np.append(x.ravel(), 0.0)
    cuts = [t0, *schedule.change_times(t0, t1), t1]
    for a, b in itertools.pairwise(cuts):
        scale, offset = schedule.affine_at(a, 2)
        args = (scale.numpy(), offset.numpy())
        z = solve_ivp(rhs, (a, b), z, args=args, method="DOP853", rtol=1e-12, atol=1e-16).y[:, -1]
    return z[2]


def make_env(**kw):
    from mann_torch.envs import StrictFeedbackEnv

    return StrictFeedbackEnv(**kw)


@needs_gym
@pytest.mark.parametrize(
    "kw",
    [
        dict(changes=mt.paper_scenario(1), x0_spread=0.01),
        dict(plant=third_order_plant(), reference=mt.Sinusoid(0.1, 1.0), dt=0.01, t_end=1.0),
    ],
    ids=["paper-scenario1", "third-order-sinusoid"],
)
def test_passes_gymnasiums_checker_without_warnings(kw):
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    from mann_torch.envs.strict_feedback import ENV_ID

    env = gym.make(ENV_ID, **kw)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []
    n = env.unwrapped.n
    assert env.observation_space.shape == (2 * n + 1,) and env.action_space.shape == (1,)


@needs_gym
def test_steps_match_scipy_across_a_change_inside_an_interval():
    """Random actions, 3 ms samples, a x20 change at 10 ms inside the interval [9, 12] ms: the state
    against the NumPy plant under SciPy, and the reward against the integral of e_1^2."""
    schedule = mt.ChangeSchedule([mt.Change(0.01, "scale", 20.0)])
    env = make_env(changes=schedule, dt=0.003, t_end=0.03, u_max=50.0)
    obs, info = env.reset(seed=0, options={"x0": [0.05, -0.1]})
    rng = np.random.default_rng(0)
    x = np.array([[0.05, -0.1]])
    for k in range(10):
        a = rng.uniform(-1, 1, 1)
        obs, reward, terminated, truncated, info = env.step(a)
        t0, t1 = 0.003 * k, 0.003 * (k + 1)
        x_ref = plant_interval(x, 50.0 * a, t0, t1, schedule)
        np.testing.assert_allclose(obs[:2], x_ref[0], rtol=0, atol=STATE_TOL)
        # the reward: -int e_1^2 dt, the NumPy plant with the integral as one more state under SciPy
        assert reward == pytest.approx(-squared_error_integral(x, 50.0 * a, t0, t1, schedule), rel=1e-8)
        assert info["t"] == pytest.approx(t1) and info["u"] == pytest.approx(50.0 * a[0])
        assert not terminated and truncated == (k == 9)
        x = x_ref
    np.testing.assert_array_equal(obs[2:], [0.1, 0.0, 0.0])


@needs_gym
def test_with_the_online_controller_it_is_the_scipy_sampled_loop():
    """Env + OnlineController at 2 ms gives the trajectory of the SciPy-simulated sampled loop."""
    ctrl = mt.BacksteppingMANN(2, seed=0)
    schedule = mt.ChangeSchedule([mt.Change(0.05, "scale", 20.0)])
    env = make_env(changes=schedule, dt=0.002, t_end=0.1)
    online = mt.OnlineController(ctrl, mt.paper_plant(), mt.Constant(0.1))
    obs, info = env.reset(seed=0)
    xs = [obs[:2]]
    done = False
    while not done:
        u = online.step(obs[:2], info["t"], env.dt)
        obs, _, terminated, truncated, info = env.step(u.numpy().reshape(1) / env.u_max)
        xs.append(obs[:2])
        done = terminated or truncated
    _, x_ref = sampled_loop(
        mt.OnlineController(ctrl, mt.paper_plant(), mt.Constant(0.1)), schedule, [0, 0], 0.1, 0.002
    )
    np.testing.assert_allclose(np.stack(xs), x_ref[:, 0], rtol=0, atol=STATE_TOL)


@needs_gym
def test_reset_seed_is_reproducible():
    env = make_env(x0_spread=0.05)
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    c, _ = env.reset(seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c) and np.all(np.abs(a[:2]) <= 0.05)
    env.step(np.array([0.3]))
    d, _ = env.reset(seed=3)
    np.testing.assert_array_equal(a, d)
    e, _ = make_env().reset(seed=3, options={"x0": [0.2, -0.1]})
    np.testing.assert_array_equal(e[:2], [0.2, -0.1])


@needs_gym
def test_episode_ends():
    from gymnasium.error import ResetNeeded

    env = make_env(dt=0.01, t_end=0.03)
    with pytest.raises(ResetNeeded, match="call reset"):
        env.step(np.array([0.0]))
    env.reset(seed=0)
    flags = [env.step(np.array([0.0]))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]
    with pytest.raises(ResetNeeded):
        env.step(np.array([0.0]))

    # full input against a small state bound: terminated, the observation clipped into the box
    env = make_env(dt=0.01, t_end=1.0, x_max=0.5)
    env.reset(seed=0)
    for _ in range(100):
        obs, reward, terminated, truncated, info = env.step(np.array([2.0]))
        assert info["saturated"] and info["u"] == 100.0  # clipped to u_max
        if terminated:
            break
    assert terminated and not truncated and info["diverged"]
    assert obs in env.observation_space and np.isfinite(reward)


@needs_gym
@pytest.mark.parametrize(
    ("kw", "error", "match"),
    [
        (dict(step_size=0.1), mt.ConfigError, r"StrictFeedbackEnv: unknown keyword argument\(s\): step_size"),
        (dict(dt=0.003, t_end=0.01), mt.ConfigError, r"t_end: expected a whole number of periods"),
        (dict(dt=0.0), mt.ConfigError, r"dt: expected a finite number > 0, got 0.0"),
        (dict(plant=mt.PaperPlant(2, a=torch.ones(3))), mt.ShapeError, r"plant: expected no batch"),
        (dict(reference=0.1), mt.ConfigError, r"reference: expected a Reference, got float"),
        (dict(x0=[0.0]), mt.ShapeError, r"x0: expected shape \(2,\), got \(1,\)"),
        (dict(render_mode="human"), mt.ConfigError, r"render_mode: expected None"),
    ],
)
def test_bad_construction(kw, error, match):
    with pytest.raises(error, match=match):
        make_env(**kw)


@needs_gym
def test_bad_actions_and_options():
    env = make_env()
    with pytest.raises(mt.ConfigError, match=r"options: unknown key\(s\) \['y0'\]"):
        env.reset(options={"y0": 1})
    env.reset(seed=0)
    with pytest.raises(mt.ShapeError, match=r"action: expected shape \(1,\), got \(2,\)"):
        env.step(np.zeros(2))
    with pytest.raises(mt.ConfigError, match="action: expected a finite number, got nan"):
        env.step(np.array([np.nan]))
    assert env.t == 0.0  # nothing advanced


def test_core_imports_without_gymnasium():
    """With gymnasium hidden, ``import mann_torch`` and ``mann_torch.envs`` work; the env says how to
    install it."""
    code = (
        "import sys; sys.modules['gymnasium'] = None\n"
        "import mann_torch, mann_torch.envs\n"
        "assert 'gymnasium' not in {m for m in sys.modules if sys.modules[m] is not None}\n"
        "try:\n"
        "    from mann_torch.envs import StrictFeedbackEnv\n"
        "except ImportError as exc:\n"
        "    print(exc)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert "pip install -e '.[gym]'" in out.stdout, out.stdout + out.stderr
