"""The plugin API: a model, plant, controller and disturbance added without editing the package.

Both routes are exercised on the same tiny plugin (a damped point mass ``p' = v``,
``v' = -c v + a``): registration from Python, and entry points of an installed package (a
fake ``dist-info`` on ``sys.path``, which :mod:`importlib.metadata` reads like an installed
one). The numbers are checked against independent computations: the terminal ingredients
against scipy's Riccati and Lyapunov solvers, the numpy plant against the built-in ODE plant
on the CasADi model, the plugin disturbance against the built-in constant one, the plugin
controller's closed loop against the exact discretisation ``expm``.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import expm, solve_continuous_are, solve_continuous_lyapunov

import harness.controllers as external
import rhc.models
from harness import plugins
from harness.experiment import build_plant_for, build_setup, describe_setup, run_scenario
from harness.runner import run_closed_loop
from harness.scenario import ScenarioError, parse_scenario
from rhc.controller import ControlDecision
from rhc.models import NominalModel

REPO = Path(__file__).resolve().parents[1]
SUBPROCESS_TIMEOUT = 300  # s; a hang guard only

DAMPING = 0.5
"""``c`` of the damped point mass, 1/s."""


# --------------------------------------------------------------------------------------------
# the plugin (module-level, so that it pickles for sweep workers)
# --------------------------------------------------------------------------------------------


def damped_mass(damping: float = DAMPING) -> NominalModel:
    """``x = [p, v]`` (m, m/s), ``u = [a]`` (m/s^2): ``p' = v``, ``v' = -c v + a``."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    f = ca.Function("damped_mass", [x, u], [ca.vertcat(x[1], -damping * x[1] + u[0])])
    return NominalModel("damped_mass", f, ("p", "v"), ("a",), {"c": damping}, is_linear=True)


def damped_mass_rhs(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The same system in plain numpy (the plant's truth)."""
    return np.array([x[1], -DAMPING * x[1] + u[0]])


PLANT = plugins.OdePlantFactory(damped_mass_rhs)
"""Plant plugin: the ODE plant on :func:`damped_mass_rhs`."""


class Push:
    """A constant push ``g = [0, amp]`` (a disturbance plugin)."""

    def __init__(self, amp: float) -> None:
        self.amp = float(amp)
        self.bound = abs(self.amp)

    def reset(self, rng: np.random.Generator) -> None:
        """Nothing random."""

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array([0.0, self.amp])


def make_push(amp: float = 0.1) -> Push:
    """Disturbance plugin factory."""
    return Push(amp)


class HoldLQR:
    """``u = K x_k`` held over each period (a controller plugin): ``K`` from the setup's
    terminal ingredients (the LQR gain of the linearisation)."""

    def __init__(self, mode: str, period: float, gain: np.ndarray) -> None:
        self.mode = mode
        self.period = period
        self.gain = gain

    def reset(self) -> None:
        """Nothing to forget."""

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        u = self.gain @ np.asarray(x, dtype=float)
        return ControlDecision(schedule=lambda tau: u.copy())


def make_hold_lqr(setup, period: float, scale: float = 1.0, mode: str = "hold_lqr") -> HoldLQR:
    """Controller plugin factory ``factory(setup, period, **params)``."""
    return HoldLQR(mode, period, scale * np.asarray(setup.terminal.K, dtype=float))


def make_ep_hold_lqr(setup, period: float, scale: float = 1.0) -> HoldLQR:
    """The same controller as the installed package's mode ``ep_hold_lqr`` (a controller
    reports the name it is registered under)."""
    return make_hold_lqr(setup, period, scale, mode="ep_hold_lqr")


NAMES = {"models": "damped_mass", "plants": "damped_ode", "disturbances": "push"}
FACTORIES = {"models": damped_mass, "plants": PLANT, "disturbances": make_push}

SCENARIO = """
name = "plugin_case_v1"
[plant]
kind = "{plant}"
dt = 0.01
substeps = 2
[model]
name = "{model}"
[ocp]
horizon = 2.0
Q = [1.0, 1.0]
R = [1.0]
[solver]
name = "lq_exact"
[controller]
modes = ["ideal"]
period = 0.1
[[disturbance]]
kind = "{disturbance}"
amp = 0.2
[run]
x0 = [1.0, -0.5]
duration = 2.0
"""


def _text(plant: str, model: str, disturbance: str) -> str:
    return SCENARIO.format(plant=plant, model=model, disturbance=disturbance)


def _constant(route: dict[str, str], push: float) -> str:
    """The route's model on the built-in ODE plant with the built-in constant disturbance."""
    text = _text("ode", route["models"], "constant")
    return text.replace("amp = 0.2", f"value = [0.0, {push}]")


# --------------------------------------------------------------------------------------------
# fixtures: a clean registry per test, and the two routes
# --------------------------------------------------------------------------------------------


@pytest.fixture
def clean(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fresh registries (models, controllers, plugins) restored after the test."""
    monkeypatch.setattr(rhc.models, "MODELS", dict(rhc.models.MODELS))
    monkeypatch.setattr(external, "CONTROLLERS", dict(external.CONTROLLERS))
    monkeypatch.setattr(plugins, "_REGISTERED", {k: {} for k in plugins._REGISTERED})
    monkeypatch.setattr(plugins, "_ENTRY_POINT_CACHE", {})
    monkeypatch.setattr(plugins, "_ALLOWED", set())
    monkeypatch.setattr(plugins, "_SPECS", [])


def _fake_distribution(site: Path) -> None:
    """An installed package ``rhc-fake-plugin`` whose entry points name this test module."""
    dist = site / "rhc_fake_plugin-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: rhc-fake-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        textwrap.dedent(
            """
            [rhc_testbed.models]
            ep_damped_mass = tests.test_plugins:damped_mass
            [rhc_testbed.plants]
            ep_damped_ode = tests.test_plugins:PLANT
            [rhc_testbed.disturbances]
            ep_push = tests.test_plugins:make_push
            [rhc_testbed.controllers]
            ep_hold_lqr = tests.test_plugins:make_ep_hold_lqr
            """
        )
    )


@pytest.fixture(params=["python", "entry_point"])
def route(request, clean, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """The plugin names of each kind, made available by one route."""
    if request.param == "python":
        for kind, name in NAMES.items():
            plugins.register(kind, name, FACTORIES[kind])
        plugins.register_controller("hold_lqr", make_hold_lqr)
        return {**NAMES, "controllers": "hold_lqr"}
    _fake_distribution(tmp_path / "site")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    return {kind: f"ep_{name}" for kind, name in {**NAMES, "controllers": "hold_lqr"}.items()}


# --------------------------------------------------------------------------------------------
# tests
# --------------------------------------------------------------------------------------------


def test_a_user_model_gives_the_riccati_terminal_ingredients(route: dict[str, str]) -> None:
    scenario = parse_scenario(_constant(route, 0.2))
    setup = build_setup(scenario)
    ing = setup.terminal
    a = np.array([[0.0, 1.0], [0.0, -DAMPING]])
    b = np.array([[0.0], [1.0]])
    q, r = np.eye(2), np.eye(1)
    s = solve_continuous_are(a, b, q, r)  # independent of rhc.terminal
    k = -np.linalg.solve(r, b.T @ s)
    np.testing.assert_allclose(ing.K, k, rtol=1e-9, atol=1e-12)
    a_k = a + b @ k
    p = solve_continuous_lyapunov((a_k + ing.kappa * np.eye(2)).T, -(q + k.T @ r @ k))
    np.testing.assert_allclose(ing.P, p, rtol=1e-9, atol=1e-12)
    assert 0 < ing.kappa < -max(np.linalg.eigvals(a_k).real)
    assert ing.alpha == np.inf  # linear, no input box
    lines = describe_setup(scenario)
    assert lines[0].startswith("model damped_mass (plugin): 2 states (p, v), 1 inputs (a), linear")
    assert any(line.strip().startswith("kappa = ") for line in lines)


def test_numpy_plant_and_plugin_disturbance_match_the_builtin_ones(route: dict[str, str]) -> None:
    mine = parse_scenario(_text(route["plants"], route["models"], route["disturbances"]))
    builtin = parse_scenario(_constant(route, 0.2))
    a, b = run_scenario(mine), run_scenario(builtin)
    assert a.failure is None and len(a.t) == len(b.t) == 201
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-12)  # numpy rhs vs CasADi model
    np.testing.assert_allclose(a.extra["g"][:, 1], 0.2, rtol=1e-12)  # the push, as measured
    assert parse_scenario(mine.resolved()) == mine  # plugin params round trip


def draggy_rhs(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A truth unlike the nominal model: quadratic drag ``0.3 v |v|`` instead of ``c v``."""
    return np.array([x[1], -0.3 * x[1] * abs(x[1]) + u[0]])


def test_numpy_plant_integrates_its_own_rhs_not_the_nominal_model(clean: None) -> None:
    from scipy.integrate import solve_ivp

    plugins.register_plant("draggy", plugins.OdePlantFactory(draggy_rhs))
    plant = plugins.lookup("plants", "draggy")(
        nominal=damped_mass(), disturbance=None, dt=0.01, substeps=4
    )
    plant.reset(np.array([0.5, 2.0]), np.random.default_rng(0))
    segment = plant.advance(lambda tau: np.array([0.3]), 100)
    ref = solve_ivp(
        lambda t, y: draggy_rhs(y, np.array([0.3])), (0.0, 1.0), [0.5, 2.0], rtol=1e-12, atol=1e-12
    )
    assert segment.failure is None and plant.time == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(plant.measure(), ref.y[:, -1], rtol=1e-9)  # RK4, h = 2.5 ms


def test_plugin_controller_runs_as_a_mode_and_matches_the_exact_discretisation(
    route: dict[str, str],
) -> None:
    name = route["controllers"]
    text = _constant(route, 0.0).replace('modes = ["ideal"]', f'modes = ["ideal", "{name}"]')
    scenario = parse_scenario(text)
    assert scenario.modes == ("ideal", name)
    expected = make_hold_lqr if name == "hold_lqr" else make_ep_hold_lqr
    assert plugins.lookup("controllers", name) is expected
    log = run_scenario(scenario, mode=name)  # the scenario's own plant, seed and runner
    assert log.mode == name and log.failure is None
    setup = build_setup(scenario)
    half = external.make_external(name, setup, 0.1, {"scale": 0.5})
    half_log = run_closed_loop(
        build_plant_for(scenario, setup.model),
        half,
        np.array(scenario.run.x0),
        scenario.run.duration,
        np.random.default_rng(0),
    )
    a = np.array([[0.0, 1.0], [0.0, -DAMPING]])
    b = np.array([[0.0], [1.0]])
    m = expm(np.block([[a, b], [np.zeros((1, 3))]]) * 0.1)  # zero-order hold over h
    ad, bd = m[:2, :2], m[:2, 2:]
    for scale, got in ((1.0, log), (0.5, half_log)):
        k = scale * np.asarray(setup.terminal.K)
        x = np.array(scenario.run.x0)
        for _ in range(20):
            x = (ad + bd @ k) @ x
        np.testing.assert_allclose(got.x[-1], x, rtol=1e-8, atol=1e-10)  # RK4 at dt = 0.01 s


def test_plugins_are_listed_without_importing_them(route: dict[str, str]) -> None:
    rows = plugins.describe_plugins()
    listed = {(kind, name) for kind, name, _ in rows}
    for kind, name in route.items():
        assert (kind, name) in listed
    sources = {name: source for _, name, source in rows}
    if "ep_push" in sources:
        assert sources["ep_push"] == "package rhc-fake-plugin 0.1: tests.test_plugins:make_push"
    else:
        assert sources["damped_mass"] == "python: tests.test_plugins.damped_mass"
        rhs = "tests.test_plugins.damped_mass_rhs"
        assert sources["damped_ode"] == f"python: OdePlantFactory({rhs})"


def test_list_plugins_on_the_command_line(tmp_path: Path) -> None:
    _fake_distribution(tmp_path / "site")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path / "site"), str(REPO)])}
    res = subprocess.run(
        [sys.executable, "-m", "harness", "list", "--plugins"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=SUBPROCESS_TIMEOUT,
    )
    assert res.returncode == 0, res.stderr
    for kind, name in (
        ("models", "ep_damped_mass"),
        ("plants", "ep_damped_ode"),
        ("disturbances", "ep_push"),
        ("controllers", "ep_hold_lqr"),
    ):
        assert any(line.split()[:2] == [kind, name] for line in res.stdout.splitlines()), kind


def test_show_prints_the_user_models_terminal_ingredients(tmp_path: Path) -> None:
    module = tmp_path / "user_models.py"
    module.write_text(
        textwrap.dedent(
            """
            import casadi as ca
            from rhc.models import NominalModel

            def pendulum(g_over_l=9.81):
                x = ca.SX.sym("x", 2)
                u = ca.SX.sym("u", 1)
                f = ca.Function("p", [x, u], [ca.vertcat(x[1], g_over_l * ca.sin(x[0]) + u[0])])
                return NominalModel("pendulum", f, ("th", "w"), ("tau",))
            """
        )
    )
    text = (
        _text("ode", "x", "constant")
        .replace('[model]\nname = "x"', '[model]\nfactory = "user_models:pendulum"')
        .replace("amp = 0.2", "value = [0.0, 0.0]")
        .replace('name = "lq_exact"', 'name = "transcription"')
        .replace("R = [1.0]", "R = [1.0]\nu_min = -20.0\nu_max = 20.0\nterminal_set = true")
    )
    (tmp_path / "pend_v1.toml").write_text(text)
    res = subprocess.run(
        [sys.executable, "-m", "harness", "show", "pend_v1.toml", "--plugin", str(module)],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=SUBPROCESS_TIMEOUT,
    )
    assert res.returncode == 0, res.stderr
    out = res.stdout
    assert "# model pendulum (factory 'user_models:pendulum'): 2 states (th, w)" in out
    assert "nonlinear" in out
    for label in ("K (1 x 2) =", "kappa = ", "P (2 x 2) =", "alpha = "):
        assert f"#   {label}" in out, label
    # K is the LQR gain of the linearisation A = [[0, 1], [9.81, 0]], B = [[0], [1]]
    a = np.array([[0.0, 1.0], [9.81, 0.0]])
    b = np.array([[0.0], [1.0]])
    k = -(b.T @ solve_continuous_are(a, b, np.eye(2), np.eye(1)))
    row = out.split("#   K (1 x 2) =\n")[1].splitlines()[0]
    shown = [float(v) for v in row.strip("# []").split()]
    np.testing.assert_allclose(shown, k[0], rtol=1e-5)  # printed with 6 significant digits


def test_a_plain_python_function_as_the_nominal_model_says_what_is_needed() -> None:
    with pytest.raises(TypeError, match="must be a casadi.Function"):
        NominalModel("numpy_model", damped_mass_rhs, ("p", "v"), ("a",))  # type: ignore[arg-type]


def test_registration_errors(clean: None) -> None:
    with pytest.raises(plugins.PluginError, match="built in"):
        plugins.register("models", "van_der_pol", damped_mass)
    with pytest.raises(plugins.PluginError, match="built in"):
        plugins.register_plant("ode", PLANT)
    with pytest.raises(plugins.PluginError, match="built in"):
        plugins.register_controller("ideal", make_hold_lqr)
    with pytest.raises(plugins.PluginError, match="unknown plugin kind 'solvers'"):
        plugins.register("solvers", "mine", damped_mass)
    with pytest.raises(plugins.PluginError, match="must be callable"):
        plugins.register_disturbance("push", 3)  # type: ignore[arg-type]
    plugins.register_disturbance("push", make_push)
    with pytest.raises(plugins.PluginError, match="already registered"):
        plugins.register_disturbance("push", Push)
    with pytest.raises(plugins.PluginError, match=r"does not fit g\(t, x, u\)|rhs\(x, u\)"):
        plugins.OdePlantFactory(lambda x: x)


def _exploding_plant(*, nominal, disturbance, dt):
    raise RuntimeError("no plant today")


def test_bad_plugin_parameters_and_results_are_one_line(clean: None) -> None:
    plugins.register("models", "damped_mass", damped_mass)
    plugins.register_disturbance("push", make_push)
    plugins.register_plant("damped_ode", PLANT)
    plugins.register("models", "not_a_model", lambda: "a string")
    plugins.register_disturbance("not_a_disturbance", lambda: 3.0)
    plugins.register_plant("not_a_plant", lambda *, nominal, disturbance, dt: "a string")
    plugins.register_plant("exploding_plant", _exploding_plant)
    good = _text("damped_ode", "damped_mass", "push")
    for text, field, message in (
        (good.replace("amp = 0.2", "ampl = 0.2"), "disturbance[0]", "ampl"),
        (good.replace("substeps = 2", "substep = 2"), "plant", "substep"),
        (good.replace('name = "damped_mass"', 'name = "not_a_model"'), "model", "returned str"),
        (
            good.replace('"push"', '"not_a_disturbance"').replace("amp = 0.2", ""),
            "disturbance[0]",
            "expected a Disturbance",
        ),
        (good.replace('"push"', '"puhs"'), "disturbance[0].kind", "did you mean 'push'"),
        (
            good.replace('"damped_ode"', '"not_a_plant"').replace("substeps = 2", ""),
            "plant",
            "returned str, which lacks reset, measure, advance",
        ),
        (
            good.replace('"damped_ode"', '"exploding_plant"').replace("substeps = 2", ""),
            "plant",
            "failed to build: RuntimeError: no plant today",
        ),
    ):
        with pytest.raises(ScenarioError, match=message) as info:
            parse_scenario(text)
        assert f": {field}" in str(info.value) and "\n" not in str(info.value), str(info.value)


def test_python_registrations_travel_to_workers(clean: None) -> None:
    plugins.register("models", "damped_mass", damped_mass)
    plugins.register_plant("damped_ode", PLANT)
    plugins.register_controller("hold_lqr", make_hold_lqr)
    plugins.allow("tests.test_trust")
    state = pickle.loads(pickle.dumps(plugins.snapshot()))  # what a spawned worker receives
    rhc.models.unregister_model("damped_mass")
    plugins.unregister("plants", "damped_ode")
    plugins.unregister("controllers", "hold_lqr")
    plugins._ALLOWED.clear()
    assert plugins.lookup("models", "damped_mass") is None
    plugins.restore(state)
    assert plugins.lookup("models", "damped_mass") is damped_mass
    assert plugins.lookup("plants", "damped_ode").rhs is damped_mass_rhs
    assert plugins.lookup("controllers", "hold_lqr") is make_hold_lqr
    assert plugins.is_allowed("tests.test_trust")


def test_the_cartpole_example_gives_scipys_riccati_terminal_weight(
    clean: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """examples/cartpole_plugin.py and cartpole_v1.toml as docs/your_own_system.md uses them."""
    from harness.experiment import build_model, build_ocp
    from harness.scenario import load_scenario

    monkeypatch.delitem(sys.modules, "cartpole_plugin", raising=False)  # registers on import
    module = plugins.load_plugin(str(REPO / "examples" / "cartpole_plugin.py"))
    scenario = load_scenario(REPO / "examples" / "cartpole_v1.toml")
    model = build_model(scenario)
    a_hand, b_hand = module.linearization()  # by hand, not by CasADi
    a, b = model.linearize_origin()
    np.testing.assert_allclose(a, a_hand, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b, b_hand, rtol=1e-12, atol=1e-12)
    _, ing = build_ocp(scenario, model)
    q, r = scenario.ocp.Q_array, scenario.ocp.R_array
    s = solve_continuous_are(a_hand, b_hand, q, r)
    k = -np.linalg.solve(r, b_hand.T @ s)
    np.testing.assert_allclose(ing.K, k, rtol=1e-8)
    a_k = a_hand + b_hand @ k
    p = solve_continuous_lyapunov((a_k + ing.kappa * np.eye(4)).T, -(q + k.T @ r @ k))
    np.testing.assert_allclose(ing.P, p, rtol=1e-8)
    assert 0 < ing.alpha <= ing.alpha_input  # nonlinear: Lemma 1 shrinks the input-box level
    # the plant's numpy truth is the model plus friction: without friction they agree
    rng = np.random.default_rng(3)
    for _ in range(20):
        x, u = rng.uniform(-1, 1, 4), rng.uniform(-5, 5, 1)
        with_friction = module.true_rhs(x, u)
        assert not np.allclose(with_friction, model.rhs(x, u))
        frictionless = module._accelerations(np, x, u[0], 1.0, 0.1, 0.5, 0.0, 0.0)
        np.testing.assert_allclose(model.rhs(x, u)[2:], frictionless, rtol=1e-12)


def test_show_refuses_what_run_refuses_with_the_same_line_and_a_hint(tmp_path: Path) -> None:
    """A model whose linearisation is not stabilisable: ``show`` fails as ``run`` does."""
    module = tmp_path / "stuck_models.py"
    module.write_text(
        textwrap.dedent(
            """
            import casadi as ca
            from rhc.models import NominalModel

            def stuck():
                x = ca.SX.sym("x", 2)
                u = ca.SX.sym("u", 1)
                # x1' = x1 is unstable and no input reaches it: no stabilising Riccati solution
                f = ca.Function("s", [x, u], [ca.vertcat(x[0] + 0.1 * x[0] ** 3, u[0])])
                return NominalModel("stuck", f, ("a", "b"), ("u",))
            """
        )
    )
    text = (
        _text("ode", "x", "constant")
        .replace('[model]\nname = "x"', '[model]\nfactory = "stuck_models:stuck"')
        .replace("amp = 0.2", "value = [0.0, 0.0]")
        .replace('name = "lq_exact"', 'name = "transcription"')
    )
    (tmp_path / "stuck_v1.toml").write_text(text)
    lines = {}
    for command in ("show", "run"):
        res = subprocess.run(
            [sys.executable, "-m", "harness", command, "stuck_v1.toml", "--plugin", str(module)],
            cwd=tmp_path,
            env={**os.environ, "PYTHONPATH": str(REPO)},
            capture_output=True,
            text=True,
            timeout=SUBPROCESS_TIMEOUT,
        )
        assert res.returncode == 2, (command, res.stdout, res.stderr)
        err = [line for line in res.stderr.splitlines() if "error" in line]
        assert len(err) == 1 and "Traceback" not in res.stderr, res.stderr
        lines[command] = err[0]
    assert lines["show"] == lines["run"]
    assert "stuck_v1.toml: ocp: rejected for this model:" in lines["show"]
    assert "(overridden)" not in lines["run"]
    assert "ocp.terminal = 'none' (or 'explicit' with P and alpha)" in lines["show"]


def test_entry_points_are_read_once_per_search_path(
    clean: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The installed metadata is scanned once per sys.path; a new path entry is scanned anew."""
    import importlib.metadata

    calls = []
    real = importlib.metadata.entry_points

    def counting(**kw):
        calls.append(kw)
        return real(**kw)

    monkeypatch.setattr(plugins, "_ENTRY_POINT_SCAN", {})
    monkeypatch.setattr(importlib.metadata, "entry_points", counting)
    for _ in range(3):
        plugins.names("plants")
    assert len(calls) == 1
    assert "ep_damped_ode" not in plugins.names("plants")
    _fake_distribution(tmp_path / "site")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    assert "ep_damped_ode" in plugins.names("plants")  # the new search path was scanned
    assert len(calls) == 2
