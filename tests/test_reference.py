"""The exact references against independent solutions: a finite-difference solve of the 1-D diffusion
equation for the Couette / Poiseuille series, limits t -> 0 and t -> infinity, Taylor-Green identities."""
import math

import numpy as np
import pytest

from sphcore import reference as ref

L, NU, V0, F = 1e-3, 1e-6, 1.25e-5, 2e-4
#: max |series - finite difference| / velocity scale (Crank-Nicolson, 200 cells, 2000 steps: O(1e-5))
FD_TOL = 2e-4
#: series at large t against the steady profile, relative
STEADY_TOL = 1e-10
#: series at t = 0 (interior points, many terms) against the initial state, relative to the scale
INITIAL_TOL = 5e-3


def diffusion_fd(t_end, *, top=0.0, force=0.0, nu=NU, n=200, steps=2000):
    """Crank-Nicolson solve of u_t = nu u_yy + force on [0, L], u(0) = 0, u(L) = top, u(y, 0) = 0.
    Returns (y nodes, u)."""
    y = np.linspace(0.0, L, n + 1)
    dy = y[1] - y[0]
    dt = t_end / steps
    m = n - 1
    r = nu * dt / dy**2
    A = np.diag(np.full(m, 1 + r)) + np.diag(np.full(m - 1, -r / 2), 1) + np.diag(np.full(m - 1, -r / 2), -1)
    B = np.diag(np.full(m, 1 - r)) + np.diag(np.full(m - 1, r / 2), 1) + np.diag(np.full(m - 1, r / 2), -1)
    bc = np.zeros(m)
    bc[-1] = r * top  # (r/2) top from both time levels
    u = np.zeros(m)
    Ainv_B = np.linalg.solve(A, B)
    Ainv_c = np.linalg.solve(A, bc + dt * force)
    for _ in range(steps):
        u = Ainv_B @ u + Ainv_c
    return y, np.concatenate([[0.0], u, [top]])


@pytest.mark.parametrize("t", [0.01, 0.05, 0.2])
def test_couette_series_matches_finite_difference(t):
    y, u_fd = diffusion_fd(t, top=V0)
    u = ref.couette_velocity(y, t, L, V0, NU)
    err = np.abs(u - u_fd).max() / V0
    print(f"Couette t={t}: max |series - FD| / V0 = {err:.2e} (tol {FD_TOL})")
    assert err < FD_TOL


@pytest.mark.parametrize("t", [0.01, 0.05, 0.2])
def test_poiseuille_series_matches_finite_difference(t):
    y, u_fd = diffusion_fd(t, force=F)
    u = ref.poiseuille_velocity(y, t, L, F, NU)
    scale = F * L**2 / (8 * NU)
    err = np.abs(u - u_fd).max() / scale
    print(f"Poiseuille t={t}: max |series - FD| / v_max = {err:.2e} (tol {FD_TOL})")
    assert err < FD_TOL


def test_steady_limits():
    y = np.linspace(0, L, 51)
    ec = np.abs(ref.couette_velocity(y, 50.0, L, V0, NU) - V0 * y / L).max() / V0
    ep = np.abs(ref.poiseuille_velocity(y, 50.0, L, F, NU) - ref.poiseuille_steady(y, L, F, NU)).max()
    ep /= F * L**2 / (8 * NU)
    print(f"steady limits: Couette {ec:.1e}, Poiseuille {ep:.1e} (tol {STEADY_TOL})")
    assert ec < STEADY_TOL and ep < STEADY_TOL
    assert ref.poiseuille_steady(L / 2, L, F, NU) == pytest.approx(F * L**2 / (8 * NU), rel=1e-12)


def test_initial_state():
    y = np.linspace(0.1 * L, 0.9 * L, 9)
    ec = np.abs(ref.couette_velocity(y, 0.0, L, V0, NU, n_terms=20000)).max() / V0
    ep = np.abs(ref.poiseuille_velocity(y, 0.0, L, F, NU, n_terms=200)).max() / (F * L**2 / (8 * NU))
    print(f"t = 0: Couette {ec:.1e}, Poiseuille {ep:.1e} (tol {INITIAL_TOL})")
    assert ec < INITIAL_TOL and ep < INITIAL_TOL
    # boundary values at any time
    for t in (0.0, 0.01, 1.0):
        assert ref.couette_velocity(0.0, t, L, V0, NU) == pytest.approx(0.0, abs=1e-18)
        assert ref.couette_velocity(L, t, L, V0, NU) == pytest.approx(V0, rel=1e-9)
        assert abs(ref.poiseuille_velocity(L, t, L, F, NU)) < 1e-15


def test_poiseuille_early_time_is_plug_flow():
    """Far from the walls the fluid first accelerates uniformly: v = F t."""
    t = 1e-3
    v = ref.poiseuille_velocity(L / 2, t, L, F, NU)
    print(f"Poiseuille mid-channel at t={t}: {v:.6e} vs F t = {F * t:.6e}")
    assert v == pytest.approx(F * t, rel=1e-9)


def test_taylor_green_identities():
    """The velocity field is divergence-free, decays at 2 nu k^2, and its kinetic energy at 4 nu k^2."""
    n, Lb, U, nu, rho0 = 64, 1.0, 1.0, 0.01, 1000.0
    xs = (np.arange(n) + 0.5) / n * Lb
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    t = 0.3
    u, v = ref.taylor_green_velocity(X, Y, t, U, Lb, nu)
    k = 2 * math.pi / Lb
    # spectral divergence
    kk = np.fft.fftfreq(n, d=Lb / n) * 2 * math.pi
    div = np.fft.ifft2(1j * kk[:, None] * np.fft.fft2(u) + 1j * kk[None, :] * np.fft.fft2(v)).real
    ke = 0.5 * rho0 * np.mean(u**2 + v**2) * Lb**2
    ke_exact = ref.taylor_green_kinetic_energy(t, U, Lb, nu, rho0)
    print(f"TGV: max |div u| = {np.abs(div).max():.1e}; KE {ke:.6f} vs {ke_exact:.6f}")
    assert np.abs(div).max() < 1e-10
    assert ke == pytest.approx(ref.taylor_green_kinetic_energy(t, U, Lb, nu, rho0), rel=1e-12)
    assert ref.taylor_green_decay_rate(Lb, nu) == pytest.approx(4 * nu * k * k)
    # the pressure balances the steady Euler momentum equation: grad p = -rho (u . grad) u at t = 0
    p = ref.taylor_green_pressure(X, Y, 0.0, U, Lb, nu, rho0)
    dpdx = np.fft.ifft2(1j * kk[:, None] * np.fft.fft2(p)).real
    u0, v0 = ref.taylor_green_velocity(X, Y, 0.0, U, Lb, nu)
    dudx = np.fft.ifft2(1j * kk[:, None] * np.fft.fft2(u0)).real
    dudy = np.fft.ifft2(1j * kk[None, :] * np.fft.fft2(u0)).real
    res = np.abs(dpdx + rho0 * (u0 * dudx + v0 * dudy)).max() / (rho0 * U * U * k)
    print(f"TGV pressure balance residual {res:.1e}")
    assert res < 1e-10


def test_hydrostatic_and_ritter():
    assert ref.hydrostatic_pressure(0.0, 2.0, 1000.0, 9.81) == pytest.approx(1000 * 9.81 * 2.0)
    assert ref.hydrostatic_pressure(3.0, 2.0) == 0.0
    assert ref.ritter_front(0.0, 0.25, 0.5) == 0.25
    assert ref.ritter_front(1.0, 0.25, 0.5, 9.81) == pytest.approx(0.25 + 2 * math.sqrt(9.81 * 0.5))


def test_relative_l2():
    assert ref.relative_l2([1.0, 2.0], [1.0, 2.0]) == 0.0
    assert ref.relative_l2([0.0, 0.0], [3.0, 4.0]) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        ref.relative_l2([1.0], [0.0])


def test_wall_pressure_experiments_are_ordered_and_named():
    """Each series: its sensor height inside the column, T sorted, the surge's first arrival (P > 0.2) after
    Ritter's frictionless front could reach the wall (T = 3.366 / 2 from rest) and before T = 3.5, and a
    quasi-steady run-up level of the order of the hydrostatic head."""
    t_ritter = (ref.DAM_BREAK_WALL_GEOMETRY["tank_length"] - ref.DAM_BREAK_WALL_GEOMETRY["column_width"]) / 2
    for src in ref.DAM_BREAK_WALL_PRESSURE_EXPERIMENTS:
        y, t, p = ref.dam_break_wall_pressure_experiment(src)
        assert 0 < y < 1 and len(t) == len(p) > 20
        assert np.all(np.diff(t) >= 0)
        arrival = t[np.argmax(p > 0.2)]
        assert t_ritter < arrival < 3.5, (src, arrival)
        late = (t > 3.3) & (t < 5.3)
        assert 0.3 < p[late].mean() < 1.0
    with pytest.raises(ValueError, match="source must be one of"):
        ref.dam_break_wall_pressure_experiment("nope")
