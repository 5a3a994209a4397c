"""``mann_torch.envs.StrictFeedbackEnv``: gymnasium's checker, the integration against SciPy,
seeding, episode ends, errors, and the core importing without gymnasium."""

import itertools
import math
import pickle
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
    env = make_env(changes=schedule, dt=0.003, t_end=0.03, u_max=50.0, dtype=np.float64, integrator="dopri5")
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
    env = make_env(changes=schedule, dt=0.002, t_end=0.1, dtype=np.float64, integrator="dopri5")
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
    e, _ = make_env(dtype=np.float64).reset(seed=3, options={"x0": [0.2, -0.1]})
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
    assert info["termination"] == "state_bound" and "left |x_i| <= x_max = 0.5" in info["why"]
    assert obs in env.observation_space and np.isfinite(reward)
    assert reward == -((2 * 0.5) ** 2) * (1.0 - (info["t"] - 0.01))  # the rest of the horizon at the worst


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


# ---------------------------------------------------------------------------------------------
# The attack on the environment, as a table that can be rerun: policies that must not gain by
# driving the plant out of the bounds, and inputs that must be refused by name.


def _fast_unstable_f(x):  # module level: the plant pickles (vector environments)
    return 1e3 * x[..., 0]


def _fast_unstable_f2(x):
    return 1e3 * x[..., 1]


def _one(x):
    return 1.0 + 0.0 * x[..., 0]


def fast_unstable_plant():
    """``x_i' = 1e3 x_i + x_{i+1}`` (``x_3 = u``): a fast, unstable plant (zero input keeps it at 0)."""
    return mt.StrictFeedbackPlant([_fast_unstable_f, _fast_unstable_f2], [_one, _one], [_one, _one])


def hold(a):
    return lambda k: a


def late(a, k0):
    return lambda k: 0.0 if k < k0 else a


# id, environment keywords, policy (step index -> action)
GAMING = [
    ("hold+1", dict(dt=0.01, t_end=5.0), hold(1.0)),
    ("hold-1", dict(dt=0.01, t_end=5.0), hold(-1.0)),
    ("hold+1-u_max-1e6", dict(dt=0.01, t_end=5.0, u_max=1e6), hold(1.0)),
    ("hold+1-u_max-1e300", dict(dt=0.01, t_end=5.0, u_max=1e300), hold(1.0)),
    ("hold+2-clipped-x_max-0.5", dict(dt=0.01, t_end=1.0, x_max=0.5), hold(2.0)),
    ("hold+1-fast-unstable-plant", dict(dt=0.01, t_end=1.0, plant="fast_unstable"), hold(1.0)),
    ("late+1-after-4s", dict(dt=0.01, t_end=5.0), late(1.0, 400)),
    ("late+1-last-step", dict(dt=0.01, t_end=1.0, x_max=0.11, u_max=1e3), late(1.0, 99)),
]


def episode_return(env, policy, seed=0):
    env.reset(seed=seed)
    ret, k = 0.0, 0
    while True:
        _, reward, terminated, truncated, info = env.step(np.array([policy(k)]))
        ret += reward
        k += 1
        if terminated or truncated:
            return ret, terminated, info


@needs_gym
@pytest.mark.parametrize(("kw", "policy"), [row[1:] for row in GAMING], ids=[row[0] for row in GAMING])
def test_no_policy_gains_by_leaving_the_bounds(kw, policy):
    """Each policy drives the plant out of the bounds: the episode terminates, says why, and returns
    less than doing nothing -- at most the worst tracking over the rest of the horizon."""
    kw = dict(kw)
    if kw.get("plant") == "fast_unstable":
        kw["plant"] = fast_unstable_plant()
    env = make_env(**kw)
    ret, terminated, info = episode_return(env, policy)
    zero, zero_terminated, _ = episode_return(env, hold(0.0))
    from mann_torch.envs.strict_feedback import TERMINATIONS

    assert terminated and info["termination"] in TERMINATIONS and info["why"], info
    assert not zero_terminated
    assert ret < zero, (ret, zero)
    t_k = info["t"] - env.dt  # the start of the terminating interval
    assert ret <= -((2 * env.x_max) ** 2) * (env.t_end - t_k) * (1 - 1e-12)


# id, environment keywords, error, message
BAD_ENVS = [
    ("x0_spread-1e308", dict(x0_spread=1e308), mt.ConfigError, r"x0_spread: expected at most x_max = 100"),
    (
        "x0+spread-beyond-x_max",
        dict(x0=[99.0, 0.0], x0_spread=5.0),
        mt.ConfigError,
        r"x0: .*\|x_i\| \+ x0_spread <= x_max",
    ),
    ("x0-complex", dict(x0=[0.1 + 1j, 0.0]), mt.ConfigError, r"x0: expected real numbers, got complex"),
    ("x0-None-entry", dict(x0=[None, 0.0]), mt.ConfigError, r"x0: expected real numbers, got object"),
    (
        "reference-beyond-x_max",
        dict(reference=mt.Constant(200.0)),
        mt.ConfigError,
        r"reference: expected \|y_d\^\(j\)\(t\)\| <= x_max = 100 .* got y_d = 200 at t = 0 s",
    ),
    (
        "reference-derivative-beyond-x_max",
        dict(reference=mt.Sinusoid(1.0, 200.0), dt=0.01, t_end=1.0),
        mt.ConfigError,
        r"got y_d\^\(1\) = 200 at t = 0 s",
    ),
    (
        "reference-leaves-later",
        dict(reference=mt.SmoothStep(0.0, 150.0, t0=2.0, tau=1.0), dt=0.01, t_end=5.0),
        mt.ConfigError,
        r"reference: .* got y_d = 1\d\d.* at t = 2",
    ),
    (
        "x_max-1e300",
        dict(x_max=1e300, dtype=np.float64),
        mt.ConfigError,
        r"x_max: expected a bound whose termination penalty",
    ),
    (
        "x_max-beyond-float32",
        dict(x_max=1e39),
        mt.ConfigError,
        r"x_max: expected at most the largest float32",
    ),
    ("dtype-float16", dict(dtype=np.float16), mt.ConfigError, r"dtype: expected np.float32 or np.float64"),
    # a weight that overflows the termination penalty is the one named, not x_max
    (
        "effort_weight-1e307",
        dict(effort_weight=1e307),
        mt.ConfigError,
        r"effort_weight: expected a weight whose termination penalty .* got effort_weight = 1e\+307",
    ),
    (
        "tracking_weight-1e305",
        dict(tracking_weight=1e305),
        mt.ConfigError,
        r"tracking_weight: expected a weight whose termination penalty .* got tracking_weight = 1e\+305",
    ),
    (
        "weights-each-finite-sum-overflows",
        dict(tracking_weight=8e301, effort_weight=5e306),
        mt.ConfigError,
        r"effort_weight: expected a weight whose termination penalty",  # the larger term's
    ),
    (
        "effort_weight-negative",
        dict(effort_weight=-1.0),
        mt.ConfigError,
        r"effort_weight: expected a finite number >= 0",
    ),
    (
        "tracking_weight-0",
        dict(tracking_weight=0.0),
        mt.ConfigError,
        r"tracking_weight: expected a finite number > 0",
    ),
    (
        "integrator-euler",
        dict(integrator="euler"),
        mt.ConfigError,
        r"integrator: expected one of \('rk4', 'dopri5'\)",
    ),
    ("max_substep-0", dict(max_substep=0.0), mt.ConfigError, r"max_substep: expected a finite number > 0"),
    (
        "steps-1e9",
        dict(dt=1e-8, t_end=10.0),
        mt.ConfigError,
        r"t_end: expected at most 1e\+08 sample periods",
    ),
    # a second round of cases, on the environment as it now is
    (
        "max_substep-1e-12",
        dict(dt=0.01, t_end=0.1, max_substep=1e-12),
        mt.ConfigError,
        r"max_substep: expected at most 25,000 RK4 steps per sample .* = 1e\+10",
    ),
    (
        "dopri5-rtol-1e-300",
        dict(dt=0.01, t_end=0.1, integrator="dopri5", rtol=1e-300),
        mt.ConfigError,
        r"rtol: expected at least 1e-14 \(a finer tolerance cannot be met in float64\), got 1e-300",
    ),
    (
        "plant-on-meta",
        dict(plant="meta", dt=0.01, t_end=0.1),
        mt.ConfigError,
        r"plant: expected every buffer on one device with values .* on meta",
    ),
    (
        "reference-on-meta",
        dict(reference="meta", dt=0.01, t_end=0.1),
        mt.ConfigError,
        r"reference: expected every buffer on one device with values \(the plant's, cpu\), got value on meta",
    ),
]


@needs_gym
@pytest.mark.parametrize(("kw", "error", "match"), [r[1:] for r in BAD_ENVS], ids=[r[0] for r in BAD_ENVS])
def test_attack_bad_construction(kw, error, match):
    kw = dict(kw)
    if kw.get("plant") == "meta":
        kw["plant"] = mt.paper_plant().to("meta")
    if kw.get("reference") == "meta":
        kw["reference"] = mt.Constant(0.1).to("meta")
    with pytest.raises(error, match=match):
        make_env(**kw)


@needs_gym
def test_attack_float32_dt_is_named_with_its_digits():
    with pytest.raises(mt.ConfigError, match=r"periods dt = 0.0099999997764825\d*, got 0.05"):
        make_env(dt=np.float32(0.01), t_end=0.05)


@needs_gym
def test_attack_refused_vector_reset_changes_nothing():
    """A reset whose x0 is refused for one copy leaves every copy's stored x0 as it was."""
    vec = make_vec(2, dt=0.01, t_end=0.05)
    vec.reset(seed=0)
    with pytest.raises(mt.ConfigError, match=r"options\['x0'\]: .* got \[500.0, 0.0\]"):
        vec.reset(options={"x0": np.array([[0.5, 0.0], [500.0, 0.0]])})
    np.testing.assert_array_equal(vec._x0, np.zeros((2, 2)))


# id, vector-environment keywords, error, message
BAD_VECTOR_ENVS = [
    (
        "num_envs-1e9",
        dict(num_envs=10**9),
        mt.ConfigError,
        r"num_envs: 1,000,000,000 copies need at least .* GB of this machine's memory",
    ),
    ("num_envs-0", dict(num_envs=0), mt.ConfigError, r"num_envs: expected an integer >= 1, got 0"),
    ("num_envs-float", dict(num_envs=4.0), mt.ConfigError, r"num_envs: expected an integer >= 1, got 4.0"),
    (
        "max_substep-1e-12",
        dict(num_envs=2, max_substep=1e-12),
        mt.ConfigError,
        r"max_substep: expected at most 25,000 RK4 steps per sample",
    ),
    (
        "x0_spread-1e308",
        dict(num_envs=2, x0_spread=1e308),
        mt.ConfigError,
        r"x0_spread: expected at most x_max = 100",
    ),
    (
        "autoreset_mode-lowercase",
        dict(num_envs=2, autoreset_mode="next_step"),
        mt.ConfigError,
        r"autoreset_mode: expected one of \['NextStep', 'SameStep', 'Disabled'\], got 'next_step'",
    ),
    (
        "max_episode_steps-0",
        dict(num_envs=2, max_episode_steps=0),
        mt.ConfigError,
        r"max_episode_steps: expected an integer >= 1, got 0",
    ),
]


@needs_gym
@pytest.mark.parametrize(
    ("kw", "error", "match"), [r[1:] for r in BAD_VECTOR_ENVS], ids=[r[0] for r in BAD_VECTOR_ENVS]
)
def test_attack_bad_vector_construction(kw, error, match):
    from mann_torch.envs import StrictFeedbackVectorEnv

    kw = dict(kw)
    with pytest.raises(error, match=match):
        StrictFeedbackVectorEnv(kw.pop("num_envs"), dt=0.01, t_end=0.1, **kw)


# id, action, error, message
BAD_ACTIONS = [
    ("None", None, mt.ConfigError, r"action: expected real numbers, got None"),
    ("complex", np.array([0.5 + 0.5j]), mt.ConfigError, r"action: expected real numbers, got complex"),
    (
        "complex-tensor",
        torch.tensor([0.5 + 0.5j]),
        mt.ConfigError,
        r"action: expected real numbers, got complex",
    ),
    ("string", "0.5", mt.ConfigError, r"action: expected real numbers, got <U3"),
    ("bool", np.array([True]), mt.ConfigError, r"action: expected real numbers, got bool"),
    ("two", np.zeros(2), mt.ShapeError, r"action: expected shape \(1,\), got \(2,\)"),
    ("nan", np.array([np.nan]), mt.ConfigError, r"action: expected a finite number, got nan"),
    ("inf", [math.inf], mt.ConfigError, r"action: expected a finite number, got inf"),
]


@needs_gym
@pytest.mark.parametrize(
    ("action", "error", "match"), [r[1:] for r in BAD_ACTIONS], ids=[r[0] for r in BAD_ACTIONS]
)
def test_attack_bad_actions_leave_the_episode(action, error, match):
    env = make_env(dt=0.01, t_end=0.05)
    env.reset(seed=0)
    env.step(np.array([0.1]))
    with pytest.raises(error, match=match):
        env.step(action)
    assert env.t == pytest.approx(0.01)  # nothing advanced
    env.step(np.array([0.1]))  # and the episode goes on


@needs_gym
def test_reset_x0_beyond_the_box_is_refused():
    env = make_env(x0_spread=0.5)
    with pytest.raises(mt.ConfigError, match=r"options\['x0'\]: .*x0_spread <= x_max"):
        env.reset(options={"x0": [99.8, 0.0]})


@needs_gym
def test_pickles_and_the_copy_steps_the_same():
    env = make_env(changes=mt.paper_scenario(1), reference=mt.Sinusoid(0.1, 1.0), x0_spread=0.01, dt=0.01)
    copy = pickle.loads(pickle.dumps(env))
    a, _ = env.reset(seed=5)
    b, _ = copy.reset(seed=5)
    np.testing.assert_array_equal(a, b)
    for _ in range(3):
        np.testing.assert_array_equal(env.step(np.array([0.2]))[0], copy.step(np.array([0.2]))[0])


@needs_gym
def test_registered_with_gymnasium():
    import gymnasium as gym

    from mann_torch.envs import ENV_ID, MAX_EPISODE_STEPS

    env = gym.make("mann_torch.envs:" + ENV_ID, dt=0.01, t_end=0.05)
    assert env.spec.id == ENV_ID and env.spec.max_episode_steps == MAX_EPISODE_STEPS == 30_000
    obs, _ = env.reset(seed=0)
    assert obs.shape == (5,)


@needs_gym
@pytest.mark.parametrize("kind", ["sync", "async"])
def test_under_gymnasium_vector(kind):
    """Two copies under gymnasium's vector environments step as two single environments do."""
    import gymnasium as gym

    from mann_torch.envs import ENV_ID

    kw = dict(dt=0.01, t_end=0.03, x0_spread=0.05)
    fns = [lambda: gym.make(ENV_ID, **kw) for _ in range(2)]
    vec = gym.vector.SyncVectorEnv(fns) if kind == "sync" else gym.vector.AsyncVectorEnv(fns)
    try:
        obs, _ = vec.reset(seed=[1, 2])
        singles = [make_env(**kw) for _ in range(2)]
        ref = [e.reset(seed=s)[0] for e, s in zip(singles, (1, 2))]
        np.testing.assert_array_equal(obs, np.stack(ref))
        actions = np.array([[0.3], [-0.2]])
        for _ in range(2):
            obs, reward, *_ = vec.step(actions)
            steps = [e.step(a) for e, a in zip(singles, actions)]
            np.testing.assert_array_equal(obs, np.stack([s[0] for s in steps]))
            np.testing.assert_array_equal(reward, [s[1] for s in steps])
    finally:
        vec.close()


# ---------------------------------------------------------------------------------------------
# The fixed-step integration, the reward options and the natively batched vector environment.
RK4_TOL = 5e-8  # RK4 at max_substep 1 ms against dopri5 at rtol 1e-10 (measured 1.1e-9 and 1.4e-8)


@needs_gym
@pytest.mark.parametrize("dt", [0.003, 0.01])
def test_rk4_integration_is_dopri5s_to_tolerance(dt):
    """Random inputs up to u = 100 and a x20 change inside an interval: the default RK4 plant (1 ms
    substeps) against torchdiffeq's dopri5 at rtol 1e-10, states and rewards."""
    schedule = mt.ChangeSchedule([mt.Change(0.5 * dt + 0.01, "scale", 20.0)])
    kw = dict(changes=schedule, dt=dt, t_end=10 * dt, dtype=np.float64, reference=mt.Sinusoid(0.1, 3.0))
    rk4, ref = make_env(**kw), make_env(integrator="dopri5", **kw)
    assert rk4.integrator == "rk4" and rk4._plants.substeps == math.ceil(dt / 1e-3)
    rk4.reset(seed=0, options={"x0": [0.05, -0.1]})
    ref.reset(seed=0, options={"x0": [0.05, -0.1]})
    rng = np.random.default_rng(1)
    for _ in range(10):
        a = rng.uniform(-1, 1, 1)
        o1, r1, *_ = rk4.step(a)
        o2, r2, *_ = ref.step(a)
        np.testing.assert_allclose(o1, o2, rtol=0, atol=RK4_TOL)
        assert r1 == pytest.approx(r2, rel=1e-6, abs=1e-14)  # measured 1.2e-7


@needs_gym
def test_reward_options_and_float32_spaces():
    """``-w_e int e_1^2 dt - w_u a^2 dt``, float32 spaces by default, and the penalty with both weights."""
    base = make_env(dt=0.01, t_end=0.05)
    assert base.observation_space.dtype == np.float32 and base.action_space.dtype == np.float32
    obs, _ = base.reset(seed=0)
    assert obs.dtype == np.float32
    weighted = make_env(dt=0.01, t_end=0.05, tracking_weight=1e4, effort_weight=0.5)
    weighted.reset(seed=0)
    for a in (0.3, -2.0):  # the second is clipped to -1
        o1, r1, *_ = base.step(np.array([a], dtype=np.float32))
        o2, r2, *_ = weighted.step(np.array([a], dtype=np.float32))
        assert o1.dtype == np.float32 and o1 in base.observation_space
        np.testing.assert_array_equal(o1, o2)
        a_c = min(abs(float(np.float32(a))), 1.0)
        assert r2 == pytest.approx(1e4 * r1 - 0.5 * a_c**2 * 0.01, rel=1e-12)
    env = make_env(dt=0.01, t_end=1.0, x_max=0.5, tracking_weight=3.0, effort_weight=2.0)
    ret, terminated, info = episode_return(env, hold(2.0))
    assert terminated and info["termination"] == "state_bound"
    t_k = info["t"] - 0.01
    assert ret <= -(3.0 * (2 * 0.5) ** 2 + 2.0) * (1.0 - t_k) * (1 - 1e-12)


def make_vec(num=3, **kw):
    from mann_torch.envs import StrictFeedbackVectorEnv

    return StrictFeedbackVectorEnv(num, **kw)


VEC_KW = dict(
    dt=0.01,
    t_end=0.05,
    x0_spread=0.05,
    changes=mt.ChangeSchedule([mt.Change(0.023, "scale", 20.0)]),
    dtype=np.float64,
)


@needs_gym
def test_vector_env_is_single_envs_stepped_together_with_next_step_autoreset():
    """Copy i seeded with s_i steps exactly as a single environment seeded with s_i -- a change inside
    an interval, truncation and the next-step autoreset (reset, reward 0, no flags) included."""
    from gymnasium.vector import AutoresetMode

    vec = make_vec(3, **VEC_KW)
    assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    singles = [make_env(**VEC_KW) for _ in range(3)]
    obs, _ = vec.reset(seed=[1, 2, 3])
    np.testing.assert_array_equal(obs, np.stack([e.reset(seed=s)[0] for e, s in zip(singles, (1, 2, 3))]))
    rng = np.random.default_rng(0)
    ended = np.zeros(3, dtype=bool)
    for step in range(12):
        a = rng.uniform(-1, 1, (3, 1))
        obs, reward, terminated, truncated, info = vec.step(a)
        want = [
            (e.reset()[0], 0.0, False, False) if ended[j] else e.step(a[j])[:4] for j, e in enumerate(singles)
        ]
        np.testing.assert_array_equal(obs, np.stack([w[0] for w in want]))
        np.testing.assert_array_equal(reward, [w[1] for w in want])
        np.testing.assert_array_equal(truncated, [w[3] for w in want])
        assert not terminated.any()
        ended = truncated | terminated
        assert ended.all() == (step in (4, 10)) and info["_t"].all()
        np.testing.assert_allclose(info["t"], [0.0 if step in (5, 11) else 0.01 * ((step % 6) + 1)] * 3)


@needs_gym
def test_vector_env_spaces_dtypes_and_checks():
    from gymnasium.utils.passive_env_checker import check_obs

    vec = make_vec(4, dt=0.01, t_end=0.03)
    assert vec.single_observation_space.shape == (5,) and vec.observation_space.shape == (4, 5)
    assert vec.action_space.shape == (4, 1) and vec.action_space.dtype == np.float32
    obs, info = vec.reset(seed=0)
    assert obs.dtype == np.float32 and obs in vec.observation_space
    for o in obs:
        check_obs(o, vec.single_observation_space, "reset")
    obs, reward, terminated, truncated, info = vec.step(vec.action_space.sample())
    assert obs in vec.observation_space and reward.shape == (4,) and reward.dtype == np.float64
    assert terminated.dtype == truncated.dtype == np.bool_
    assert set(info) >= {"t", "_t", "u", "e_1", "saturated", "termination", "_termination", "why"}
    with pytest.raises(mt.ShapeError, match=r"actions: expected shape \(4, 1\), got \(3, 1\)"):
        vec.step(np.zeros((3, 1)))
    with pytest.raises(mt.ConfigError, match=r"actions: expected real numbers, got complex"):
        vec.step(np.zeros((4, 1), dtype=complex))
    with pytest.raises(mt.ConfigError, match=r"actions: expected finite numbers, got nan for copy 2"):
        vec.step(np.array([[0.0], [0.0], [np.nan], [0.0]]))
    with pytest.raises(mt.ConfigError, match=r"seed: expected None, an int >= 0 or 4 seeds"):
        vec.reset(seed=[1, 2])
    with pytest.raises(mt.ConfigError, match=r"StrictFeedbackVectorEnv: unknown keyword argument"):
        make_vec(2, step_size=1)
    with pytest.raises(mt.ConfigError, match=r"autoreset_mode: expected one of"):
        make_vec(2, autoreset_mode="sometimes")


@needs_gym
def test_vector_env_seeding_is_deterministic_per_copy():
    from gymnasium.utils.env_checker import data_equivalence

    a, b = make_vec(4, **VEC_KW), make_vec(4, **VEC_KW)
    runs = []
    for env in (a, b, a):
        obs, _ = env.reset(seed=7)
        steps = [env.step(np.full((4, 1), 0.3)) for _ in range(7)]  # through one autoreset
        runs.append((obs, steps))
    assert data_equivalence(runs[0], runs[1], exact=True) and data_equivalence(runs[0], runs[2], exact=True)
    obs, _ = a.reset(seed=7)
    single = make_env(**VEC_KW)
    np.testing.assert_array_equal(obs[2], single.reset(seed=9)[0])  # seed + i, as SyncVectorEnv does
    other, _ = a.reset(seed=8)
    assert not np.array_equal(other, obs)


@needs_gym
def test_vector_env_same_step_and_disabled_autoreset():
    from gymnasium.error import ResetNeeded
    from gymnasium.vector import AutoresetMode

    kw = dict(VEC_KW, t_end=0.02)
    same = make_vec(2, autoreset_mode=AutoresetMode.SAME_STEP, **kw)
    nxt = make_vec(2, **kw)
    same.reset(seed=0)
    nxt.reset(seed=0)
    a = np.full((2, 1), 0.2)
    same.step(a)
    nxt.step(a)
    obs_s, _, _, trunc_s, info = same.step(a)
    obs_n, _, _, trunc_n, _ = nxt.step(a)
    assert trunc_s.all() and trunc_n.all()
    np.testing.assert_array_equal(np.stack(info["final_obs"]), obs_n)  # the last observation
    np.testing.assert_array_equal(obs_s, nxt.step(a)[0])  # the new episode's first, at once
    off = make_vec(2, autoreset_mode=AutoresetMode.DISABLED, **kw)
    off.reset(seed=0)
    off.step(a)
    off.step(a)
    with pytest.raises(ResetNeeded, match=r"copy 0's episode has ended"):
        off.step(a)
    off.reset(options={"reset_mask": np.array([True, False])})
    with pytest.raises(ResetNeeded, match=r"copy 1's episode has ended"):
        off.step(a)
    off.reset(options={"reset_mask": np.array([False, True])})
    off.step(a)


@needs_gym
def test_seeds_numpy_integers_and_refused_seeds_by_name():
    """A numpy integer (or integer array) seeds as the Python int does; a negative, bool or
    non-integer seed is a ConfigError naming ``seed``, not gymnasium's own error."""
    kw = dict(dt=0.01, t_end=0.05, x0_spread=0.05)
    vec = make_vec(3, **kw)
    want, _ = vec.reset(seed=[5, 6, 7])
    for seed in (5, np.int64(5), np.array([5, 6, 7]), [np.int64(5), 6, np.uint8(7)], (5, 6, 7)):
        np.testing.assert_array_equal(vec.reset(seed=seed)[0], want)
    env = make_env(**kw)
    np.testing.assert_array_equal(env.reset(seed=np.int64(6))[0], want[1])
    for seed in (-1, [0, -1, 2], True, [True, 0, 1], 1.0, np.array([0.0, 1.0, 2.0]), "5", [0, 1]):
        with pytest.raises(mt.ConfigError, match=r"seed: expected None, an int >= 0 or 3 seeds") as caught:
            vec.reset(seed=seed)
        assert caught.value.key == "seed"
    for seed in (-1, True, np.bool_(True), 1.5, np.float64(2.0)):
        with pytest.raises(mt.ConfigError, match=r"seed: expected None or an integer >= 0") as caught:
            env.reset(seed=seed)
        assert caught.value.key == "seed"


@needs_gym
def test_vector_reset_seeds_only_the_copies_it_resets():
    """``reset(seed=s, options={"reset_mask": m})`` seeds copy i with ``s + i`` for the copies of m
    only (as SyncVectorEnv does): the others' generators go on as if no seed had been given."""
    from gymnasium.vector import AutoresetMode

    def next_draws(seed):
        vec = make_vec(3, dt=0.01, t_end=0.05, x0_spread=0.05, autoreset_mode=AutoresetMode.DISABLED)
        vec.reset(seed=0)
        for _ in range(5):  # every copy truncated
            vec.step(np.zeros((3, 1)))
        first, _ = vec.reset(seed=seed, options={"reset_mask": np.array([True, False, False])})
        return first[0], vec.reset(options={"reset_mask": np.array([False, True, True])})[0][1:]

    copy_0, others = next_draws(100)
    np.testing.assert_array_equal(others, next_draws(None)[1])
    np.testing.assert_array_equal(copy_0, make_env(dt=0.01, t_end=0.05, x0_spread=0.05).reset(seed=100)[0])


@needs_gym
def test_refused_reset_seeds_nothing():
    """A reset refused for its x0 leaves the generators (and a single env's running episode) as
    they were: the next episodes draw what they would have drawn."""
    kw = dict(dt=0.01, t_end=0.05, x0_spread=0.01)
    bad = {"x0": np.array([500.0, 0.0])}
    for make in (lambda: make_vec(2, **kw), lambda: make_env(**kw)):
        plain, refused = make(), make()
        plain.reset(seed=0)
        refused.reset(seed=0)
        with pytest.raises(mt.ConfigError, match=r"options\['x0'\]"):
            refused.reset(seed=123, options=bad)
        np.testing.assert_array_equal(refused.reset()[0], plain.reset()[0])
    env = make_env(**kw)
    env.reset(seed=0)
    env.step(np.zeros(1))
    with pytest.raises(mt.ConfigError, match=r"seed: expected None or an integer >= 0"):
        env.reset(seed=-1, options={"x0": [0.0, 0.0]})
    with pytest.raises(mt.ConfigError, match=r"options\['x0'\]"):
        env.reset(seed=1, options=bad)
    assert env.step(np.zeros(1))[4]["t"] == pytest.approx(0.02)  # the episode went on


@needs_gym
def test_vector_same_step_autoreset_is_sync_vector_envs():
    """SAME_STEP: obs, rewards, flags, info, ``final_obs`` and ``final_info`` (values and masks) are
    those of gymnasium's SyncVectorEnv of single environments in SAME_STEP mode, copies ending
    apart (one terminates, two truncate); the main info of an ended copy is its reset's."""
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode

    kw = dict(dt=0.01, t_end=0.05, x_max=0.5, u_max=20.0, x0_spread=0.05, dtype=np.float64)
    vec = make_vec(3, autoreset_mode=AutoresetMode.SAME_STEP, **kw)
    sync = gym.vector.SyncVectorEnv([lambda: make_env(**kw)] * 3, autoreset_mode=AutoresetMode.SAME_STEP)

    def same_info(got, want):
        assert set(want) - set(got) <= {"diverged", "_diverged"}, set(want) - set(got)
        assert set(got) <= set(want), set(got) - set(want)
        for key, v in got.items():
            if key == "final_info":
                same_info(v, want[key])
            elif key == "final_obs":
                assert [o is None for o in v] == [o is None for o in want[key]]
                for o, w in zip(v, want[key]):
                    if o is not None:
                        np.testing.assert_array_equal(o, w)
            else:
                assert v.tolist() == want[key].tolist(), key

    try:
        obs, _ = vec.reset(seed=[1, 2, 3])
        np.testing.assert_array_equal(obs, sync.reset(seed=[1, 2, 3])[0])
        seen = np.zeros(2, dtype=int)  # steps with a copy terminated, truncated
        for _ in range(10):
            a = np.array([[0.1], [1.0], [-0.3]])
            got, want = vec.step(a), sync.step(a)
            for g, w in zip(got[:4], want[:4]):
                np.testing.assert_array_equal(g, w)
            same_info(got[4], want[4])
            ended = got[2] | got[3]
            seen += [got[2].any(), got[3].any()]
            if ended.any() and not ended.all():
                np.testing.assert_array_equal(got[4]["_final_obs"], ended)
                assert (got[4]["t"][ended] == 0.0).all() and (got[4]["t"][~ended] > 0.0).all()
        assert seen.tolist() == [3, 2]  # copy 1 terminates at steps 3, 6, 9; the others truncate at 5, 10
    finally:
        sync.close()


@needs_gym
def test_vector_env_terminates_copies_apart_with_the_penalty():
    """One copy driven out of the bounds terminates with the penalty; the others run on."""
    vec = make_vec(3, dt=0.01, t_end=1.0, x_max=0.5)
    vec.reset(seed=0)
    for _ in range(100):
        _, reward, terminated, _, info = vec.step(np.array([[0.0], [2.0], [0.0]]))
        if terminated.any():
            break
    assert terminated.tolist() == [False, True, False] and info["termination"][1] == "state_bound"
    t_k = info["t"][1] - 0.01
    assert reward[1] == pytest.approx(-((2 * 0.5) ** 2) * (1.0 - t_k)) and reward[0] > -1e-3
    _, reward, _, _, info = vec.step(np.zeros((3, 1)))
    assert reward[1] == 0.0 and info["t"][1] == 0.0 and info["t"][0] > 0.0  # copy 1 restarted


@needs_gym
def test_make_vec_builds_the_batched_env():
    import gymnasium as gym

    from mann_torch.envs import ENV_ID, StrictFeedbackVectorEnv

    vec = gym.make_vec(ENV_ID, num_envs=4, dt=0.01, t_end=0.05)
    assert isinstance(vec.unwrapped, StrictFeedbackVectorEnv) and vec.num_envs == 4
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (4, 5)
    capped = gym.make_vec(ENV_ID, num_envs=2, dt=0.01, t_end=0.05, max_episode_steps=2)
    capped.reset(seed=0)
    capped.step(np.zeros((2, 1)))
    assert capped.step(np.zeros((2, 1)))[3].all()  # the time limit, before t_end


def test_docs_training_table_is_the_committed_output():
    """The PPO table in docs/online.md is the committed output of experiments/train_ppo.py."""
    out = (ROOT / "docs" / "bench" / "train_ppo.txt").read_text().splitlines()
    doc = (ROOT / "docs" / "online.md").read_text().splitlines()
    rows = [line for line in out if line.startswith("|")]
    assert len(rows) == 5 and all(row in doc for row in rows)
    assert out[0].startswith("# python experiments/train_ppo.py")
