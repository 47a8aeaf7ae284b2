"""From a validated scenario to closed-loop runs.

:func:`build_setup` turns a :class:`~harness.scenario.Scenario` into the nominal model,
the terminal ingredients, the OCP and the solver (built once). :func:`run_scenario`
runs one controller mode; :func:`compare_scenario` runs several on identical
disturbance realisations: every mode gets its own fresh plant and controller and a
fresh ``numpy.random.Generator`` from the same seed, so every random draw of the
plant and of the disturbances is the same in every mode.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from harness import controllers, plugins
from harness.metrics import tracking_summary
from harness.plants import build_plant
from harness.plants.base import Disturbance, Plant
from harness.plants.disturbances import DisturbanceSum, make_disturbance
from harness.runner import FailurePolicy, run_closed_loop
from harness.scenario import OCPSpec, Scenario, ScenarioError
from rhc import robustness, solvers
from rhc.controller import Controller, make_controller
from rhc.flat import FlatParams
from rhc.models import BUILTIN_MODELS, MODELS, NominalModel, make_model
from rhc.ocp import OCP, FlatDrive, Reference, differential_drive_rows
from rhc.references import lemniscate
from rhc.solvers.base import OCPSolver
from rhc.terminal import terminal_ingredients

ProgressCallback = Callable[[float, float], None]
"""``progress(t, duration)``: simulated time reached and total, both in s."""


@dataclass(frozen=True)
class Setup:
    """Everything a scenario builds once, shared by its modes.

    Attributes:
        scenario: The scenario it was built from.
        model: Nominal model the controller designs on.
        ocp: The optimal control problem (terminal weight filled in).
        solver: The OCP solver, built once (solvers keep no state between solves).
        terminal: ``rhc.terminal.TerminalIngredients`` when ``ocp.terminal = "lyapunov"``,
            else None.
    """

    scenario: Scenario
    model: NominalModel
    ocp: OCP
    solver: OCPSolver
    terminal: object | None = None


def build_model(scenario: Scenario) -> NominalModel:
    """The scenario's nominal model: a built-in or registered model by name, a model plugin
    (:mod:`harness.plugins`), or ``[model] factory`` (an allowed plugin module's function)."""
    spec = scenario.model
    params = dict(spec.params)
    if spec.factory is not None:
        what = "model factory"
        return plugins.resolve_target(spec.factory, what, plugins.GROUPS["models"])(**params)
    if spec.name not in MODELS:
        factory = plugins.lookup("models", spec.name)
        if factory is not None:
            return factory(**params)
    return make_model(spec.name, **params)


def build_ocp(scenario: Scenario, model: NominalModel) -> tuple[OCP, object | None]:
    """The OCP of a scenario and, for ``terminal = "lyapunov"``, its terminal ingredients.

    ``lyapunov``: ``P`` and (with ``terminal_set``) ``alpha`` from
    ``rhc.terminal.terminal_ingredients``; ``explicit``: the file's ``P`` / ``alpha``;
    ``none``: ``P = 0`` and no terminal set.
    """
    spec = scenario.ocp
    q, r = spec.Q_array, spec.R_array
    ingredients = None
    alpha: float | None = None
    if spec.terminal == "lyapunov":
        ingredients = terminal_ingredients(
            model, q, r, u_lb=spec.u_lb, u_ub=spec.u_ub, kappa=spec.kappa
        )
        p = np.asarray(ingredients.P, dtype=float)
        if spec.terminal_set:
            alpha = float(ingredients.alpha)
    elif spec.terminal == "explicit":
        p = spec.P_array
        if spec.terminal_set:
            alpha = spec.alpha
    else:
        p = np.zeros((model.nx, model.nx))
    if alpha is not None and not np.isfinite(alpha):
        alpha = None  # the whole space: no constraint to impose
    ocp = OCP(
        model=model,
        horizon=spec.horizon,
        Q=q,
        R=r,
        P=p,
        u_lb=spec.u_lb,
        u_ub=spec.u_ub,
        terminal_alpha=alpha,
        flat_drive=_flat_drive(scenario, model),
        **_nonlinear_parts(spec, model),
    )
    return ocp, ingredients


def _drives_flat(model: NominalModel) -> bool:
    """Whether ``[ocp.wheels]`` on ``model`` goes through the flat map (the double integrator
    of a rover's off-axis point) rather than being linear rows (the dynamic unicycle)."""
    return (model.nx, model.nu) == (4, 2)


def _flat_drive(scenario: Scenario, model: NominalModel) -> FlatDrive | None:
    """``[ocp.wheels]`` on the double integrator: the rover plant's nominal flat map (``M``,
    ``J``, ``La`` as its input path uses them) and wheel geometry with the file's limits
    (``rhc.ocp.FlatDrive``); None without ``[ocp.wheels]`` or on another model."""
    w = scenario.ocp.wheels
    if w is None or not _drives_flat(model):
        return None
    for key in ("radius", "half_track"):
        if getattr(w, key) is not None:
            raise ScenarioError(
                f"{scenario.source}: ocp.wheels.{key}: given for model {model.name!r}, whose "
                "wheel geometry is the rover plant's; expected only torque_limit (and "
                "speed_limit)"
            )
    plant = build_plant_for(scenario, model)
    flat, const = getattr(plant, "flat", None), getattr(plant, "constants", None)
    if not isinstance(flat, FlatParams) or const is None:
        raise ScenarioError(
            f"{scenario.source}: ocp.wheels: on model {model.name!r} it needs a rover plant "
            f"whose input path is the flat map (plant.kind = 'mujoco_rover'); plant "
            f"{scenario.plant.kind!r} has none"
        )
    return FlatDrive(flat, const.wheel_radius, const.half_track, w.torque_limit, w.speed_limit)


def _nonlinear_parts(spec: OCPSpec, model: NominalModel) -> dict:
    """``G``, ``g`` of ``[ocp.wheels]`` and the ``reference`` of ``[ocp.reference]`` (the
    lemniscate with the model's ``M``, ``J``); empty when the file has neither."""
    out: dict = {}
    if spec.wheels is not None and not _drives_flat(model):
        w = spec.wheels
        for key in ("radius", "half_track"):
            if getattr(w, key) is None:
                raise ValueError(
                    f"ocp.wheels.{key}: missing; expected a number > 0 (m) for the wheel rows "
                    f"of model {model.name!r}"
                )
        out["G"], out["g"] = differential_drive_rows(
            w.radius, w.half_track, w.torque_limit, w.speed_limit
        )
    if spec.reference is not None:
        ref = spec.reference
        mass, inertia = model.params.get("M"), model.params.get("J")
        if mass is None or inertia is None:
            raise ValueError(
                f"[ocp.reference] needs a model with params M and J, not {model.name!r}"
            )
        out["reference"] = lemniscate(ref.half_width, ref.period, mass, inertia, ref.center)
    return out


TRACKING_MODELS = ("dynamic_unicycle",)
"""Nominal models whose first three states are a pose ``[x, y, th]`` (m, m, rad): a scenario
on one of them is measured by the tracking metrics (:func:`tracking_run_metrics`)."""


def is_tracking(scenario: Scenario) -> bool:
    """Whether the scenario's runs are measured by the tracking metrics: its nominal model is
    one of :data:`TRACKING_MODELS` (named, not a factory)."""
    return scenario.model.factory is None and scenario.model.name in TRACKING_MODELS


def tracking_run_metrics(
    scenario: Scenario, log, ocp: OCP | None = None
) -> dict[str, float] | None:
    """``harness.metrics.tracking_summary`` of one run of a tracking scenario, else None.

    The reference is ``[ocp.reference]`` (``OCP.reference``) or, without one, the origin
    pose; the weights are the OCP's ``Q``, ``R``; the torque-saturation limit is the plant's
    ``torque_limit`` (N m per wheel), else ``[ocp.wheels] torque_limit``.

    Args:
        scenario: The scenario of the run.
        log: ``harness.runner.RunLog``.
        ocp: The scenario's OCP when the caller has it (else built by :func:`build_ocp`).
    """
    if not is_tracking(scenario):
        return None
    reference = scenario_reference(scenario) if ocp is None else ocp.reference
    limit = getattr(scenario.plant.params, "torque_limit", None)
    if limit is None and scenario.ocp.wheels is not None:
        limit = scenario.ocp.wheels.torque_limit
    q, r = scenario.ocp.Q_array, scenario.ocp.R_array
    return tracking_summary(log, reference, q, r, limit)


def tracking_words(scenario: Scenario) -> str | None:
    """What a tracking scenario's runs are measured against, in words (None otherwise)."""
    if not is_tracking(scenario):
        return None
    ref = scenario.ocp.reference
    if ref is None:
        return "the origin pose (x = y = 0 m, heading 0 rad)"
    return (
        f"the reference {ref.kind} of [ocp.reference] ({2 * ref.half_width:g} m x "
        f"{ref.half_width:g} m, one loop in {ref.period:g} s)"
    )


def scenario_reference(scenario: Scenario) -> Reference | None:
    """``[ocp.reference]`` as the OCP gets it (``rhc.ocp.Reference``), or None without one."""
    if scenario.ocp.reference is None:
        return None
    return _nonlinear_parts(scenario.ocp, build_model(scenario))["reference"]


def reference_poses(scenario: Scenario, t: Sequence[float] | np.ndarray) -> np.ndarray | None:
    """The reference pose ``[x_r, y_r, th_r]`` (m, m, rad) ``(n, 3)`` at the times ``t``
    ``(n,)`` in s of a tracking scenario (:func:`is_tracking`): along ``[ocp.reference]``,
    or the origin pose without one; None for any other scenario."""
    if not is_tracking(scenario):
        return None
    times = np.asarray(t, dtype=float).reshape(-1)
    reference = scenario_reference(scenario)
    if reference is None:
        return np.zeros((len(times), 3))
    return np.array([np.asarray(reference.at(ti)[0], dtype=float)[:3] for ti in times])


def describe_setup(scenario: Scenario) -> list[str]:
    """Plain-text lines on the resolved nominal model and the terminal ingredients it gives.

    The model line names where it comes from, its states, inputs and whether it is linear;
    the scenario is built as a run builds it (:func:`build_setup`: the same checks and errors);
    with ``ocp.terminal = "lyapunov"`` the lines give ``K`` ``(nu, nx)``, ``kappa`` (1/s, with
    ``kappa_max``), ``P`` ``(nx, nx)`` and ``alpha`` (with the input box's level and the
    method) as :func:`build_ocp` computes them (what ``rhc-harness show`` prints).
    """
    spec = scenario.model
    model = build_model(scenario)
    if spec.factory is not None:
        source = f"factory {spec.factory!r}"
    else:
        source = "built in" if spec.name in BUILTIN_MODELS else "plugin"
    lines = [
        f"model {model.name} ({source}): {model.nx} states ({', '.join(model.state_names)}), "
        f"{model.nu} inputs ({', '.join(model.input_names)}), "
        f"{'linear' if model.is_linear else 'nonlinear'}"
    ]
    ing = build_setup(scenario).terminal  # what a run builds: the same checks, the same errors
    if ing is None:
        kind = scenario.ocp.terminal
        lines.append(f"terminal ingredients: not computed (ocp.terminal = {kind!r})")
        return lines
    lines.append("terminal ingredients (rhc.terminal, quasi-infinite horizon):")
    lines += _matrix_lines(f"K ({model.nu} x {model.nx})", np.asarray(ing.K))
    lines.append(f"  kappa = {ing.kappa:.6g} 1/s (kappa_max = {ing.kappa_max:.6g} 1/s)")
    lines += _matrix_lines(f"P ({model.nx} x {model.nx})", np.asarray(ing.P))
    lines.append(
        f"  alpha = {ing.alpha:.6g} (input box alone: {ing.alpha_input:.6g}; {ing.alpha_method})"
    )
    return lines


def _matrix_lines(label: str, a: np.ndarray) -> list[str]:
    rows = [" ".join(f"{v:12.6g}" for v in row) for row in np.atleast_2d(a)]
    return [f"  {label} =", *(f"    [{row} ]" for row in rows)]


def build_setup(scenario: Scenario) -> Setup:
    """Model, OCP (with terminal ingredients) and solver of a scenario.

    Raises:
        ScenarioError: the OCP or the solver rejects the scenario's combination (e.g. an
            input box with the unconstrained ``lq_exact`` solver).
    """
    model = build_model(scenario)
    try:
        ocp, ingredients = build_ocp(scenario, model)
    except ScenarioError:  # already names the file and the field
        raise
    except ValueError as err:
        hint = (
            "; ocp.terminal = 'none' (or 'explicit' with P and alpha) skips the quasi-infinite "
            "terminal ingredients"
            if scenario.ocp.terminal == "lyapunov"
            else ""
        )
        raise ScenarioError(
            f"{scenario.source}: ocp: rejected for this model: {err}{hint}"
        ) from None
    try:
        solver = solvers.make_solver(scenario.solver.name, ocp, scenario.solver.settings)
    except ValueError as err:
        raise ScenarioError(
            f"{scenario.source}: solver: {scenario.solver.name!r} rejects this OCP: {err}"
        ) from None
    return Setup(scenario=scenario, model=model, ocp=ocp, solver=solver, terminal=ingredients)


def build_disturbance(scenario: Scenario) -> Disturbance | None:
    """The scenario's disturbances as one Disturbance (a sum when several), or None."""
    if not scenario.disturbances:
        return None
    parts = [make_disturbance(d.kind, d.params) for d in scenario.disturbances]
    if len(parts) == 1:
        return parts[0]
    return DisturbanceSum(parts)


def build_plant_for(scenario: Scenario, model: NominalModel) -> Plant:
    """A fresh plant (with fresh disturbance objects) for one run."""
    return build_plant(
        scenario.plant.kind, scenario.plant.params, model, build_disturbance(scenario)
    )


def _check_mode(mode: str, scenario: Scenario | None = None) -> None:
    """``mode`` is a thesis mode or a registered external one whose packages are installed.

    Raises:
        ValueError: unknown mode.
        ScenarioError: an external mode's package is missing (named with the scenario file).
    """
    if mode not in controllers.known_modes():
        raise ValueError(
            f"unknown controller mode {mode!r}; known modes: {', '.join(controllers.known_modes())}"
        )
    entry = controllers.CONTROLLERS.get(mode)
    reason = None if entry is None else entry.missing()
    if reason is not None:
        where = "<scenario>" if scenario is None else scenario.source
        raise ScenarioError(f"{where}: controller.modes: mode {mode!r} {reason}")


def build_controller(setup: Setup, mode: str) -> Controller:
    """A fresh controller of ``mode`` for one run: a thesis mode around ``setup.solver``
    (:func:`rhc.controller.make_controller`), or an external mode from the table of
    :mod:`harness.controllers` with the scenario's ``[controller.<mode>]`` fields."""
    spec = setup.scenario.controller
    if controllers.is_external(mode):
        try:
            return controllers.make_external(mode, setup, spec.period, spec.params(mode))
        except (ValueError, TypeError) as err:  # the controller refuses this scenario
            raise ScenarioError(f"{setup.scenario.source}: controller.{mode}: {err}") from None
    return make_controller(spec.settings(mode), setup.solver, setup.scenario.estimator)


def run_mode(
    setup: Setup,
    mode: str,
    seed: int,
    progress: ProgressCallback | None = None,
    *,
    controller: Controller | None = None,
):
    """One closed-loop run of ``mode`` with a fresh plant, controller and Generator(seed).

    ``controller``: a controller of ``mode`` built by :func:`build_controller` for this run
    (it is reset at the start), else one is built here.

    The run is marked failed by ``harness.runner.FailurePolicy`` with the OCP's horizon as
    the plan horizon (the failure policy of ``docs/architecture.md``).

    Returns:
        ``harness.runner.RunLog``.
    """
    scenario = setup.scenario
    _check_mode(mode, scenario)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    plant = build_plant_for(scenario, setup.model)
    controller = build_controller(setup, mode) if controller is None else controller
    rng = np.random.default_rng(int(seed))
    return run_closed_loop(
        plant,
        controller,
        np.array(scenario.run.x0, dtype=float),
        scenario.run.duration,
        rng,
        progress=progress,
        state_names=setup.model.state_names,
        input_names=setup.model.input_names,
        failure_policy=FailurePolicy(plan_horizon=float(setup.ocp.horizon)),
    )


def run_scenario(
    scenario: Scenario,
    mode: str | None = None,
    seed: int | None = None,
    progress: ProgressCallback | None = None,
):
    """Run one mode (default: the scenario's first) with one seed (default: its first).

    Returns:
        ``harness.runner.RunLog``.
    """
    mode = scenario.modes[0] if mode is None else mode
    seed = scenario.seed if seed is None else seed
    return run_mode(build_setup(scenario), mode, seed, progress)


def compare_scenario(
    scenario: Scenario,
    modes: Sequence[str] | None = None,
    seed: int | None = None,
    progress: Callable[[str], ProgressCallback | None] | None = None,
) -> dict:
    """Run several modes on identical disturbance realisations.

    Args:
        scenario: The scenario.
        modes: Modes to run (default: the scenario's ``controller.modes``).
        seed: Seed of every mode's Generator (default: the scenario's first seed).
        progress: Optional factory ``progress(mode) -> callback`` for per-mode progress.

    Returns:
        ``{mode: RunLog}`` in the order of ``modes``.
    """
    modes = tuple(scenario.modes if modes is None else modes)
    if not modes:
        raise ValueError("compare_scenario needs at least one mode")
    if len(set(modes)) != len(modes):
        raise ValueError(f"modes must be distinct, got {list(modes)}")
    for mode in modes:
        _check_mode(mode, scenario)
    seed = scenario.seed if seed is None else seed
    setup = build_setup(scenario)
    # external controllers are built first: one refusing the scenario stops before any run
    built = {mode: build_controller(setup, mode) for mode in modes if controllers.is_external(mode)}
    return {
        mode: run_mode(
            setup,
            mode,
            seed,
            None if progress is None else progress(mode),
            controller=built.get(mode),
        )
        for mode in modes
    }


def robustness_certificate(setup: Setup, seed: int | None = None):
    """The chapter-3 certificate of a scenario with a ``[robustness]`` table, else None.

    ``K_J`` is the largest sampled ``|grad J*_T| = |lambda(0)|`` over ``robustness.n_samples``
    points of the ball ``|x| <= robustness.region_radius`` (half on its boundary), drawn from
    ``Generator(seed)``; ``d`` is the control period ``h``; ``A, B`` are the nominal model's
    Jacobians at the origin (exact for a linear model).

    Returns:
        ``rhc.robustness.Certificate`` (its ``r`` is the radius of ``B_r``) or None.

    Raises:
        ScenarioError: the scenario's OCP has no input box (the certificate needs one).
    """
    scenario = setup.scenario
    spec = scenario.robustness
    if spec is None:
        return None
    if not setup.ocp.has_input_bounds:
        raise ScenarioError(
            f"{scenario.source}: robustness: the certificate needs an input box "
            "(ocp.u_min / ocp.u_max)"
        )
    seed = scenario.seed if seed is None else seed
    rng = np.random.default_rng(int(seed))
    k_j = robustness.lipschitz_sampled(
        setup.solver.solve,
        setup.model.nx,
        spec.region_radius,
        rng,
        n_samples=spec.n_samples,
    )
    a, b = setup.model.linearize_origin()
    return robustness.certificate(
        setup.ocp.Q,
        a,
        b,
        scenario.controller.period,
        k_j.K_J,
        spec.b,
        (setup.ocp.lower_bound(), setup.ocp.upper_bound()),
    )


LIPSCHITZ_KINDS = ("lq_exact", "sampled")
"""How :func:`lipschitz_estimates` obtains ``K_J`` on each region: the closed form of the
unconstrained LQ value function ``J* = x'Pi x`` (``2 |Pi|_2 rho``; exact for the problem
without the input box), and the largest sampled ``|lambda(0)|`` of the scenario's own
(constrained) solver (a lower estimate of the supremum)."""


def lipschitz_estimates(setup: Setup, seed: int | None = None) -> list:
    """``K_J`` on every region of ``robustness.all_radii`` by each of :data:`LIPSCHITZ_KINDS`.

    ``lq_exact`` needs a linear nominal model (its Jacobians at the origin are used);
    ``sampled`` draws ``robustness.n_samples`` points per region (half on the boundary)
    from a fresh ``Generator(seed)`` per region, so a region's estimate does not depend on
    which other regions are listed.

    Returns:
        ``rhc.robustness.LipschitzEstimate`` list, sorted by radius, ``lq_exact`` first.
    """
    scenario = setup.scenario
    spec = scenario.robustness
    if spec is None:
        return []
    seed = scenario.seed if seed is None else seed
    a, b = setup.model.linearize_origin()
    pi = robustness.lq_value_matrix(a, b, setup.ocp.Q, setup.ocp.R, setup.ocp.P, setup.ocp.horizon)
    out = []
    for rho in spec.all_radii:
        out.append(robustness.lipschitz_lq(pi, rho))
        out.append(
            robustness.lipschitz_sampled(
                setup.solver.solve,
                setup.model.nx,
                rho,
                np.random.default_rng(int(seed)),
                n_samples=spec.n_samples,
            )
        )
    return out


def certificate_report_for(setup: Setup, log, estimates: Sequence | None = None, seed=None):
    """The chapter-3 certificate report of one run, for every ``K_J`` estimate.

    Args:
        setup: From :func:`build_setup` (needs ``[robustness]`` and an input box).
        log: ``harness.runner.RunLog`` whose trajectory is checked against each ``B_r``.
        estimates: From :func:`lipschitz_estimates` (computed when None).
        seed: Seed of the ``K_J`` samples when ``estimates`` is None.

    Returns:
        ``harness.certificate.CertificateReport`` or None without ``[robustness]``.
    """
    from harness.certificate import certificate_report

    scenario = setup.scenario
    if scenario.robustness is None:
        return None
    if not setup.ocp.has_input_bounds:
        raise ScenarioError(
            f"{scenario.source}: robustness: the certificate needs an input box "
            "(ocp.u_min / ocp.u_max)"
        )
    estimates = lipschitz_estimates(setup, seed) if estimates is None else list(estimates)
    a, b = setup.model.linearize_origin()
    return certificate_report(
        log.t,
        log.x,
        Q=setup.ocp.Q,
        A=a,
        B=b,
        d=scenario.controller.period,
        b=scenario.robustness.b,
        u_lb=setup.ocp.lower_bound(),
        u_ub=setup.ocp.upper_bound(),
        region_radii=[e.radius for e in estimates],
        lipschitz=[e.K_J for e in estimates],
        methods=["sampled" if e.method == "costate" else e.method for e in estimates],
        title=f"{scenario.name} ({log.mode})",
    )
