"""The fit: bounded least squares (scipy.optimize.least_squares) of the bench's figures to the measured ones.

The residual of a case and figure is the relative error (bench - measured) / measured, over the fit set's
cases only. A parameter of ``hil.calibrate.linear`` is never rerun: its runs keep its start value and its
figures move by the derivative booked in each run. Every other parameter is a rerun one: a new value is a
campaign evaluation (the fit set's runs with the values as parameter overrides, ``-j`` workers, resumable in
one directory: a value seen before is not run again), its Jacobian column a forward difference of one more
evaluation. The validation set's cases are run once, at the fitted values, with the fit set's.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from hil.calibrate.calfile import Calibration, CalibrationError, norm
from hil.calibrate.linear import LINEAR
from hil.campaign import executors, spec
from machine import params

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib


def _fmt(v: float) -> str:
    return f"{v:.6g}"


@dataclasses.dataclass
class Evaluation:
    """One campaign evaluation: per case the mean figures [kJ] and the linear parameters' derivatives."""

    values: dict[str, float]
    figures: dict[tuple, dict[str, float]]
    derivs: dict[tuple, dict[str, dict[str, float]]]     # case -> key -> figure -> kJ per unit
    runs: int


class Bench:
    """The campaign evaluations of a calibration, in ``out`` (``out/campaign``: every run, keyed by its scenario)."""

    def __init__(self, cal: Calibration, out: Path, jobs: int = 1, stream=sys.stderr, quiet: bool = False):
        self.cal, self.out, self.jobs, self.stream, self.quiet = cal, Path(out), jobs, stream, quiet
        self.cache: dict[tuple, Evaluation] = {}
        self.evaluations = 0
        self.linear = [p.key for p in cal.parameters if p.key in LINEAR]

    def overlay(self, values: dict[str, float]) -> dict:
        """The parameter overrides of the runs: the calibration's overlay files, then every value of ``values``,
        also one equal to the parameter file's: a run's key is its resolved scenario, so a run made before the
        files changed is never taken for one at the values."""
        out = {}
        for f in self.cal.param_files:
            out.update(params.read_overlay(f))
        out.update(values)
        return out

    def sets(self, values: dict[str, float]) -> list[str]:
        return [f"params.{k}={v!r}" for k, v in self.overlay(values).items()]

    def evaluate(self, values: dict[str, float], cases: list[tuple], why: str = "") -> Evaluation:
        """The figures of ``cases`` with the parameters at ``values`` (every open parameter's value); cases
        evaluated before at these values are not run again."""
        key = tuple(sorted((k, float(f"{v:.9g}")) for k, v in values.items()))
        have = self.cache.get(key)
        todo = [c for c in cases if have is None or c not in have.figures]
        if todo:
            ev = self._run(values, todo, why)
            if have is None:
                have = self.cache[key] = ev
            else:
                have.figures.update(ev.figures)
                have.derivs.update(ev.derivs)
                have.runs += ev.runs
        return Evaluation(have.values, {c: have.figures[c] for c in cases},
                          {c: have.derivs[c] for c in cases if c in have.derivs}, have.runs)

    def _run(self, values: dict[str, float], cases: list[tuple], why: str) -> Evaluation:
        c = spec.load(self.cal.campaign, self.sets(values))
        want = set(cases)
        plans = []
        for p in c.runs:
            scn = tomllib.loads(p.scenario_toml)
            case = tuple(norm(_field(scn, f)) for f in self.cal.cases)
            if case in want:
                plans.append((case, p))
        missing = want - {case for case, _ in plans}
        if missing:
            raise CalibrationError(f"campaign {self.cal.campaign}: no run for the measured case(s) "
                                   f"{', '.join(map(str, sorted(missing)[:3]))}; cases are {', '.join(self.cal.cases)}")
        sub = dataclasses.replace(c, runs=[p for _, p in plans])
        self.evaluations += 1
        if not self.quiet:
            shown = ", ".join(f"{k.rsplit('.', 1)[-1]} = {_fmt(v)}" for k, v in values.items())
            print(f"hil calibrate: evaluation {self.evaluations}{' (' + why + ')' if why else ''}: {len(sub.runs)} "
                  f"runs at {shown}", file=self.stream, flush=True)
        t0 = time.perf_counter()
        rows = executors.run(sub, self.out / "campaign", self.jobs, stream=self.stream, quiet=self.quiet)
        failed = [r for r in rows if r["status"] != "ok"]
        if failed:
            raise CalibrationError(f"evaluation {self.evaluations}: {len(failed)} run(s) failed, e.g. "
                                   f"{failed[0]['name']}: {failed[0]['failure']}")
        col = "_measured_kJ" if self.cal.bench == "measured" else "_kJ"
        acc: dict[tuple, list] = {}
        dacc: dict[tuple, list] = {}
        by_id = {p.id: (case, p) for case, p in plans}
        for r in rows:
            case, plan = by_id[r["id"]]
            acc.setdefault(case, []).append({f: r[f"{f}{col}"] for f in ("E_PM", "E_IN", "E_OUT")})
            if self.linear:
                s = json.loads((self.out / "campaign" / "runs" / r["id"] / "summary.json").read_text())
                P = params.load(tomllib.loads(plan.scenario_toml).get("params", {}))
                dacc.setdefault(case, []).append({k: LINEAR[k](s, P) for k in self.linear})
        figures = {c: _with_loss({f: float(np.mean([x[f] for x in xs])) for f in ("E_PM", "E_IN", "E_OUT")})
                   for c, xs in acc.items()}
        derivs = {c: {k: _with_loss({f: float(np.mean([x[k].get(f, 0.0) for x in xs]))
                                     for f in ("E_PM", "E_IN", "E_OUT")}) for k in self.linear}
                  for c, xs in dacc.items()}
        ev = Evaluation(dict(values), figures, derivs, len(rows))
        if not self.quiet:
            print(f"hil calibrate: evaluation {self.evaluations} done in {time.perf_counter() - t0:.0f} s",
                  file=self.stream, flush=True)
        return ev


def _with_loss(fig: dict[str, float]) -> dict[str, float]:
    """The figures with E_LOSS = E_PM - E_IN (the shaft's energy not delivered to the supply lines)."""
    return {**fig, "E_LOSS": fig["E_PM"] - fig["E_IN"]}


def _field(scn: dict, path: str):
    node = scn
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            raise CalibrationError(f"cases: {path!r} is not a scenario field")
        node = node[part]
    return node


@dataclasses.dataclass
class FitResult:
    keys: list[str]
    start: dict[str, float]
    values: dict[str, float]
    bounds: dict[str, tuple[float, float]]
    stderr: dict[str, float]
    correlation: np.ndarray
    jacobian: np.ndarray                 # residuals x parameters, per unit of each parameter
    cost_start: float
    cost: float
    cost_change_10pct: dict[str, float]  # relative change of the cost for +10 % of each value (linearised)
    residuals_model: dict[tuple, dict[str, float]]
    evaluations: int
    nfev: int
    message: str
    at_bound: dict[str, bool]


class Fitter:
    """The residuals of the fit set as a function of the scaled parameters z in [0, 1] (bounds)."""

    def __init__(self, cal: Calibration, bench: Bench):
        self.cal, self.bench = cal, bench
        self.P = cal.parameters
        self.keys = [p.key for p in self.P]
        self.lo = np.array([p.lo for p in self.P])
        self.hi = np.array([p.hi for p in self.P])
        self.start = np.array([p.start for p in self.P])
        self.cases = sorted(cal.fit_cases())
        self.lin = [i for i, p in enumerate(self.P) if p.key in LINEAR]
        self.rerun = [i for i, p in enumerate(self.P) if p.key not in LINEAR]
        self.meas = np.array([cal.measured[c][f] for c in self.cases for f in cal.figures])

    def theta(self, z: np.ndarray) -> np.ndarray:
        return self.lo + np.clip(z, 0.0, 1.0) * (self.hi - self.lo)

    def z(self, theta: np.ndarray) -> np.ndarray:
        return (theta - self.lo) / (self.hi - self.lo)

    def _run_values(self, theta: np.ndarray) -> dict[str, float]:
        """The values runs are made at: rerun parameters at theta, linear ones at their start."""
        return {k: float(theta[i] if i in self.rerun else self.start[i]) for i, k in enumerate(self.keys)}

    def case_figures(self, theta: np.ndarray, cases: list[tuple], why: str = "") -> dict[tuple, dict[str, float]]:
        """Every figure of ``cases`` at ``theta``: runs at the rerun parameters' values, the linear ones
        rescaled from their start by the derivatives booked in the runs."""
        ev = self.bench.evaluate(self._run_values(theta), cases, why)
        out = {}
        for c in cases:
            out[c] = {}
            for f, v in ev.figures[c].items():
                for i in self.lin:
                    v += (theta[i] - self.start[i]) * ev.derivs[c][self.keys[i]][f]
                out[c][f] = v
        return out

    def figures(self, theta: np.ndarray, why: str = "") -> np.ndarray:
        figs = self.case_figures(theta, self.cases, why)
        return np.array([figs[c][f] for c in self.cases for f in self.cal.figures])

    def residuals(self, theta: np.ndarray, why: str = "") -> np.ndarray:
        return (self.figures(theta, why) - self.meas) / self.meas

    def jac_theta(self, theta: np.ndarray) -> np.ndarray:
        """d residual / d parameter (per unit): linear columns from the booked derivatives, rerun columns by
        forward differences (backward at the upper bound)."""
        J = np.zeros((len(self.meas), len(self.P)))
        ev = self.bench.evaluate(self._run_values(theta), self.cases)
        for i in self.lin:
            J[:, i] = [ev.derivs[c][self.keys[i]][f] for c in self.cases for f in self.cal.figures]
            J[:, i] /= self.meas
        if self.rerun:
            r0 = self.residuals(theta)
            for i in self.rerun:
                h = self.P[i].step * (abs(theta[i]) if theta[i] != 0 else (self.hi[i] - self.lo[i]))
                if theta[i] + h > self.hi[i]:
                    h = -h
                t2 = theta.copy()
                t2[i] += h
                J[:, i] = (self.residuals(t2, f"difference in {self.keys[i].rsplit('.', 1)[-1]}") - r0) / h
        return J

    def run(self) -> FitResult:
        z0 = self.z(self.start)
        r_start = self.residuals(self.start, "start")
        sol = least_squares(lambda z: self.residuals(self.theta(z), "step"), z0,
                            jac=lambda z: self.jac_theta(self.theta(z)) * (self.hi - self.lo),
                            bounds=(0.0, 1.0), method="trf", x_scale="jac",
                            max_nfev=self.cal.max_evaluations if self.rerun else 100)
        theta = self.theta(sol.x)
        r = self.residuals(theta)
        J = self.jac_theta(theta)
        m, n = J.shape
        s2 = float(r @ r) / max(m - n, 1)
        try:
            cov = s2 * np.linalg.inv(J.T @ J)
            se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
            d = np.where(se > 0, se, 1.0)
            corr = cov / np.outer(d, d)
        except np.linalg.LinAlgError:
            se = np.full(n, math.inf)
            corr = np.full((n, n), math.nan)
        cost = 0.5 * float(r @ r)
        change = {}
        for i, k in enumerate(self.keys):
            r2 = r + J[:, i] * 0.1 * theta[i]
            change[k] = (0.5 * float(r2 @ r2) - cost) / cost if cost > 0 else math.nan
        res = {}
        for j, c in enumerate(self.cases):
            res[c] = {f: float(r[j * len(self.cal.figures) + q]) for q, f in enumerate(self.cal.figures)}
        tol = 1e-6
        return FitResult(self.keys, dict(zip(self.keys, map(float, self.start))), dict(zip(self.keys, map(float, theta))),
                         {k: (float(self.lo[i]), float(self.hi[i])) for i, k in enumerate(self.keys)},
                         dict(zip(self.keys, map(float, se))), corr, J, 0.5 * float(r_start @ r_start), cost, change,
                         res, self.bench.evaluations, int(sol.nfev), str(sol.message),
                         {k: bool(sol.x[i] < tol or sol.x[i] > 1 - tol) for i, k in enumerate(self.keys)})
