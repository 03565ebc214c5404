"""The fit's L-BFGS (torch_gpdm.lbfgs) on problems with known minimisers, its matrix-form two-loop
recursion against the loop of Nocedal & Wright's Algorithm 7.4, and its reason to exist (no
``torch._dynamo`` import)."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest
import torch

from torch_gpdm.lbfgs import LBFGS, GuardedClosure


def _closure(params, function):
    def closure():
        for p in params:
            p.grad = None
        value = function(*params)
        value.backward()
        return value.detach()

    return closure


def _rosenbrock(x):
    return (100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2).sum()


@pytest.mark.parametrize("n", [2, 10])
def test_rosenbrock_reaches_its_known_minimum(n):
    """The minimum of Rosenbrock's function is 0 at (1, ..., 1), from the classic start (-1.2, 1, ...)."""
    x = torch.tensor([-1.2, 1.0] * (n // 2), dtype=torch.float64, requires_grad=True)
    optimiser = LBFGS([x], max_iter=20)
    closure = _closure([x], _rosenbrock)
    for _ in range(30):
        optimiser.step(closure)
    torch.testing.assert_close(x.detach(), torch.ones(n, dtype=torch.float64), rtol=0, atol=1e-6)


def test_quadratic_minimiser_over_several_tensors():
    """0.5 z'Az - b'z over z = (a (2, 3), c (4,)): the minimiser is A^-1 b, the minimum -b'A^-1 b / 2."""
    generator = torch.Generator().manual_seed(0)
    basis = torch.randn(10, 10, dtype=torch.float64, generator=generator)
    matrix = basis @ basis.T + 0.5 * torch.eye(10, dtype=torch.float64)
    vector = torch.randn(10, dtype=torch.float64, generator=generator)
    a = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    c = torch.zeros(4, dtype=torch.float64, requires_grad=True)

    def quadratic(a, c):
        z = torch.cat([a.reshape(-1), c])
        return 0.5 * z @ matrix @ z - vector @ z

    optimiser = LBFGS([a, c], max_iter=20, history_size=20)
    for _ in range(5):
        optimiser.step(_closure([a, c], quadratic))
    expected = torch.linalg.solve(matrix, vector)
    # it stops when a step changes the value by < 1e-12: x is then within ~sqrt(1e-12 / lambda_min)
    torch.testing.assert_close(torch.cat([a.detach().reshape(-1), c.detach()]), expected, rtol=0, atol=1e-5)
    assert float(quadratic(a, c)) == pytest.approx(float(-0.5 * vector @ expected), rel=1e-11)


def test_matrix_two_loop_equals_the_loop():
    generator = torch.Generator().manual_seed(1)
    optimiser = LBFGS([torch.zeros(30, dtype=torch.float64)], history_size=5)
    for _ in range(8):  # more pairs than the history keeps
        step = torch.randn(30, dtype=torch.float64, generator=generator)
        optimiser._remember(step, step + 0.3 * torch.randn(30, dtype=torch.float64, generator=generator))
    grad = torch.randn(30, dtype=torch.float64, generator=generator)
    q, alphas = -grad.clone(), []
    for s, y, rho in zip(reversed(optimiser._steps_s), reversed(optimiser._steps_y), reversed(optimiser._rho)):
        alphas.append(rho * float(s @ q))
        q -= alphas[-1] * y
    q *= optimiser._gamma
    for s, y, rho, alpha in zip(optimiser._steps_s, optimiser._steps_y, optimiser._rho, reversed(alphas)):
        q += (alpha - rho * float(y @ q)) * s
    assert len(optimiser._steps_s) == 5
    torch.testing.assert_close(optimiser._direction(grad), q, rtol=1e-12, atol=1e-12)


def test_penalty_region_is_backed_out_of():
    """Beyond |x| > 2 the closure answers as a failed fit evaluation does (a huge value, zero
    gradient): the line search shrinks the step and the minimum at x = 1.9 is still found."""
    x = torch.tensor([0.0], dtype=torch.float64, requires_grad=True)

    def closure():
        if float(x.detach().abs().max()) > 2.0:
            x.grad = torch.zeros_like(x)
            return torch.tensor(1e6, dtype=torch.float64)
        x.grad = None
        value = ((x - 1.9) ** 2).sum() * 1e-3
        value.backward()
        return value.detach()

    optimiser = LBFGS([x], max_iter=30)
    for _ in range(5):
        optimiser.step(closure)
    assert float(x.detach()) == pytest.approx(1.9, abs=1e-6)


def test_does_not_import_dynamo():
    """torch.optim's optimisers import torch._dynamo on first use (1.2 s); this one does not."""
    code = ("import sys, torch\nfrom torch_gpdm.lbfgs import LBFGS\n"
            "x = torch.zeros(3, dtype=torch.float64, requires_grad=True)\n"
            "def closure():\n    x.grad = 2 * (x.detach() - 1)\n    return ((x.detach() - 1) ** 2).sum()\n"
            "LBFGS([x]).step(closure)\nprint('torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_needs_a_parameter():
    with pytest.raises(ValueError, match="at least one parameter"):
        LBFGS([])


def test_a_misleading_history_falls_back_to_steepest_descent():
    """The stored pairs claim almost no curvature along ``b``, where the function is flat beyond a
    clamp (slope -1 from inside, none outside): the quasi-Newton step goes almost all into ``b`` and
    finds no decrease; the step then forgets the pairs and still descends along the gradient."""
    z = torch.zeros(4, dtype=torch.float64, requires_grad=True)  # z[:3] = x, z[3] = b, starting on b's edge

    def function(z):
        return ((z[:3] - 1.0) ** 2).sum() - torch.clamp(z[3], max=0.0)

    optimiser = LBFGS([z], max_iter=1)
    along_b = torch.tensor([0.0, 0.0, 0.0, 1e6], dtype=torch.float64)
    optimiser._remember(along_b, along_b * 1e-9)  # "b is nearly flat: take huge steps there"
    along_x = torch.tensor([1e-6, 0.0, 0.0, 0.0], dtype=torch.float64)
    optimiser._remember(along_x, along_x * 1e6)  # "x is very stiff": a tiny scale for the rest
    start = float(function(z))
    optimiser.step(_closure([z], function))
    assert float(function(z)) < start - 0.5


def test_value_is_the_objective_where_a_step_leaves_the_parameters():
    x = torch.tensor([-1.2, 1.0], dtype=torch.float64, requires_grad=True)
    optimiser = LBFGS([x], max_iter=7)
    assert optimiser.value is None
    closure = _closure([x], _rosenbrock)
    for _ in range(3):
        first = optimiser.step(closure)
        assert optimiser.value <= first
        assert optimiser.value == float(_rosenbrock(x.detach()))


def test_guarded_closure_turns_a_numerical_failure_into_inf():
    x = torch.tensor([1.0, -2.0], dtype=torch.float64, requires_grad=True)
    failing = {"now": False}

    def evaluate():
        if failing["now"]:
            torch.linalg.cholesky(-torch.eye(2, dtype=torch.float64))  # not positive definite
        return (x ** 2).sum()

    closure = GuardedClosure(evaluate, [x])
    assert closure() == 5.0
    assert x.grad.tolist() == [2.0, -4.0]
    failing["now"] = True
    assert closure() == math.inf and x.grad is None
    nan_closure = GuardedClosure(lambda: (x * float("nan")).sum(), [x])
    assert nan_closure() == math.inf and x.grad is None
    assert (closure.calls, closure.failures, nan_closure.failures) == (2, 1, 1)
