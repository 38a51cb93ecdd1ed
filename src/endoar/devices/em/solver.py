"""The pose from induced voltages (thesis eq. 2.10): noise-weighted Gauss-Newton / Levenberg-Marquardt over
position and orientation, with its quality (normalised residual) and statistics."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dposv

from endoar.checks import check_shape
from endoar.devices.em.field import EMNoise, FieldGenerator, SensorCoils, shortest_arc_rotation, vecdot
from endoar.errors import ShapeError
from endoar.geometry.so3 import exp_so3, exp_so3_one, left_jacobian_so3, skew
from endoar.geometry.transforms import make_transform

#: A cold start whose best fit has a quality (weighted RMS residual, ~1 at the noise level) above this is refined
#: again from 4x as many grid seeds, up to COLD_MAX_SEEDS.
COLD_RETRY_QUALITY = 10.0
COLD_MAX_SEEDS = 64


# ---------------------------------------------------------------------- solver
@dataclass(frozen=True, eq=False)
class EMSolution:
    """One pose solve.

    Attributes:
        tracker_from_sensor: (4, 4) solved pose, mm (5-DoF: shortest-arc roll convention).
        quality: normalised residual sqrt(cost / (n_measurements - dof)); ~1 for a clean field.
        converged: the step fell below tolerance within the iteration limit.
        iterations: LM iterations (of the chosen candidate).
        cold: solved from the coarse grid (no usable warm start).
    """

    tracker_from_sensor: np.ndarray
    quality: float
    converged: bool
    iterations: int
    cold: bool

    def to_dict(self) -> dict:
        return {
            "tracker_from_sensor": self.tracker_from_sensor.tolist(),
            "quality": float(self.quality),
            "converged": bool(self.converged),
            "iterations": int(self.iterations),
            "cold": bool(self.cold),
        }


class EMPoseSolver:
    """Pose of one sensor from its measured voltages: weighted least squares of eq. 2.10.

    The hand-rolled Levenberg-Marquardt (`method="lm"`, default): state = position t and rotation R,
    update `t += dt`, `R = exp([dw]) R` (left perturbation, tracker frame; for 5-DoF dw is restricted
    to the plane perpendicular to the axis), with the analytic Jacobian of the dipole model and the
    6x6 (5x5) normal equations solved by Cholesky; Gauss-Newton steps while they lower the cost,
    Marquardt damping when not. A warm solve runs a one-pose fast path; cold starts and
    `solve_batch` run the same algorithm vectorised over a batch.
    `method="scipy"` runs `scipy.optimize.least_squares(method="lm")` on the same residuals and analytic
    Jacobian (reference implementation; slower per call).

    Warm start: `solve(v, initial=previous_pose)`. Cold start (`initial=None`): for each point of a
    coarse grid over the volume (plus a margin) the coil axes that best explain the voltages follow
    from a linear least-squares solve (eq. 2.9 is linear in n), the best `n_candidates` grid points
    seed LM, and the lowest cost wins.

    Args:
        generator: the field generator.
        sensor: the sensor's coils.
        noise: noise model used for the weights and the normalised residual.
        max_iter: LM iteration limit.
        tol_mm: convergence when the position step < tol_mm and the rotation step < tol_mm / 100 rad.
        ftol: ... or when an accepted step lowers the cost by less than this fraction (the slow,
            linear convergence of a large-residual fit, e.g. in a strongly distorted field).
        grid_step_mm: cold-start grid spacing, mm.
        grid_margin_mm: grid extends this far beyond the volume (so out-of-volume sensors are found).
        n_candidates: grid points refined in a cold start.
        method: "lm" (hand-rolled, vectorised) or "scipy".
    """

    def __init__(self, generator: FieldGenerator, sensor: SensorCoils, noise: EMNoise | None = None, *,
                 max_iter: int = 30, tol_mm: float = 1e-3, ftol: float = 1e-10, grid_step_mm: float = 50.0,
                 grid_margin_mm: float = 100.0, n_candidates: int = 4, method: str = "lm"):
        if method not in ("lm", "scipy"):
            raise ShapeError(f"method: expected 'lm' or 'scipy', got {method!r}")
        if int(max_iter) < 1 or not tol_mm > 0 or not grid_step_mm > 0 or int(n_candidates) < 1:
            raise ShapeError(
                f"max_iter >= 1, tol_mm > 0, grid_step_mm > 0, n_candidates >= 1 expected, got "
                f"{max_iter}, {tol_mm}, {grid_step_mm}, {n_candidates}"
            )
        self.generator = generator
        self.sensor = sensor
        self.noise = noise if noise is not None else EMNoise()
        self.max_iter = int(max_iter)
        self.tol_mm = float(tol_mm)
        self.ftol = float(ftol)
        self.method = method
        self.n_candidates = int(n_candidates)
        self.dof = sensor.dof
        self.n_meas = sensor.n_coils * generator.n_coils
        vol = generator.volume
        lo = vol.lo_mm - grid_margin_mm
        lo[2] = max(lo[2], 0.5 * vol.lo_mm[2])  # never behind (or at) the generator's face
        hi = vol.hi_mm + grid_margin_mm
        axes = [np.arange(lo[k], hi[k] + 1e-9, grid_step_mm) for k in range(3)]
        coarse = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        # near the generator's face the field changes faster than the step: a grid of half the step there
        half = 0.5 * grid_step_mm
        near = [np.arange(lo[0], hi[0] + 1e-9, half), np.arange(lo[1], hi[1] + 1e-9, half),
                np.arange(lo[2] + half, min(hi[2], lo[2] + 3.0 * grid_step_mm) + 1e-9, grid_step_mm)]
        self._grid = np.concatenate([coarse, np.stack(np.meshgrid(*near, indexing="ij"), axis=-1).reshape(-1, 3)])
        self._grid_b = generator.gain * generator.field(self._grid)  # (G, K, 3)
        self._c = generator.coil_positions_mm
        self._m = generator.coil_moments
        self._gain = generator.gain
        self._o = sensor.offsets_mm
        self._a = sensor.axes
        self._row_coil = np.repeat(np.arange(sensor.n_coils), generator.n_coils)
        self._c_rows = np.tile(self._c, (sensor.n_coils, 1))
        self._m_rows = np.tile(self._m, (sensor.n_coils, 1))
        # rows 0-2 map w to skew(w)^T, rows 3-5 map n to skew(n)^T (flattened 6 x 3 per coil)
        skew_t = np.swapaxes(skew(np.eye(3)), -1, -2)  # skew(e_j)^T, (3, 3, 3)
        skew_map = np.zeros((6, 6, 3))
        skew_map[:3, :3, :] = skew_t
        skew_map[3:, 3:, :] = skew_t
        self._skew_map = skew_map.reshape(6, 18)

    # ------------------------------------------------------------------ model
    def model_voltages(self, tracker_from_sensor) -> np.ndarray:
        """Noiseless model voltages (..., S, K) of sensor poses (..., 4, 4)."""
        p, n = self.sensor.coils_in_tracker(tracker_from_sensor)
        return self.generator.voltages(p, n)

    def _model_jac(self, t: np.ndarray, rot: np.ndarray):
        """Voltages (N, S, K) and Jacobians d/dt (N, S, K, 3), d/dw (N, S, K, 3) at poses (t, R)."""
        w = np.einsum("nij,sj->nsi", rot, self._o)  # (N, S, 3) coil offsets in tracker axes
        n = np.einsum("nij,sj->nsi", rot, self._a)  # (N, S, 3) coil axes
        p = t[:, None, :] + w
        r = p[:, :, None, :] - self._c  # (N, S, K, 3)
        inv_r2 = 1.0 / np.einsum("...j,...j->...", r, r)
        inv_r = np.sqrt(inv_r2)
        inv_r3 = inv_r2 * inv_r
        inv_r5 = inv_r3 * inv_r2
        m = self._m
        mr = np.sum(r * m, axis=-1)  # (N, S, K)
        nn = n[:, :, None, :]
        rn = np.sum(r * nn, axis=-1)
        mn = np.einsum("nsj,kj->nsk", n, m)
        bfield = (3.0 * mr * inv_r5)[..., None] * r - inv_r3[..., None] * m
        volt = self._gain * (3.0 * mr * rn * inv_r5 - mn * inv_r3)
        # grad_p (B . n) = G n, G = 3/r^5 (r m^T + (m.r) I + m r^T) - 15 (m.r)/r^7 r r^T (symmetric)
        gn = (3.0 * inv_r5)[..., None] * (r * mn[..., None] + mr[..., None] * nn + m * rn[..., None]) - (
            15.0 * mr * rn * inv_r5 * inv_r2
        )[..., None] * r
        jt = self._gain * gn
        # d/dw with p = t + exp(w) R o, n = exp(w) R a:  (w x Gn) + (n x B)
        jw = self._gain * (np.cross(w[:, :, None, :], gn) + np.cross(nn, bfield))
        return volt, jt, jw

    # ------------------------------------------------------------------ LM core (batched)
    def _lm(self, t: np.ndarray, rot: np.ndarray, vm: np.ndarray, wts: np.ndarray, tol_mm: float | None = None):
        """Batched Levenberg-Marquardt from poses (t (N, 3), R (N, 3, 3)).

        Args:
            vm: (N, S, K) measured voltages; wts: (N, S, K) weights 1 / sigma.

        Returns:
            t (N, 3), R (N, 3, 3), cost (N,), converged (N,) bool, iterations (N,) int.
        """
        nb = len(t)
        five = self.dof == 5
        lam = np.full(nb, 1e-3)
        iters = np.zeros(nb, dtype=int)
        done = np.zeros(nb, dtype=bool)
        converged = np.zeros(nb, dtype=bool)
        volt, jt, jw = self._model_jac(t, rot)
        e = ((volt - vm) * wts).reshape(nb, -1)
        cost = np.einsum("ni,ni->n", e, e)
        wj = wts[..., None]
        n_par = 5 if five else 6
        eye = np.eye(n_par)
        tol_mm = self.tol_mm if tol_mm is None else tol_mm
        tol_rad = tol_mm * 1e-2
        for _ in range(self.max_iter):
            jwp = np.einsum("nskj,njb->nskb", jw, rot[:, :, :2]) if five else jw
            jac = np.concatenate([jt * wj, jwp * wj], axis=-1).reshape(nb, self.n_meas, n_par)
            a_mat = np.einsum("nip,niq->npq", jac, jac)
            g_vec = np.einsum("nip,ni->np", jac, e)
            diag = np.einsum("npp->np", a_mat) + 1e-12 * np.einsum("npp->n", a_mat)[:, None]
            step = -np.linalg.solve(a_mat + (lam[:, None] * diag)[:, :, None] * eye, g_vec[..., None])[..., 0]
            step[done] = 0.0
            dt = step[:, :3]
            dw = np.einsum("nij,nj->ni", rot[:, :, :2], step[:, 3:]) if five else step[:, 3:]
            t_new = t + dt
            rot_new = exp_so3(dw) @ rot
            volt_n, jt_n, jw_n = self._model_jac(t_new, rot_new)
            e_n = ((volt_n - vm) * wts).reshape(nb, -1)
            cost_n = np.einsum("ni,ni->n", e_n, e_n)
            accept = (cost_n <= cost) & np.isfinite(cost_n) & ~done
            cost_prev = cost
            a1, a2, a3 = accept[:, None], accept[:, None, None], accept[:, None, None, None]
            t = np.where(a1, t_new, t)
            rot = np.where(a2, rot_new, rot)
            e = np.where(a1, e_n, e)
            cost = np.where(accept, cost_n, cost)
            jt = np.where(a3, jt_n, jt)
            jw = np.where(a3, jw_n, jw)
            lam = np.where(accept, np.maximum(lam * 0.2, 1e-9), lam * 10.0)
            small = (np.linalg.norm(dt, axis=1) < tol_mm) & (np.linalg.norm(dw, axis=1) < tol_rad)
            small |= accept & (cost_prev - cost <= self.ftol * cost_prev)
            iters += ~done
            converged |= small & ~done
            done |= small | (lam > 1e10)
            if np.all(done):
                break
        return t, rot, cost, converged, iters

    # ------------------------------------------------------------------ LM core (one pose, fast path)
    def _evaluate_one(self, t: np.ndarray, rot: np.ndarray, v_flat: np.ndarray, w_flat: np.ndarray):
        """Weighted Jacobian (S*K, P), weighted residual (S*K,) and cost of one pose (fast path).

        The same model as `_model_jac`, for one pose on flat (S*K, .) arrays, in ~40 small numpy
        calls: at this size per-call overhead, not arithmetic, is what costs.
        """
        s_n, k_n = self.sensor.n_coils, self.generator.n_coils
        c_rows, m_rows, gain = self._c_rows, self._m_rows, self._gain
        wn = np.concatenate([self._o @ rot.T, self._a @ rot.T], axis=1)  # (S, 6): offsets, axes
        r = (t + wn[:, :3])[self._row_coil] - c_rows
        nn = wn[self._row_coil, 3:]
        inv_r2 = 1.0 / vecdot(r, r)
        inv_r3 = inv_r2 * np.sqrt(inv_r2)
        inv_r5 = inv_r3 * inv_r2
        mr = vecdot(r, m_rows)
        rn = vecdot(r, nn)
        mn = vecdot(m_rows, nn)
        a5 = 3.0 * mr * inv_r5
        b5 = 3.0 * rn * inv_r5
        volt = (a5 * rn - mn * inv_r3) * gain
        # B = a5 r - m / r^3;  grad_p(B . n) = G n = c1 r + a5 n + b5 m (G symmetric)
        c1 = 3.0 * mn * inv_r5 - 5.0 * a5 * rn * inv_r2
        gb = np.empty((len(r), 6))
        gb[:, :3] = c1[:, None] * r + a5[:, None] * nn + b5[:, None] * m_rows
        gb[:, 3:] = a5[:, None] * r - inv_r3[:, None] * m_rows
        # d/dw = (w x Gn) + (n x B) with (a x b) = b @ skew(a)^T, per receive coil;
        # skew_map (6, 18) maps [w, n] (S, 6) to the stacked [skew(w)^T; skew(n)^T] (S, 6, 3)
        jw = np.matmul(gb.reshape(s_n, k_n, 6), (wn @ self._skew_map).reshape(s_n, 6, 3)).reshape(-1, 3)
        if self.dof == 5:
            jw = jw @ rot[:, :2]
        scale = (gain * w_flat)[:, None]
        jac = np.concatenate([gb[:, :3] * scale, jw * scale], axis=1)
        e = (volt - v_flat) * w_flat
        return jac, e, float(e @ e)

    def _lm_one(self, t: np.ndarray, rot: np.ndarray, vm: np.ndarray, wts: np.ndarray):
        """Gauss-Newton with Levenberg-Marquardt fallback for one pose (the warm-start fast path).

        The same update as `_lm`. A step below tolerance is taken without evaluating the model again
        (it cannot change the cost measurably), so a warm solve costs ~2-3 model evaluations.

        Returns:
            t (3,), R (3, 3), cost, converged, iterations.
        """
        w_flat = wts.reshape(-1)
        v_flat = vm.reshape(-1)
        five = self.dof == 5
        tol_rad = self.tol_mm * 1e-2

        def evaluate(t, rot):
            return self._evaluate_one(t, rot, v_flat, w_flat)

        jac, e, cost = evaluate(t, rot)
        lam = 0.0
        converged = False
        it = 0
        for it in range(1, self.max_iter + 1):
            a_mat = jac.T @ jac
            g_vec = jac.T @ e
            if lam > 0:
                a_mat = a_mat + lam * np.diag(np.diag(a_mat) + 1e-12 * np.trace(a_mat))
            _, step, info = dposv(a_mat, g_vec)  # Cholesky solve of the normal equations (~3 us)
            if info != 0:
                lam = max(lam * 10.0, 1e-3)
                if lam > 1e10:
                    break
                continue
            step = -step
            dt = step[:3]
            dw = rot[:, :2] @ step[3:] if five else step[3:]
            t_new = t + dt
            rot_new = exp_so3_one(dw) @ rot
            if math.sqrt(dt @ dt) < self.tol_mm and math.sqrt(dw @ dw) < tol_rad:
                t, rot, converged = t_new, rot_new, True  # a step this small cannot change the cost
                break
            jac_n, e_n, cost_n = evaluate(t_new, rot_new)
            if cost_n <= cost:
                stalled = cost - cost_n <= self.ftol * cost  # large residual (distortion): linear convergence
                t, rot, jac, e, cost = t_new, rot_new, jac_n, e_n, cost_n
                lam = 0.0 if lam <= 1e-3 else lam * 0.1
                if stalled:
                    converged = True
                    break
            else:
                lam = max(lam * 10.0, 1e-3)
                if lam > 1e10:
                    break
        return t, rot, cost, converged, it

    def _weights(self, vm: np.ndarray) -> np.ndarray:
        return 1.0 / self.noise.sigma(vm)

    def _quality(self, cost) -> np.ndarray:
        return np.sqrt(np.asarray(cost) / max(self.n_meas - self.dof, 1))

    def _canonical(self, t: np.ndarray, rot: np.ndarray) -> np.ndarray:
        if self.dof == 5:
            rot = shortest_arc_rotation(rot[..., :, 2])
        out = np.zeros(t.shape[:-1] + (4, 4))
        out[..., :3, :3] = rot
        out[..., :3, 3] = t
        out[..., 3, 3] = 1.0
        return out

    # ------------------------------------------------------------------ cold start
    def grid_candidates(self, voltages, n: int | None = None) -> np.ndarray:
        """Cold-start seeds: the `n` (default `n_candidates`) best grid poses for measured voltages (S, K).

        At every grid point each coil's axis follows from the linear least squares
        `min_n sum_i w_i^2 (gain B_i(p) . n - V_i)^2`, normalised to unit length before the grid point
        is scored; the coil offsets (~1 mm) are ignored here.

        Returns:
            (n_candidates, 4, 4) seed poses `tracker_from_sensor`, best first.
        """
        vm = check_shape(voltages, "S K", name="voltages")
        w2 = self._weights(vm) ** 2  # (S, K)
        bg = self._grid_b  # (G, K, 3)
        normal = np.einsum("sk,gki,gkj->gsij", w2, bg, bg)  # (G, S, 3, 3)
        rhs = np.einsum("sk,gki,sk->gsi", w2, bg, vm)
        axes = np.linalg.solve(normal + 1e-12 * np.eye(3), rhs[..., None])[..., 0]  # (G, S, 3)
        # score with unit axes: a free-length axis would explain a near sensor from far away
        axes = axes / np.maximum(np.linalg.norm(axes, axis=-1, keepdims=True), 1e-300)
        pred = np.einsum("gki,gsi->gsk", bg, axes)
        res = np.einsum("sk,gsk->g", w2, (pred - vm) ** 2)
        best = np.argsort(res)[: self.n_candidates if n is None else int(n)]
        n_est = axes[best]
        if self.dof == 5:
            rot = shortest_arc_rotation(n_est[:, 0])
        else:
            # Kabsch: R minimising sum_s |R a_s - n_s|^2
            h = np.einsum("si,csj->cij", self._a, n_est)
            u, _, vt = np.linalg.svd(h)
            d = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
            fix = np.ones((len(best), 3))
            fix[:, 2] = d
            rot = np.swapaxes(vt, -1, -2) @ (fix[:, :, None] * np.swapaxes(u, -1, -2))
        return make_transform(rot, self._grid[best])

    # ------------------------------------------------------------------ public solves
    def solve(self, voltages, initial=None, check: bool = True) -> EMSolution:
        """Solve one pose.

        Args:
            voltages: (S, K) measured voltages (S coils, K transmitters).
            initial: (4, 4) warm start (e.g. the previous solution) or None for a cold start.
            check: validate the inputs (the tracker's hot loop passes False).

        Returns:
            EMSolution (quality = normalised residual).

        Raises:
            ShapeError: wrong shapes or non-finite inputs (with `check`).
        """
        if check:
            vm = check_shape(voltages, "S K", name="voltages")
            if vm.shape != (self.sensor.n_coils, self.generator.n_coils):
                raise ShapeError(
                    f"voltages: expected shape ({self.sensor.n_coils}, {self.generator.n_coils}), got {vm.shape}"
                )
            if initial is not None:
                initial = check_shape(initial, "4 4", name="initial")
        else:
            vm = voltages
        cold = initial is None
        seeds = self.grid_candidates(vm) if cold else initial[None]
        if self.method == "scipy":
            sols = [self._solve_scipy(vm, s) for s in seeds]
            k = int(np.argmin([s[2] for s in sols]))
            t, rot, cost, conv, it = sols[k]
        elif not cold:
            t, rot, cost, conv, it = self._lm_one(seeds[0, :3, 3], seeds[0, :3, :3], vm, self._weights(vm))
        else:
            t, rot, cost, conv, it = self._cold(vm, seeds)
            n = self.n_candidates
            while not self._quality(cost) <= COLD_RETRY_QUALITY and n < COLD_MAX_SEEDS:
                # a poor fit from the best grid seeds: near the generator the field changes faster than the grid
                # step, so the right basin may rank lower; refine 4x as many seeds (up to COLD_MAX_SEEDS)
                n *= 4
                more = self._cold(vm, self.grid_candidates(vm, n))
                if more[2] < cost:
                    t, rot, cost, conv, it = more
            if not conv:  # the basin is found; polish with the warm solve's own stopping rule
                polished = self._lm_one(t, rot, vm, self._weights(vm))
                if polished[3] and polished[2] <= cost * (1.0 + 1e-6) + 1e-18:
                    t, rot, cost, conv, it = polished[0], polished[1], polished[2], polished[3], it + polished[4]
        pose = self._canonical(t, rot)
        ok = bool(conv) and math.isfinite(cost) and bool(np.isfinite(pose).all())
        return EMSolution(pose, math.sqrt(cost / max(self.n_meas - self.dof, 1)), ok, int(it), cold)

    def _cold(self, vm, seeds):
        """LM from every seed at once; the lowest-cost result (t, rot, cost, converged, iterations)."""
        nb = len(seeds)
        t, rot, cost, conv, it = self._lm(
            seeds[:, :3, 3].copy(), seeds[:, :3, :3].copy(), np.broadcast_to(vm, (nb,) + vm.shape),
            np.broadcast_to(self._weights(vm), (nb,) + vm.shape), tol_mm=self.tol_mm * 1e-2,
        )  # (a cold start is rare and dominated by the grid: converge tighter)
        k = int(np.nanargmin(np.where(np.isfinite(cost), cost, np.inf))) if np.any(np.isfinite(cost)) else 0
        return t[k], rot[k], cost[k], conv[k], it[k]

    def solve_batch(self, voltages, initial) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Many independent warm-started solves at once (vectorised LM).

        Args:
            voltages: (N, S, K) measured voltages.
            initial: (N, 4, 4) warm starts.

        Returns:
            tracker_from_sensor (N, 4, 4), quality (N,), converged (N,) bool.
        """
        vm = check_shape(voltages, "N S K", name="voltages")
        init = check_shape(initial, "N 4 4", name="initial")
        if len(init) != len(vm):
            raise ShapeError(f"initial: expected {len(vm)} poses to match voltages, got {len(init)}")
        t, rot, cost, conv, _ = self._lm(init[:, :3, 3].copy(), init[:, :3, :3].copy(), vm, self._weights(vm))
        return self._canonical(t, rot), self._quality(cost), conv & np.isfinite(cost)

    # ------------------------------------------------------------------ scipy reference
    def _solve_scipy(self, vm: np.ndarray, seed: np.ndarray):
        from scipy.optimize import least_squares

        t0, r0 = seed[:3, 3].copy(), seed[:3, :3].copy()
        wts = self._weights(vm)
        basis = r0[:, :2] if self.dof == 5 else np.eye(3)

        def pose(x):
            return t0 + x[:3], exp_so3(basis @ x[3:]) @ r0

        def fun(x):
            t, rot = pose(x)
            volt, _, _ = self._model_jac(t[None], rot[None])
            return ((volt[0] - vm) * wts).ravel()

        def jac(x):
            t, rot = pose(x)
            _, jt, jw = self._model_jac(t[None], rot[None])
            jl = left_jacobian_so3(basis @ x[3:]) @ basis
            jrot = np.einsum("skj,jb->skb", jw[0], jl)
            return (np.concatenate([jt[0], jrot], axis=-1) * wts[..., None]).reshape(self.n_meas, -1)

        x0 = np.zeros(3 + basis.shape[1])
        res = least_squares(fun, x0, jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
        t, rot = pose(res.x)
        return t, rot, float(2.0 * res.cost), bool(res.success), int(res.nfev)
