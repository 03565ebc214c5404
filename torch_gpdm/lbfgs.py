"""L-BFGS with a strong-Wolfe line search, on a list of tensors, outside ``torch.optim``.

Why not ``torch.optim.LBFGS``: its first construction in a process imports ``torch._dynamo``
(every ``torch.optim.Optimizer`` wraps ``add_param_group`` in a lazy dynamo guard), 1.2 s here:
as long as the whole 130-frame reference fit. This one is the textbook method (Nocedal & Wright,
*Numerical Optimization*, 2nd ed.: Algorithm 7.4's two-loop recursion, Algorithms 3.5-3.6's line
search with cubic interpolation) and keeps its state across :meth:`LBFGS.step` calls, as a fit's
rounds need.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence

import torch

__all__ = ["LBFGS", "GuardedClosure"]

#: sufficient decrease and curvature constants of the strong Wolfe conditions
ARMIJO, CURVATURE = 1e-4, 0.9
#: at most this many function evaluations per line search
MAX_LINE_SEARCH = 25


def _cubic_minimiser(x1, f1, g1, x2, f2, g2, low, high) -> float:
    """Minimiser in ``[low, high]`` of the cubic through ``(x, f, f')`` at ``x1`` and ``x2``
    (Nocedal & Wright eq. 3.59); the interval's midpoint when the cubic has no minimum there."""
    d1 = g1 + g2 - 3.0 * (f1 - f2) / (x1 - x2)
    square = d1 * d1 - g1 * g2
    if square < 0 or not math.isfinite(square):
        return 0.5 * (low + high)
    d2 = math.copysign(math.sqrt(square), x2 - x1)
    denominator = g2 - g1 + 2.0 * d2
    if denominator == 0:
        return 0.5 * (low + high)
    point = x2 - (x2 - x1) * (g2 + d2 - d1) / denominator
    return min(max(point, low), high) if math.isfinite(point) else 0.5 * (low + high)


class GuardedClosure:
    """A closure for :meth:`LBFGS.step` from ``evaluate() -> scalar tensor`` over ``params``: it clears
    their gradients, backpropagates and returns the value as a float. A numerical failure (one of
    ``errors`` raised, or a non-finite value) returns inf with no gradients, so that the line search
    backs off; warnings (jitter in a trial step) are silenced. Counts ``calls`` and ``failures``."""

    def __init__(self, evaluate: Callable[[], torch.Tensor], params: Sequence[torch.Tensor], *,
                 errors: tuple[type[BaseException], ...] = (torch.linalg.LinAlgError,)):
        self.evaluate, self.params, self.errors = evaluate, list(params), errors
        self.calls = self.failures = 0

    def __call__(self) -> float:
        self.calls += 1
        for p in self.params:
            p.grad = None
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                value = self.evaluate()
            value.backward()
            number = float(value.detach())
            if math.isfinite(number):
                return number
        except self.errors:
            pass
        self.failures += 1
        for p in self.params:
            p.grad = None  # read as zeros by the optimiser
        return math.inf


class LBFGS:
    """Minimise ``closure()`` over ``params`` (a few tensors, updated in place).

    ``closure()`` must set every parameter's ``.grad`` and return the objective (a scalar tensor or
    float). Each :meth:`step` evaluates it once at the current point, then runs up to ``max_iter``
    iterations (at most ``1.25 max_iter`` evaluations); the curvature history carries over from
    one step to the next.
    """

    def __init__(self, params: Sequence[torch.Tensor], *, max_iter: int = 20, history_size: int = 20,
                 tolerance_grad: float = 1e-9, tolerance_change: float = 1e-12):
        self.params = list(params)
        if not self.params:
            raise ValueError("LBFGS needs at least one parameter")
        self.max_iter, self.history_size = max_iter, history_size
        self.tolerance_grad, self.tolerance_change = tolerance_grad, tolerance_change
        self.max_evaluations = max_iter * 5 // 4
        self._steps_s: list[torch.Tensor] = []  # s_k = x_{k+1} - x_k
        self._steps_y: list[torch.Tensor] = []  # y_k = g_{k+1} - g_k
        self._rho: list[float] = []
        self._gamma = 1.0  # initial inverse-Hessian scale s'y / y'y
        self._last_step: torch.Tensor | None = None
        self._last_grad: torch.Tensor | None = None
        self._params_at: float | None = None  # the step length the line search last set the parameters to
        self._eye: torch.Tensor | None = None
        self.iterations = 0
        #: the objective at the parameters :meth:`step` left (``None`` before the first step)
        self.value: float | None = None

    # ------------------------------------------------------------- flat views
    def _flat_params(self) -> torch.Tensor:
        return torch.cat([p.detach().reshape(-1) for p in self.params])

    def _set_params(self, flat: torch.Tensor) -> None:
        offset = 0
        with torch.no_grad():
            for p in self.params:
                size = p.numel()
                p.copy_(flat[offset:offset + size].view_as(p))
                offset += size

    def _evaluate(self, closure: Callable) -> tuple[float, torch.Tensor]:
        value = float(closure())
        grad = torch.cat([(torch.zeros_like(p) if p.grad is None else p.grad).reshape(-1) for p in self.params])
        return value, grad

    # ------------------------------------------------------------- direction
    def _direction(self, grad: torch.Tensor) -> torch.Tensor:
        """``-H grad``: the two-loop recursion (Nocedal & Wright Alg. 7.4) in matrix form.

        With the pairs as rows of ``S``, ``Y (m, n)``, ``rho_i = 1 / s_i'y_i`` and ``R = S Y'``, the
        first loop's coefficients solve the upper-triangular ``(I + diag(rho) triu(R, 1)) a = rho o S q``
        (``q = -grad``) and the second loop's ``c = a - b`` the lower-triangular
        ``(I + diag(rho) tril(R', -1)) c = a - rho o Y r0``, ``r0 = gamma (q - Y'a)``; then
        ``-H grad = r0 + S'c``. A dozen operations instead of four per stored pair."""
        q = grad.neg()
        if not self._steps_s:
            return q.mul_(self._gamma)
        steps, changes = torch.stack(self._steps_s), torch.stack(self._steps_y)  # (m, n)
        rho = torch.tensor(self._rho, dtype=grad.dtype, device=grad.device).unsqueeze(1)  # (m, 1)
        products = steps @ changes.T  # R_ij = s_i . y_j
        if self._eye is None or self._eye.shape[0] != len(self._rho) or self._eye.dtype != grad.dtype:
            self._eye = torch.eye(len(self._rho), dtype=grad.dtype, device=grad.device)
        eye = self._eye
        alphas = torch.linalg.solve_triangular(eye + rho * products.triu(1), rho * (steps @ q).unsqueeze(1),
                                               upper=True)
        r0 = (q - changes.T @ alphas.squeeze(1)).mul_(self._gamma)
        coefficients = torch.linalg.solve_triangular(eye + rho * products.T.tril(-1),
                                                     alphas - rho * (changes @ r0).unsqueeze(1), upper=False)
        return r0.add_(steps.T @ coefficients.squeeze(1))

    def _forget(self, grad: torch.Tensor) -> tuple[torch.Tensor, float]:
        """Drop the curvature history; the steepest-descent direction and its slope."""
        self._steps_s.clear()
        self._steps_y.clear()
        self._rho.clear()
        self._gamma = 1.0
        direction = grad.neg()
        return direction, float(grad.dot(direction))

    def _remember(self, step: torch.Tensor, grad_change: torch.Tensor) -> None:
        curvature = float(grad_change.dot(step))
        if curvature <= 1e-10:  # not a descent pair: keep the old model of the Hessian
            return
        if len(self._steps_s) == self.history_size:
            self._steps_s.pop(0)
            self._steps_y.pop(0)
            self._rho.pop(0)
        self._steps_s.append(step)
        self._steps_y.append(grad_change)
        self._rho.append(1.0 / curvature)
        self._gamma = curvature / float(grad_change.dot(grad_change))

    # ------------------------------------------------------------- one step
    def step(self, closure: Callable) -> float:
        """Up to ``max_iter`` iterations from the current point; returns the objective there first."""
        value, grad = self._evaluate(closure)
        first_value = self.value = value
        if float(grad.abs().max()) <= self.tolerance_grad:
            return first_value
        evaluations = 1
        x = self._flat_params()
        for _ in range(self.max_iter):
            if self._last_grad is not None:
                self._remember(self._last_step, grad - self._last_grad)
            direction = self._direction(grad)
            slope = float(grad.dot(direction))
            if slope > -self.tolerance_change:  # not a descent direction: the history is stale
                if not self._steps_s:
                    break
                direction, slope = self._forget(grad)
            self.iterations += 1
            # the first step ever is scaled to move by at most 1 in the gradient's 1-norm
            initial = min(1.0, 1.0 / float(grad.abs().sum())) if self.iterations == 1 else 1.0
            previous_value = value
            t, value, new_grad, used = self._line_search(closure, x, direction, initial, value, grad, slope)
            evaluations += used
            if value >= previous_value and self._steps_s:
                # No decrease along the quasi-Newton direction: its curvature model is wrong (e.g. no
                # curvature seen along a hyperparameter held flat by its clamp, so the step goes
                # there). Once more along the steepest descent, as at the start.
                direction, slope = self._forget(grad)
                initial = min(1.0, 1.0 / float(grad.abs().sum()))
                t, value, new_grad, used = self._line_search(closure, x, direction, initial, previous_value, grad,
                                                             slope)
                evaluations += used
            step = direction * t
            x = x + step
            if t != self._params_at:  # else the line search's last evaluation left them at x already
                self._set_params(x)
            self._last_step, self._last_grad = step, grad
            grad = new_grad
            if (evaluations >= self.max_evaluations or float(grad.abs().max()) <= self.tolerance_grad
                    or float(step.abs().max()) <= self.tolerance_change
                    or abs(value - previous_value) < self.tolerance_change):
                break
        self.value = value
        return first_value

    def _line_search(self, closure, x, direction, t, value0, grad0, slope0):
        """Strong-Wolfe step along ``direction`` from ``x``: ``(t, value, grad, evaluations)``.

        Brackets by extrapolation, then zooms by safeguarded cubic interpolation; if the
        evaluations run out it returns the best sufficient-decrease point found (``t = 0``, no move,
        if there is none)."""
        def at(step_length):
            self._set_params(x + step_length * direction)
            self._params_at = step_length
            v, g = self._evaluate(closure)
            return v, g, float(g.dot(direction))

        evaluations = 0
        prev_t, prev_value, prev_grad, prev_slope = 0.0, value0, grad0, slope0
        best = (0.0, value0, grad0)
        bracket = None
        while evaluations < MAX_LINE_SEARCH:
            value, grad, slope = at(t)
            evaluations += 1
            if (value > value0 + ARMIJO * t * slope0 or (evaluations > 1 and value >= prev_value)
                    or not math.isfinite(value)):
                bracket = [(prev_t, prev_value, prev_grad, prev_slope), (t, value, grad, slope)]
                break
            best = (t, value, grad)
            if abs(slope) <= -CURVATURE * slope0:
                return t, value, grad, evaluations
            if slope >= 0:
                bracket = [(t, value, grad, slope), (prev_t, prev_value, prev_grad, prev_slope)]
                break
            low, high = t + 0.01 * (t - prev_t), 10.0 * t
            next_t = _cubic_minimiser(prev_t, prev_value, prev_slope, t, value, slope, low, high)
            prev_t, prev_value, prev_grad, prev_slope = t, value, grad, slope
            t = next_t
        if bracket is None:
            return (*best, evaluations)
        # zoom: bracket[0] is the low end (sufficient decrease, lowest value so far), bracket[1] the other
        scale = float(direction.abs().max())
        near_end_before = False
        while evaluations < MAX_LINE_SEARCH:
            (t_lo, v_lo, g_lo, s_lo), (t_hi, v_hi, g_hi, s_hi) = bracket
            if abs(t_hi - t_lo) * scale < self.tolerance_change:
                break
            left, right = min(t_lo, t_hi), max(t_lo, t_hi)
            margin = 0.1 * (right - left)
            if math.isfinite(v_hi):
                t = _cubic_minimiser(t_lo, v_lo, s_lo, t_hi, v_hi, s_hi, left, right)
            else:
                t = 0.5 * (t_lo + t_hi)
            # Safeguard: one trial may land near an end of the bracket, a second in a row is moved
            # a tenth of the bracket inside (so that the bracket keeps shrinking).
            if min(right - t, t - left) < margin:
                if near_end_before or t <= left or t >= right:
                    t = right - margin if right - t < t - left else left + margin
                    near_end_before = False
                else:
                    near_end_before = True
            else:
                near_end_before = False
            value, grad, slope = at(t)
            evaluations += 1
            if value > value0 + ARMIJO * t * slope0 or value >= v_lo or not math.isfinite(value):
                bracket[1] = (t, value, grad, slope)
                continue
            if abs(slope) <= -CURVATURE * slope0:
                return t, value, grad, evaluations
            if slope * (t_hi - t_lo) >= 0:
                bracket[1] = bracket[0]
            bracket[0] = (t, value, grad, slope)
        t_lo, v_lo, g_lo, _ = bracket[0]  # always the lowest sufficient-decrease point (or t = 0)
        return t_lo, v_lo, g_lo, evaluations
