"""The phantom geometry against the paper's equations."""

import numpy as np
import pytest

from ctbundle.phantoms import _geometry as g

D, R0, L0 = 2.5, 20.0, 110.0


def test_hyperboloid_length_eq11():
    theta = np.radians(100)
    assert g.hyperboloid_length(L0, R0, theta) == pytest.approx(np.sqrt(L0**2 - 4 * R0**2 * np.sin(theta / 2) ** 2))
    assert g.hyperboloid_length(L0, R0, 0.0) == pytest.approx(L0)
    with pytest.raises(ValueError, match="cannot span"):
        g.hyperboloid_length(30.0, R0, np.pi)


def test_contact_angle_two_filaments_touch_at_half_diameter():
    # two straight filaments meet at the waist, 2 R_0 cos(theta/2) apart: R_c = d/2
    tc = g.contact_angle(2, D, R0, L0)
    assert np.cos(tc / 2) == pytest.approx(D / (2 * R0), rel=1e-6)


def test_contact_angle_xray_apparatus_n16_near_140_degrees():
    # the paper observes theta_c of about 140 deg for n = 16 in the scaled-down apparatus
    assert np.degrees(g.contact_angle(16, D, R0, L0)) == pytest.approx(140, abs=2)
    # and near 180 deg for the 25 mm clamps with few filaments
    assert np.degrees(g.contact_angle(4, D, 25.0, 168.0)) > 170


def test_contact_angle_grows_as_filaments_get_fewer():
    angles = [g.contact_angle(n, D, R0, L0) for n in (2, 4, 8, 16)]
    assert np.all(np.diff(angles) < 0)


def test_ring_radius_limits():
    assert g.ring_radius(2, D, 0.2) == pytest.approx(D / 2, rel=1e-6)
    # many filaments: circumference n d / cos(phi) (touch along the long ellipse axes)
    n, omega = 40, 0.05
    r = g.ring_radius(n, D, omega)
    phi = np.arctan(omega * r)
    assert 2 * np.pi * r == pytest.approx(n * D / np.cos(phi), rel=0.01)


def _geometry(n=16, theta=720, **kw):
    return g.resolve_geometry(n, np.radians(theta), d=D, R_0=R0, L_0=L0, rng=np.random.default_rng(1), **kw)


def test_bundled_geometry_follows_eq2_and_straight_fanouts():
    geo = _geometry()
    assert geo.bundled and geo.packing == "disordered"
    assert geo.omega_B == pytest.approx((geo.theta - geo.theta_c) / geo.L_B)
    lines = g.sample_centrelines(geo, 0.05)
    bend = 3 * geo.junction_mm  # the path bends smoothly this close to a junction
    assert 0 < geo.junction_mm <= D
    for i in range(geo.n):
        incl = lines.inclination[i]
        s_lo, s_hi = geo.exits(i)
        s = lines.points[i][:, 0]
        away = (np.abs(s - s_lo) > bend) & (np.abs(s - s_hi) > bend)
        helix = lines.region[i] == 1
        np.testing.assert_allclose(np.tan(incl[helix & away]), geo.omega_B * lines.radius[i][helix & away],
                                   rtol=1e-6)
        assert s_lo <= -geo.L_B / 2 and s_hi >= geo.L_B / 2
        for reg, s_exit in ((0, s_lo), (2, s_hi)):
            fan = (lines.region[i] == reg) & away
            clamp = lines.points[i][0 if reg == 0 else -1]
            # the straight part points at where the helix ends: the exit point of the unbent path
            psi_exit = geo.psi0[i] + geo.omega_B * s_exit
            r = geo.radius(i, s_exit)
            exit_point = np.array([s_exit, r * np.sin(psi_exit), r * np.cos(psi_exit)])
            tan_alpha = np.hypot(*(clamp - exit_point)[1:]) / (geo.L / 2 - abs(s_exit))
            np.testing.assert_allclose(np.tan(incl[fan]), tan_alpha, rtol=1e-6)  # one straight segment
            # close to the tangent-entry estimate of the paper, Eq. (9), for this compact bundle
            paper = np.arctan(2 * np.sqrt(R0**2 - r**2) / (geo.L - 2 * abs(s_exit)))
            assert abs(np.degrees(incl[fan][0] - paper)) < 6.0
        # the path is continuous and reaches the clamp circle at both ends
        steps = np.linalg.norm(np.diff(lines.points[i], axis=0), axis=1)
        assert steps.max() < 0.2
        assert lines.radius[i][0] == pytest.approx(R0) and lines.radius[i][-1] == pytest.approx(R0)
        assert lines.points[i][0, 0] == pytest.approx(-geo.L / 2) and lines.points[i][-1, 0] == pytest.approx(geo.L / 2)


def test_clamps_are_uniform_and_turned_by_theta():
    geo = _geometry(n=8, theta=540)
    lines = g.sample_centrelines(geo, 0.05)
    gaps = np.diff(np.sort(np.mod(lines.clamp_angle_low, 2 * np.pi)))
    np.testing.assert_allclose(gaps, 2 * np.pi / 8, atol=1e-9)
    np.testing.assert_allclose(lines.clamp_angle_high - lines.clamp_angle_low, geo.theta, atol=1e-12)


@pytest.mark.slow
def test_filaments_never_pass_through_each_other():
    # inner filaments stay in the helix until the outer fan-outs have spread (staggered exits), and
    # fan-outs that still cross are bent around each other (straight: 0.94 mm apart for 16 at 720 deg)
    for n, theta, seed in ((8, 720, 1), (16, 360, 2), (16, 720, 3)):
        geo = g.resolve_geometry(n, np.radians(theta), d=D, R_0=R0, L_0=L0, rng=np.random.default_rng(seed))
        lines = g.separate_fanouts(g.sample_centrelines(geo, 0.05), geo, (-geo.L / 2, geo.L / 2))
        assert g.min_separation(lines, region=None) >= 0.9 * D  # pressed up to 0.1 d at the junctions: measured 0.90-0.98 D


@pytest.mark.slow
def test_bundle_packing_apart_in_3d():
    # two helices at different radii are closer somewhere along the axis than in the slice
    from ctbundle.phantoms import helix_gaps

    for n, theta, seed in ((16, 720, 3), (24, 1080, 1)):
        geo = g.resolve_geometry(n, np.radians(theta), d=D, R_0=R0, L_0=L0, max_inclination=np.radians(50),
                                 rng=np.random.default_rng(seed))
        pos = np.column_stack([geo.r0 * np.sin(geo.psi0), geo.r0 * np.cos(geo.psi0)])
        gap, _, _ = helix_gaps(pos, np.full((n, n), D), geo.omega_B, 2.5 * D)
        assert gap.min() > -0.01 * D
        assert np.sort(gap)[n] < 0.05 * D  # jammed: many pairs touch


def test_ring_is_uniform_tangent_and_twists_by_theta():
    geo = _geometry(n=4, theta=720)
    assert geo.packing == "ring"
    lines = g.sample_centrelines(geo, 0.05)
    np.testing.assert_allclose(lines.clamp_angle_high - lines.clamp_angle_low, geo.theta, atol=1e-12)
    gaps = np.diff(np.sort(np.mod(lines.clamp_angle_low, 2 * np.pi)))
    np.testing.assert_allclose(gaps, np.pi / 2, atol=1e-9)
    for i in range(4):
        # the ring enters tangentially up to the small difference between the ring of touching helices
        # and the contact ring of straight filaments that defines theta_c
        helix = np.flatnonzero(lines.region[i] == 1)
        entry, clamp = lines.points[i][helix[-1], 1:], lines.points[i][-1, 1:]
        off = np.degrees(np.arcsin(abs(np.dot(clamp - entry, entry)) / np.linalg.norm(clamp - entry) / np.linalg.norm(entry)))
        assert off < 0.5
    assert np.all(geo.exit_low == 0) and np.all(geo.exit_high == 0)
    # neighbours touch: closest approach between axes equals d (a few per cent less where the
    # path bends into the fan-outs)
    assert g.min_separation(lines) == pytest.approx(D, rel=0.05)


def test_before_contact_lines_lie_on_the_hyperboloid():
    theta = np.radians(120)
    geo = _geometry(theta=120)
    assert not geo.bundled
    assert geo.L == pytest.approx(g.hyperboloid_length(L0, R0, theta))
    lines = g.sample_centrelines(geo, 0.05)
    for r in lines.radius:
        assert r.min() == pytest.approx(R0 * np.cos(theta / 2), rel=1e-4)
    np.testing.assert_allclose(np.tan(lines.inclination[0]), 2 * R0 * np.sin(theta / 2) / geo.L, rtol=1e-9)


@pytest.mark.slow
def test_disordered_packing_is_compact_and_seeded():
    geo = _geometry(n=16)
    geo2 = _geometry(n=16)
    np.testing.assert_array_equal(geo.r0, geo2.r0)
    geo3 = g.resolve_geometry(16, np.radians(720), d=D, R_0=R0, L_0=L0, rng=np.random.default_rng(2))
    assert not np.allclose(np.sort(geo.r0), np.sort(geo3.r0))
    # compact: radius of gyration close to a dense disc of 16 ellipses, well below the ring
    R_g = np.sqrt(np.mean(geo.r0**2))
    ring = 16 * D / (2 * np.pi)  # the contact ring of untwisted sections
    assert R_g < 0.75 * ring
    # no two cross-sections overlap in the plane perpendicular to the axis
    pos = np.column_stack([geo.r0 * np.sin(geo.psi0), geo.r0 * np.cos(geo.psi0)])
    dist = np.hypot(*(pos[None] - pos[:, None]).transpose(2, 0, 1))
    np.fill_diagonal(dist, np.inf)
    assert dist.min() >= 0.999 * D


def test_migration_changes_radius_slowly_and_keeps_eq2_twist():
    geo = _geometry(n=8, theta=720, migration_amplitude=0.6, migration_wavelength=15.0)
    s = np.linspace(-geo.L_B / 2, geo.L_B / 2, 500)
    for i in range(geo.n):
        r = geo.radius(i, s)
        assert np.ptp(r) <= 2 * 0.6 + 1e-9 and r.min() > 0
    lines = g.sample_centrelines(geo, 0.05)
    i = 0
    s_lo, s_hi = geo.exits(i)
    s = lines.points[i][:, 0]
    bundle = (lines.region[i] == 1) & (s > s_lo + 3 * geo.junction_mm) & (s < s_hi - 3 * geo.junction_mm)
    p = lines.points[i][bundle]
    psi = np.unwrap(np.arctan2(p[:, 1], p[:, 2]))
    np.testing.assert_allclose(np.gradient(psi, p[:, 0]), geo.omega_B, rtol=1e-3)


def test_bad_geometry_is_refused():
    with pytest.raises(ValueError, match="too short"):
        g.resolve_geometry(16, np.radians(3000), d=D, R_0=R0, L_0=L0, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="no ring of 16"):
        g.ring_radius(16, D, 0.3)
    with pytest.raises(ValueError, match="do not fit"):
        g.contact_angle(60, D, 5.0, L0)
