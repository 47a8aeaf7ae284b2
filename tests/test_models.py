"""Construction guards of the nominal models: the linear flag, names and the lq_exact refusal.

Each guard has its own test; the truth each test checks against is independent of the code
under test (finite differences for the second derivatives, a second solver for the solvers
the lq_exact refusal names).
"""

from __future__ import annotations

import re
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from rhc.models import (
    NominalModel,
    double_integrator_2d,
    dynamic_unicycle,
    nonlinearity,
    van_der_pol,
)
from rhc.ocp import OCP
from rhc.plan import SolveStatus
from rhc.solvers import SOLVERS, make_solver


def _fd_nonlinear_pairs(model: NominalModel, z0: np.ndarray, h: float = 1e-4) -> set[tuple]:
    """``(state i, variable j)`` with ``|d^2 f_i / dz_j dz_k| > 1e-6`` for some ``k`` at ``z0``,
    by central differences of ``f`` (``z = (x, u)``; error ``O(h^2)``, far below 1e-6 here)."""
    nx = model.nx
    n = z0.size

    def f(z: np.ndarray) -> np.ndarray:
        return model.rhs(z[:nx], z[nx:])

    eye = np.eye(n) * h
    pairs = set()
    for j in range(n):
        for k in range(n):
            d2 = (
                f(z0 + eye[j] + eye[k])
                - f(z0 + eye[j] - eye[k])
                - f(z0 - eye[j] + eye[k])
                + f(z0 - eye[j] - eye[k])
            ) / (4 * h * h)
            pairs |= {(i, j) for i in np.flatnonzero(np.abs(d2) > 1e-6)}
    return pairs


def _named_pairs(model: NominalModel, defect: str) -> set[tuple]:
    """The ``(state i, variable j)`` pairs a :func:`nonlinearity` description names."""
    names = [*model.state_names, *model.input_names]
    pairs = set()
    for state, variables in re.findall(r"(\w+)' depends nonlinearly on ([\w, ]+)", defect):
        i = model.state_names.index(state)
        pairs |= {(i, names.index(v)) for v in variables.split(", ")}
    return pairs


@pytest.mark.parametrize("make", [van_der_pol, dynamic_unicycle])
def test_a_nonlinear_model_flagged_linear_is_refused_naming_its_nonlinear_terms(make) -> None:
    model = make()
    flagged = rf"nominal model '{model.name}' is flagged is_linear=True"
    with pytest.raises(ValueError, match=flagged):
        replace(model, is_linear=True)
    defect = nonlinearity(model.f, model.state_names, model.input_names)
    assert defect is not None
    # The terms it names are exactly those with a nonzero second derivative (finite
    # differences at a generic point, where no second derivative vanishes by accident).
    z0 = np.random.default_rng(3).uniform(0.3, 1.2, model.nx + model.nu)
    assert _named_pairs(model, defect) == _fd_nonlinear_pairs(model, z0)
    # van der Pol: x2' = -x1 + (1 - x1^2) x2 + u has d2/dx1^2 = -2 x2 and d2/dx1dx2 = -2 x1.
    if model.name == "van_der_pol":
        assert defect == "f is not linear in (x, u): x2' depends nonlinearly on x1, x2"


def test_an_affine_or_piecewise_linear_model_is_not_linear() -> None:
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    affine = ca.Function("affine", [x, u], [ca.vertcat(x[1], u[0] + 0.5)])
    with pytest.raises(ValueError, match=r"f\(0, 0\) = \[0.0, 0.5\] is not zero"):
        NominalModel("affine", affine, ("p", "v"), ("a",), is_linear=True)
    # max(u, 0) has zero second derivative almost everywhere, but its Jacobian jumps.
    relu = ca.Function("relu", [x, u], [ca.vertcat(x[1], ca.fmax(u[0], 0.0))])
    with pytest.raises(ValueError, match=r"v' depends nonlinearly on a; build it with"):
        NominalModel("relu", relu, ("p", "v"), ("a",), is_linear=True)


def test_a_linear_model_passes_the_check_and_is_linear_at_random_points() -> None:
    model = double_integrator_2d()
    assert model.is_linear
    assert nonlinearity(model.f, model.state_names, model.input_names) is None
    # Independent truth: f(x, u) = A x + B u at random points with the origin's Jacobians.
    a, b = model.linearize_origin()
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, u = rng.normal(size=4) * 10, rng.normal(size=2) * 10
        np.testing.assert_array_equal(model.rhs(x, u), a @ x + b @ u)
    # Flagging a linear model nonlinear is admissible: it only selects the general code paths.
    assert not replace(model, is_linear=False).is_linear


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("state_names", ("x1", "x2", "x3"), r"state_names has 3 entries .* for 4 states"),
        ("input_names", ("u1",), r"input_names has 1 entries \('u1',\) for 2 inputs"),
        ("state_names", ("x1", "x1", "x3", "x4"), r"state_names must be distinct non-empty"),
        ("input_names", "u1u2", r"input_names must be a tuple of 2 strings"),
    ],
)
def test_state_and_input_names_are_checked_at_construction(field, value, match) -> None:
    with pytest.raises(ValueError, match=rf"nominal model 'double_integrator_2d': {match}"):
        replace(double_integrator_2d(), **{field: value})


def test_a_plain_python_function_is_refused_as_the_nominal_f() -> None:
    with pytest.raises(TypeError, match=r"f must be a casadi.Function f\(x, u\) -> xdot, got"):
        NominalModel("mine", lambda x, u: x, ("p", "v"), ("a",))


def _refusal(ocp: OCP) -> str:
    with pytest.raises(ValueError, match=r"^lq_exact needs a") as info:
        make_solver("lq_exact", ocp)
    return str(info.value)


def _named_solvers(message: str) -> list[str]:
    return message.split("solvers that take this OCP: ")[1].split(", ")


def test_lq_exact_refuses_a_nonlinear_model_naming_exactly_the_solvers_that_solve_it() -> None:
    ocp = OCP(model=van_der_pol(), horizon=3.0, Q=np.eye(2), R=np.eye(1), P=np.eye(2))
    message = _refusal(ocp)
    assert "x2' depends nonlinearly on x1, x2" in message
    named = _named_solvers(message)
    assert named == [
        "bspline_flat",
        "transcription",
        "tpbvp_shooting",
        "tpbvp_collocation",
        "nmpc",
        "advanced_step",
        "rti",
    ]
    x0 = np.array([0.5, -0.3])
    costs = {}
    for name in SOLVERS:
        if name == "lq_exact":
            continue
        if name not in named:  # then it must refuse the OCP itself
            with pytest.raises(ValueError):
                make_solver(name, ocp)
            continue
        plan = make_solver(name, ocp).solve(x0)
        # rti takes one SQP step from its cold start: a successful iterate, not an optimum
        expected = SolveStatus.ITERATE if name == "rti" else SolveStatus.OPTIMAL
        assert plan.status == expected, name
        costs[name] = plan.cost
    # Independent cross-check of what "takes it" means: the two indirect methods agree to
    # their integration tolerance, the direct ones to their discretisation error (N = 10
    # cubic splines, N = 50 piecewise-constant inputs: 1e-4 relative measured, 1e-3 allowed).
    ref = costs["tpbvp_shooting"]
    assert costs["tpbvp_collocation"] == pytest.approx(ref, rel=1e-8)
    assert costs["bspline_flat"] == pytest.approx(ref, rel=1e-3)
    assert costs["transcription"] == pytest.approx(ref, rel=1e-3)
    assert costs["nmpc"] == pytest.approx(ref, rel=1e-3)  # multiple shooting, 5.4e-4 measured
    # With an input box the indirect methods drop out of the list (and refuse it themselves).
    boxed = replace(ocp, u_lb=np.array([-1.0]), u_ub=np.array([1.0]))
    nonlinear_mpc = ["nmpc", "advanced_step", "rti"]
    assert _named_solvers(_refusal(boxed)) == ["bspline_flat", "transcription", *nonlinear_mpc]
    with pytest.raises(ValueError, match="unconstrained inputs only"):
        make_solver("tpbvp_shooting", boxed)


def test_lq_exact_on_an_unflagged_linear_model_says_so_and_omits_bspline_flat() -> None:
    # A user's linear model under a new name: bspline_flat knows no flat map for it.
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("mine", [x, u], [ca.vertcat(x[1], -x[0] + u[0])], ["x", "u"], ["xdot"])
    model = NominalModel("mine", f, ("p", "v"), ("a",))
    ocp = OCP(model=model, horizon=2.0, Q=np.eye(2), R=np.eye(1), P=np.eye(2))
    message = _refusal(ocp)
    assert "'mine' is linear in (x, u) but has is_linear=False" in message
    assert _named_solvers(message) == [
        "transcription",
        "tpbvp_shooting",
        "tpbvp_collocation",
        "nmpc",
        "advanced_step",
        "rti",
    ]
    with pytest.raises(ValueError, match="no flat parametrisation known for model 'mine'"):
        make_solver("bspline_flat", ocp)
    # With the flag set, lq_exact takes it and agrees with a named solver (the Riccati oracle
    # against shooting on the same TPBVP: both at 1e-10-level integration tolerances).
    flagged = replace(ocp, model=replace(model, is_linear=True))
    x0 = np.array([1.0, 0.5])
    exact = make_solver("lq_exact", flagged).solve(x0).cost
    assert make_solver("tpbvp_shooting", ocp).solve(x0).cost == pytest.approx(exact, rel=1e-7)
