"""Gradient-based calibration of physical coefficients (eta, zeta, f, alpha): losses and ``fit`` (optax).

Targets (``SnapshotTarget`` from snapshots matched by particle ID, ``ProfileTarget`` from the analytic flows
of ``jaxsph.analytic``, ``XrayMapTarget`` from unsharp-masked X-ray maps) are pytrees holding their data, so a
fit against other data reuses the compiled program. ``fit`` minimises the mean squared residual on the
logarithms of the (positive) coefficients with optax, keeps the history, stops when the parameters have
converged, and estimates standard errors from the curvature of the loss (the Gauss-Newton estimate for least
squares). The runs are ``jaxsph.differentiable.DifferentiableRun`` (re-exported here).
"""
from __future__ import annotations

import dataclasses
import time as _time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from . import analytic
from .differentiable import ADJOINTS, CalibrationError, DifferentiableRun, RunInfo, count_steps
from .fit_options import LEARNING_RATE, PROFILES, optax_optimizer
from .io import SNAPSHOT_FIELDS, gas_field
from .state import FIT_PARAMETERS, Config, CoolingConfig, Params, State

__all__ = ["ADJOINTS", "CalibrationError", "DifferentiableRun", "RunInfo", "count_steps", "FIT_PARAMETERS",
           "SNAPSHOT_FIELDS", "PROFILES", "SnapshotTarget", "ProfileTarget", "snapshot_target", "profile_target",
           "XrayMapTarget", "xray_map_target", "loss", "FitResult", "fit"]

# FIT_PARAMETERS (the Params fields a fit can vary: state.PARAMETERS), SNAPSHOT_FIELDS (io) and PROFILES
# (fit_options) are re-exported here.


# -- targets (losses) --------------------------------------------------------------------------------------
@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class SnapshotTarget:
    """Least-squares mismatch against target fields at the output times, matched by particle ID.

    index: (M,) rows of the run's state that correspond to the target particles; values: per output time a
    tuple with one array per field (M,) or (M, D); scale: per field the 1-sigma error of one value (default
    the RMS of the field over all times).  residuals = (model - target) / scale; loss = mean(residuals^2).
    """

    index: jax.Array
    values: tuple
    scale: tuple
    fields: tuple = field(metadata=dict(static=True), default=("Velocities",))

    def count(self) -> int:
        """Number of residuals."""
        return int(sum(np.size(v) for vals in self.values for v in vals))

    def residuals(self, config: Config, states: Sequence[State]):
        out = []
        for st, vals in zip(states, self.values):
            for name, v, s in zip(self.fields, vals, self.scale):
                out.append(((gas_field(st, name, config.hydro.gamma)[self.index] - v) / s).reshape(-1))
        return jnp.concatenate(out)


def snapshot_target(state: State, snapshots: Sequence[dict], fields: Sequence[str] = ("Velocities",),
                    scale: Sequence[float] | None = None, fluid_only: bool = True) -> SnapshotTarget:
    """Target from snapshots (``io.read_snapshot`` dicts, or dicts with ``ParticleIDs`` and the field
    names), one per output time, matched to ``state`` (the run's initial state) by ``ParticleIDs``;
    boundary particles are left out when ``fluid_only``.  Missing IDs or fields raise ``ValueError``."""
    fields = tuple(fields)
    for f in fields:
        if f not in SNAPSHOT_FIELDS:
            raise ValueError(f"cannot fit field {f!r}; use one of {SNAPSHOT_FIELDS}")
    ids = np.asarray(state.ids)
    dim = ids.size and np.asarray(state.pos).shape[1]
    keep = ~np.asarray(state.boundary) if fluid_only else np.ones(ids.size, bool)
    index = np.array([r for r, i in enumerate(ids) if keep[r]], dtype=np.int32)
    wanted = ids[index]
    values = []
    for k, snap in enumerate(snapshots):
        if "ParticleIDs" not in snap:
            raise ValueError(f"target snapshot {k} has no ParticleIDs")
        sid = np.asarray(snap["ParticleIDs"]).astype(np.int64)
        where = {int(i): r for r, i in enumerate(sid)}
        missing = [int(i) for i in wanted if int(i) not in where]
        if missing:
            raise ValueError(f"target snapshot {k} lacks particle IDs {missing[:10]} of the run")
        rows = np.array([where[int(i)] for i in wanted])
        vals = []
        for f in fields:
            if f not in snap:
                raise ValueError(f"target snapshot {k} has no field {f!r}")
            a = np.asarray(snap[f])[rows]
            vals.append(a[:, :dim] if a.ndim == 2 else a)
        values.append(tuple(vals))
    dtype = np.asarray(state.pos).dtype
    if scale is None:
        scale = [float(np.sqrt(np.mean(np.concatenate([np.ravel(v[i]) ** 2 for v in values])))) or 1.0
                 for i in range(len(fields))]
    if len(scale) != len(fields):
        raise ValueError("scale needs one value per field")
    # numpy leaves: the target can be built outside the precision scope; jit converts them
    return SnapshotTarget(index=index, values=tuple(tuple(np.asarray(a, dtype) for a in v) for v in values),
                          scale=tuple(np.asarray(s, dtype) for s in scale), fields=fields)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ProfileTarget:
    """Mismatch of the fluid particles' v_x against an analytic flow (``analytic``) at the output times,
    evaluated at each particle's y at that time: residuals = (v_x - v_exact(y, t)) / scale.

    kind: "couette", "poiseuille" or "shear_wave"; coeffs: the flow's parameters (nu = eta / rho of the
    *observed* flow, wall positions and speeds, g, k, U); index: fluid rows; t0: the run's start time.
    """

    index: jax.Array
    coeffs: dict
    scale: jax.Array
    t0: jax.Array
    kind: str = field(metadata=dict(static=True), default="couette")

    def exact(self, y, t):
        c = self.coeffs
        if self.kind == "couette":
            return analytic.couette_startup(y, t, c["nu"], c["y_bottom"], c["y_top"], c["u1"], c["u2"])
        if self.kind == "poiseuille":
            return analytic.poiseuille_startup(y, t, c["nu"], c["g"], c["y_bottom"], c["y_top"])
        return analytic.shear_wave(y, t, c["nu"], c["k"], c["amplitude"])

    def count(self, n_times: int) -> int:
        """Number of residuals over ``n_times`` output times."""
        return int(np.size(self.index)) * n_times

    def residuals(self, config: Config, states: Sequence[State]):
        out = []
        for st in states:
            y = st.pos[self.index, 1]
            out.append((st.vel[self.index, 0] - self.exact(y, st.time - self.t0)) / self.scale)
        return jnp.concatenate(out)


def profile_target(kind: str, state: State, meta: dict, eta: float, gravity: float = 0.0,
                   wall_offset: float | None = None, scale: float | None = None,
                   walls: str = "prescribed") -> ProfileTarget:
    """Analytic target for a ``problems`` channel flow or shear wave (``meta`` of its InitialConditions) whose
    observed shear viscosity is ``eta`` (nu = eta / rho).  For the channels the no-slip planes sit
    ``wall_offset`` outside the wall faces; its default follows the run's wall treatment ``walls``
    (``[boundaries] treatment``): one particle spacing with ``"prescribed"`` (the effective gap gap + 2 dx of
    boundary-particle walls, docs/physics.md), 0 with ``"extrapolated"`` (no slip at the faces,
    ``jaxsph.walls``); ``gravity``: g of the Poiseuille flow.  ``scale`` (default the largest |v_x| of the
    flow) normalises the residuals."""
    if kind not in PROFILES:
        raise ValueError(f"analytic target must be one of {PROFILES}, got {kind!r}")
    dtype = np.asarray(state.pos).dtype
    fluid = np.flatnonzero(~np.asarray(state.boundary)).astype(np.int32)
    nu = eta / meta["rho"]
    if kind == "shear_wave":
        coeffs = dict(nu=nu, k=meta["k"], amplitude=meta["amplitude"])
        default_scale = abs(meta["amplitude"])
    else:
        if "y_bottom" not in meta:
            raise ValueError(f"a {kind} target needs the channel geometry of problems.{kind} (meta y_bottom, "
                             "y_top, spacing)")
        if walls not in ("prescribed", "extrapolated"):
            raise ValueError(f"walls must be 'prescribed' or 'extrapolated', got {walls!r}")
        if wall_offset is None:
            wall_offset = meta["spacing"] if walls == "prescribed" else 0.0
        off = wall_offset
        coeffs = dict(nu=nu, y_bottom=meta["y_bottom"] - off, y_top=meta["y_top"] + off)
        height = coeffs["y_top"] - coeffs["y_bottom"]
        if kind == "couette":
            coeffs.update(u1=meta["u1"], u2=meta["u2"])
            default_scale = max(abs(meta["u1"]), abs(meta["u2"]))
        else:
            if gravity == 0.0:
                raise ValueError("a poiseuille target needs the driving acceleration gravity != 0")
            coeffs.update(g=gravity)
            default_scale = abs(gravity) * height**2 / (8 * nu)
    return ProfileTarget(index=fluid, coeffs={k: np.asarray(v, dtype) for k, v in coeffs.items()},
                         scale=np.asarray(scale or default_scale or 1.0, dtype),
                         t0=np.asarray(state.time, dtype), kind=kind)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class XrayMapTarget:
    """Mismatch of unsharp-masked X-ray maps (SS06 Fig. 7's processing, ``analysis.unsharp_mask``) at the
    output times ``times`` (indices into the run's output times): residuals = (model - observed) / scale per
    pixel, the model map made from each state as ``xray_map`` makes the observed one.  ``observed``: one
    (npix, npix) map per time; ``scale``: the observed maps' RMS (default)."""

    observed: tuple
    scale: jax.Array
    cooling: CoolingConfig = field(metadata=dict(static=True))
    extent: tuple = field(metadata=dict(static=True))
    npix: int = field(metadata=dict(static=True))
    axis: int = field(metadata=dict(static=True))
    smooth: float = field(metadata=dict(static=True))
    stencil: int = field(metadata=dict(static=True))
    unit_volume_cm3: float = field(metadata=dict(static=True))
    times: tuple = field(metadata=dict(static=True), default=(-1,))

    def count(self, n_times: int | None = None) -> int:
        """Number of residuals."""
        return len(self.times) * self.npix * self.npix

    def map_of(self, config: Config, state: State):
        """The unsharp-masked X-ray map of ``state`` [erg/s per pixel, minus its smoothing]."""
        return xray_map(self.cooling, config.hydro.gamma, state, self.extent, self.npix, self.axis, self.smooth,
                        self.stencil, self.unit_volume_cm3)

    def residuals(self, config: Config, states: Sequence[State]):
        return jnp.concatenate([((self.map_of(config, states[t]) - obs) / self.scale).reshape(-1)
                                for t, obs in zip(self.times, self.observed)])


def xray_map(cool: CoolingConfig, gamma: float, state: State, extent, npix: int, axis: int, smooth: float,
             stencil: int, unit_volume_cm3: float):
    """The unsharp-masked (``smooth``: the Gaussian's sigma, code length) SPH projection along ``axis`` of the
    gas's X-ray luminosity (``analysis.particle_xray``: n_H^2 Lambda(T) m / rho with the KWH96 cooling function),
    differentiable in the state."""
    from . import analysis

    u = state.entropy * state.rho ** (gamma - 1.0) / (gamma - 1.0)
    lum = jnp.where(state.boundary | (state.mass <= 0), 0.0,
                    analysis.particle_xray(cool, state.mass, state.rho, u, unit_volume_cm3))
    x0, x1, _, _ = extent
    img = analysis.project(state.pos, state.h, lum, extent, npix, axis, stencil=stencil)
    return analysis.unsharp_mask(img, (x1 - x0) / npix, smooth)


def xray_map_target(config: Config, states: Sequence[State], extent, npix: int, smooth: float, axis: int = 2,
                    times: Sequence[int] = (-1,), cooling: CoolingConfig | None = None,
                    unit_volume_cm3: float | None = None, stencil: int | None = None,
                    scale: float | None = None) -> XrayMapTarget:
    """An ``XrayMapTarget`` observed on ``states`` (the output states of a run: a mock observation, e.g. a
    ``DifferentiableRun`` at a hidden parameter value), for the output times ``times``.  ``extent`` =
    (x0, x1, y0, y1) of the two axes other than ``axis`` (a square: the pixels are square), ``smooth`` the
    unsharp mask's sigma (code length); ``cooling``: the run's (default ``config.cooling``, which must be
    on: its constants give n_H and Lambda in the run's units); ``unit_volume_cm3``: the code unit of volume in
    cm^3, for maps in erg/s (default 1: the maps are then in erg/s divided by that unit, which a fit does not
    see, as only ratios to ``scale`` enter); ``stencil``: pixels either way (default ``analysis.stencil_for``
    of the largest h observed, at most 64)."""
    from . import analysis

    cool = config.cooling if cooling is None else cooling
    if not cool.on:
        raise ValueError("an X-ray map target needs the cooling function's constants: pass cooling= (a "
                         "CoolingConfig of the run's units) or run with [cooling] model = \"kwh96\"")
    x0, x1, y0, y1 = (float(e) for e in extent)
    if not (x1 > x0 and abs((y1 - y0) - (x1 - x0)) <= 1e-9 * (x1 - x0)):
        raise ValueError(f"extent = {tuple(extent)}: need x1 > x0 and a square (y1 - y0 = x1 - x0)")
    times = tuple(int(t) for t in times)
    pix = (x1 - x0) / npix
    if stencil is None:
        stencil = max(analysis.stencil_for(np.asarray(states[t].h), pix) for t in times)
    vol = 1.0 if unit_volume_cm3 is None else float(unit_volume_cm3)
    with config.precision_scope():
        observed = tuple(np.asarray(xray_map(cool, config.hydro.gamma, states[t], (x0, x1, y0, y1), npix, axis,
                                             smooth, stencil, vol)) for t in times)
    rms = float(np.sqrt(np.mean(np.concatenate([o.reshape(-1) for o in observed]) ** 2)))
    if scale is None and not rms > 0:
        raise ValueError("the observed X-ray maps are empty (no gas in the extent?): give scale=")
    dtype = np.asarray(states[times[0]].pos).dtype
    return XrayMapTarget(observed=tuple(o.astype(dtype) for o in observed),
                         scale=np.asarray(scale or rms, dtype), cooling=cool, extent=(x0, x1, y0, y1),
                         npix=int(npix), axis=int(axis), smooth=float(smooth), stencil=int(stencil),
                         unit_volume_cm3=vol, times=times)


def loss(config: Config, target, states: Sequence[State]):
    """mean(residuals^2) of ``target`` (a SnapshotTarget, ProfileTarget or XrayMapTarget) on a run's output
    states."""
    r = target.residuals(config, states)
    return jnp.mean(r**2)


# -- fitting -----------------------------------------------------------------------------------------------
@dataclass
class FitResult:
    """names; params (best Params); values (best, natural units); loss (best); stderr (standard errors of
    the values from the loss curvature and the residual variance, see ``_stderr``); history: per iteration dicts with
    iteration, loss, values, gradients (d loss / d value); converged; iterations; wall (s)."""

    names: tuple
    params: Params
    values: dict
    loss: float
    stderr: dict
    history: list
    converged: bool
    iterations: int
    wall: float


def _with(params: Params, names, values) -> Params:
    return dataclasses.replace(params, **dict(zip(names, values)))


def _make_functions(run: DifferentiableRun, names: tuple):
    """The compiled value_and_grad (with RunInfo) of the loss in log space, cached on ``run`` so that fits
    with other targets or start values reuse it."""
    cache = run.__dict__.setdefault("_fit_cache", {})
    if names in cache:
        return cache[names]
    config = run.config

    def states_of(logx, base, state, nbrs, schedule):
        return run.raw(_with(base, names, list(jnp.exp(logx))), state, nbrs, schedule=schedule)

    def loss_of(logx, base, target, state, nbrs, schedule):
        states, info = states_of(logx, base, state, nbrs, schedule)
        return loss(config, target, states), info

    fns = (jax.jit(jax.value_and_grad(loss_of, has_aux=True)),)
    cache[names] = fns
    return fns


def _stderr(evaluate, logx, loss_value, n_residuals, delta=1e-4):
    """Standard errors of exp(logx) for a least-squares loss L = mean(r^2) at its minimum: with the Hessian H
    of L in log space (central differences of the AD gradient), J^T J = n H / 2 and
    cov(log x) = s^2 (J^T J)^-1 = 2 L / (n - p) H^-1 (Gauss-Newton / Laplace, s^2 the residual variance)."""
    p = logx.size
    hess = np.empty((p, p))
    for k in range(p):
        e = np.zeros(p)
        e[k] = delta
        hess[:, k] = (evaluate(logx + e)[1] - evaluate(logx - e)[1]) / (2 * delta)
    hess = 0.5 * (hess + hess.T)
    try:
        cov = 2.0 * loss_value / max(n_residuals - p, 1) * np.linalg.inv(hess)
    except np.linalg.LinAlgError:
        return np.full(p, np.nan)
    return np.exp(logx) * np.sqrt(np.clip(np.diag(cov), 0, None))


def _wolfe_search(phi, x, val, g, d, alpha0, alpha_max, c1=1e-4, c2=0.9, max_evals=20):
    """Strong-Wolfe line search along d (Nocedal & Wright alg. 3.5 / 3.6, bisection in the zoom) on the host.
    phi(x) -> (value, grad).  Returns (alpha, value, grad) or None if no acceptable point was found."""
    slope0 = float(g @ d)
    if not slope0 < 0:
        return None
    evals = [0]

    def at(a):
        evals[0] += 1
        v, gg = phi(x + a * d)
        return float(v), np.asarray(gg), float(np.asarray(gg) @ d)

    def zoom(lo, hi):
        a_lo, v_lo = lo
        a_hi = hi
        while evals[0] < max_evals:
            a = 0.5 * (a_lo + a_hi)
            v, gg, slope = at(a)
            if v > val + c1 * a * slope0 or v >= v_lo:
                a_hi = a
            else:
                if abs(slope) <= -c2 * slope0:
                    return a, v, gg
                if slope * (a_hi - a_lo) >= 0:
                    a_hi = a_lo
                a_lo, v_lo = a, v
        return (a_lo, v_lo, None) if a_lo > 0 else None

    a_prev, v_prev, a = 0.0, float(val), alpha0
    while evals[0] < max_evals:
        v, gg, slope = at(a)
        if v > val + c1 * a * slope0 or (a_prev > 0 and v >= v_prev):
            return zoom((a_prev, v_prev), a)
        if abs(slope) <= -c2 * slope0:
            return a, v, gg
        if slope >= 0:
            return zoom((a, v), a_prev)
        a_prev, v_prev, a = a, v, min(2.0 * a, alpha_max)
    return None


def fit(run: DifferentiableRun, target, params: Params, names: Sequence[str] = ("eta",),
        optimizer: str = "lbfgs", learning_rate: float | None = None, iterations: int = 100,
        tol: float = 1e-6, max_log_step: float = 1.0, callback: Callable | None = None) -> FitResult:
    """Fit the coefficients ``names`` (fields of Params, see ``FIT_PARAMETERS``) of ``run`` to ``target``
    by minimising ``loss`` on their logarithms, starting from ``params``.

    ``optimizer``: "lbfgs" (default; optax's L-BFGS direction, ``optax.scale_by_lbfgs``, with a strong-Wolfe
    line search done here on the host, so every trial point is a checked run -- optax's own line searches
    would compile a second copy of the reverse pass and cannot re-plan a run) or any optax optimiser by
    name ("adam", "sgd", ... with ``learning_rate``, default ``fit_options.LEARNING_RATE`` = 0.05 in log
    space).  No step changes a
    log-coefficient by more than ``max_log_step``.  Stops after ``iterations`` or when an accepted step
    changes no log-coefficient by more than ``tol`` (a relative change of the coefficient), or the gradient
    vanishes.  ``callback(record)`` is called with each history record.  If a step budget or the
    neighbour capacity falls short at new values, the run is re-planned there (one recompilation).  With
    hierarchical steps the run's bin schedule is recorded again at every accepted point (a forward run, no
    recompilation) and held within each line search."""
    import optax

    names = tuple(names)
    for n in names:
        if n not in FIT_PARAMETERS:
            raise ValueError(f"cannot fit {n!r}: fittable parameters are {FIT_PARAMETERS}")
    x0 = [float(getattr(params, n)) for n in names]
    for n, v in zip(names, x0):
        if not v > 0:
            raise ValueError(f"initial {n} = {v:g}: coefficients are fitted in log space and must be > 0")
    try:
        make = optax_optimizer(optimizer)
    except ValueError as e:
        raise ValueError(f"optimizer = {optimizer!r}: {e}") from None
    if make is None:   # lbfgs
        opt = optax.scale_by_lbfgs()
    else:
        opt = optax.chain(make(learning_rate if learning_rate is not None else LEARNING_RATE),
                          optax.clip(max_log_step))
    dtype = run.config.dtype
    t_start = _time.perf_counter()
    with run.config.precision_scope():
        base = params.astype(dtype)
        opt_update = jax.jit(opt.update)

        def evaluate(lx):
            """loss and gradient at lx, host-checked; re-plans the run when a budget or the list fell short"""
            nonlocal run
            lx = jnp.asarray(lx, dtype)
            for _ in range(4):
                (val, info), g = _make_functions(run, names)[0](lx, base, target, run.state, run.nbrs,
                                                                 run.schedule)
                if bool(jnp.all(info.reached)) and not bool(info.invalid):
                    run.check(info)  # non-finite
                    if not np.isfinite(float(val)):
                        raise CalibrationError(f"loss is non-finite at {dict(zip(names, np.exp(lx).tolist()))}")
                    return float(val), np.asarray(g)
                run = run.replanned(_with(base, names, np.exp(np.asarray(lx)).tolist()), info)
            run.check(info)

        def record(it, lx, val, g):
            values = np.exp(lx)
            rec = dict(iteration=it, loss=val, values=dict(zip(names, values.tolist())),
                       gradients=dict(zip(names, (g / values).tolist())))
            history.append(rec)
            if callback is not None:
                callback(rec)

        logx = np.log(np.asarray(x0, float))
        opt_state = opt.init(jnp.asarray(logx, dtype))
        val, g = evaluate(logx)
        history, converged, it = [], False, 0
        record(0, logx, val, g)
        for it in range(1, iterations + 1):
            if not np.any(g):
                converged = True   # an exact minimum (e.g. the start is the truth)
                it -= 1
                break
            upd, opt_state = opt_update(jnp.asarray(g, dtype), opt_state, jnp.asarray(logx, dtype))
            upd = np.asarray(upd)
            if optimizer == "lbfgs":
                d = -upd   # the inverse-Hessian estimate times the gradient
                big = float(np.max(np.abs(d)))
                # first iteration (no curvature pairs yet): the raw gradient, scaled to a 0.3 log step
                alpha0 = 0.3 / big if it == 1 else 1.0
                found = _wolfe_search(evaluate, logx, val, g, d, min(alpha0, max_log_step / big),
                                      max_log_step / big)
                if found is None:
                    break   # no acceptable point along the L-BFGS direction: stop, not converged
                alpha, val_new, g_new = found
                new = logx + alpha * d
                if g_new is None:
                    val_new, g_new = evaluate(new)
            else:
                new = logx + upd
                val_new, g_new = evaluate(new)
            step = float(np.max(np.abs(new - logx)))
            logx, val, g = new, val_new, g_new
            if run.schedule is not None:
                # hierarchical steps: the bin schedule follows the accepted point (held fixed within each line
                # search, so the loss it searches is smooth; docs/timesteps.md, "Differentiable runs")
                at = _with(base, names, np.exp(logx).tolist())
                try:
                    run.schedule = run.record(at)
                except CalibrationError:   # (the budgets fall short there: counted again, and recorded)
                    run = run.replanned(at)
                val, g = evaluate(logx)
            record(it, logx, val, g)
            if step < tol:
                converged = True
                break
        best = min(history, key=lambda r: r["loss"])
        best_logx = jnp.asarray(np.log([best["values"][n] for n in names]), dtype)
        values = np.exp(np.asarray(best_logx))
        stderr = _stderr(evaluate, np.asarray(best_logx), best["loss"],
                         target.count() if isinstance(target, SnapshotTarget) else target.count(len(run.times)))
    return FitResult(names=names, params=_with(params, names, values.tolist()),
                     values=dict(zip(names, values.tolist())), loss=best["loss"],
                     stderr=dict(zip(names, stderr.tolist())), history=history, converged=converged,
                     iterations=it, wall=_time.perf_counter() - t_start)
