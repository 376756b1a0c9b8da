"""B-mode simulator: geometry, bone reflection law vs tilt, shadow, speckle, ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from usacq.geometry import transform_points
from usacq.sim.bmode.probe import ProbeModel
from usacq.sim.bmode.psf import Pulse, hilbert_envelope, rf_line
from usacq.sim.bmode.raycast import MeshCaster
from usacq.sim.bmode.reflection import ReceiveAperture, surface_echo
from usacq.sim.scenes import load_scene, scene_from_dict
from usacq.sim.ultrasound import (
    BModeConfig,
    LayerAcoustics,
    UltrasoundSimulator,
    bone_facing_point,
    contact_pose,
)

TOP = 0.05  # gel surface above the scene origin, m
PLATE_DEPTH = 0.02  # bone plate top below the surface, m
SMALL = BModeConfig(height=128, width=192, lines=96)
TILTS = (0, 5, 10, 15, 20)


def gel_scene(plate_depth: float | None = PLATE_DEPTH, tilt_deg: float = 0.0):
    """Flat gel-wax block (surface tilted by ``tilt_deg``), optionally with a flat bone plate."""
    bones = []
    if plate_depth is not None:
        bones = [
            {
                "name": "plate",
                "type": "tilted_box",
                "center": [0.0, 0.0, TOP - plate_depth - 0.005],
                "extents": [0.12, 0.08, 0.01],
                "tilt_deg": tilt_deg,
            }
        ]
    return scene_from_dict(
        {
            "name": "plate",
            "kind": "phantom",
            "placement": {"origin": [0.55, 0.0, 0.10], "yaw_deg": 90.0},
            "surface": {
                "type": "tilted_plane",
                "top": TOP,
                "tilt_deg": tilt_deg,
                "size": [0.15, 0.10, 0.05],
            },
            "grid": {
                "x": [-0.07, 0.07],
                "y": [-0.045, 0.045],
                "spacing": 0.002,
                "depth_spacing": 0.004,
            },
            "tissue": {
                "max_depth": 0.06,
                "layers": [{"name": "gel_wax", "thickness": math.inf, "youngs_modulus": 150e3}],
            },
            "bones": bones,
            "contact": {"xy": [0.0, 0.0]},
        }
    )


@pytest.fixture(scope="module")
def plate():
    scene = gel_scene()
    return scene, UltrasoundSimulator(scene, "linear", SMALL, seed=3)


@pytest.fixture(scope="module")
def forearm():
    scene = load_scene("forearm")
    sim = UltrasoundSimulator(scene, "linear", SMALL, seed=1)
    return scene, sim, bone_facing_point(scene)


def bone_line_contrast(frame) -> float:
    """Mean over bone columns of (peak grey in the full-bone band - mean grey 1-4 mm above)."""
    m = frame.full_bone_mask & frame.coupled[None, :]
    cols = np.flatnonzero(m.any(axis=0))
    assert cols.size > 0
    dy = frame.pixel_spacing[1]
    lo, hi = int(round(4e-3 / dy)), int(round(1e-3 / dy))
    out = []
    for c in cols:
        r = int(frame.full_bone_rows[c])
        peak = frame.image[m[:, c], c].max()
        above = frame.image[max(0, r - lo) : max(1, r - hi), c].mean()
        out.append(float(peak) - float(above))
    return float(np.mean(out))


def bone_line_intensity(frame, dynamic_range: float = 60.0) -> float:
    """Mean display intensity (grey mapped back to linear power) in the full-bone band."""
    m = frame.full_bone_mask & frame.coupled[None, :]
    grey = frame.image[m].astype(np.float64)
    return float(np.mean(10.0 ** ((grey * dynamic_range / 255.0 - dynamic_range) / 10.0)))


# ---------------------------------------------------------------- geometry


def test_probe_presets_match_the_paper_probes():
    lin, cvx = ProbeModel.linear_l14_5(), ProbeModel.convex_c5_2()
    assert lin.aperture == pytest.approx(0.0384)
    assert cvx.radius == 0.06 and math.degrees(cvx.field_of_view) == pytest.approx(57.3, abs=0.5)
    b = lin.beams(8, 3, 7.5e6)
    assert np.allclose(b.directions, [0, 0, 1]) and np.allclose(b.origins[:, 1:], 0)
    c = cvx.beams(9, 3, 3.5e6)
    # convex lines start on the arc and are normal to it
    centre = np.array([0.0, 0.0, -cvx.radius])
    assert np.allclose(np.linalg.norm(c.origins - centre, axis=1), cvx.radius)
    radial = (c.origins - centre) / cvx.radius
    assert np.allclose(c.directions, radial)
    assert np.allclose(c.sub_weights.sum(), 1.0) and c.center_ray == 1


def test_image2tcp_maps_pixels_to_tcp_points(plate):
    _, sim = plate
    g = sim.grid
    i2t = g.image2tcp
    assert np.allclose(i2t[:3, :3].T @ i2t[:3, :3], np.eye(3)) and np.linalg.det(i2t[:3, :3]) > 0
    # image x = x_tcp, image y = z_tcp (depth)
    assert np.allclose(i2t[:3, 0], [1, 0, 0]) and np.allclose(i2t[:3, 1], [0, 0, 1])
    f = sim.frame(contact_pose(plate[0], 0.0))
    pts = f.pixel_to_tcp([0, g.height - 1, 0], [0, g.width - 1, g.width - 1])
    half = 0.5 * sim.probe.aperture
    assert pts[0] == pytest.approx([-half + 0.5 * g.dx, 0.0, 0.5 * g.dy])
    assert pts[1] == pytest.approx([half - 0.5 * g.dx, 0.0, sim.depth - 0.5 * g.dy])
    assert np.allclose(g.tcp_to_pixel(pts), [[0, 0], [g.height - 1, g.width - 1], [0, g.width - 1]])


def test_flat_bone_at_known_depth_appears_at_the_right_rows(plate):
    scene, sim = plate
    f = sim.frame(contact_pose(scene, 0.0))  # face on the surface, probe along the normal
    g = sim.grid
    expected = (PLATE_DEPTH - g.z0) / g.dy
    assert np.all(np.abs(f.bone_rows - expected) < 1e-6)
    # the brightest pixel of each column is the bone echo (its leading edge at most 2 rows late)
    peak = np.argmax(f.image, axis=0)
    assert np.all((peak >= expected - 1) & (peak <= expected + 3))
    # pixels of the ground-truth curve map onto the plate in the base frame
    cols = np.arange(0, g.width, 17)
    p_base = transform_points(f.tcp2base, f.pixel_to_tcp(f.bone_rows[cols], cols))
    plate_top = scene.scene2base[2, 3] + TOP - PLATE_DEPTH
    assert np.allclose(p_base[:, 2], plate_top, atol=1e-6)


def test_bone_rows_follow_a_tilted_plate_through_image2base():
    scene = gel_scene(tilt_deg=10.0)
    sim = UltrasoundSimulator(scene, "linear", SMALL, seed=3)
    pose = contact_pose(scene, 0.002, in_plane=math.radians(8.0))  # plate 8 deg in the image
    f = sim.frame(pose)
    cols = np.flatnonzero(np.isfinite(f.full_bone_rows))
    assert cols.size > 0.9 * sim.grid.width
    rows = f.full_bone_rows[cols]
    slope = np.polyfit(cols * f.pixel_spacing[0], rows * f.pixel_spacing[1], 1)[0]
    assert math.degrees(math.atan(slope)) == pytest.approx(8.0, abs=0.3)
    # back in the scene frame every curve point lies on the plate plane
    pts = transform_points(
        scene.base2scene @ f.image2base,
        np.column_stack(
            [cols * f.pixel_spacing[0], rows * f.pixel_spacing[1], np.zeros(cols.size)]
        ),
    )
    n = np.array([math.sin(math.radians(10)), 0.0, math.cos(math.radians(10))])
    c = np.array([0.0, 0.0, TOP - PLATE_DEPTH - 0.005]) + 0.005 * n  # on the plate's top face
    assert np.allclose((pts - c) @ n, 0.0, atol=2e-5)


def test_pushing_the_probe_moves_the_rigid_bone_up_and_compresses_tissue(forearm):
    scene, sim, p = forearm
    f1 = sim.frame(contact_pose(scene, 0.001, point=p))
    f4 = sim.frame(contact_pose(scene, 0.004, point=p))
    rows = np.nanmedian(f1.full_bone_rows) - np.nanmedian(f4.full_bone_rows)
    shift = rows * f1.pixel_spacing[1]
    assert shift == pytest.approx(0.003, abs=2e-4)


def test_convex_probe_fan_and_depth():
    scene = gel_scene(plate_depth=0.045)
    sim = UltrasoundSimulator(scene, "convex", BModeConfig(height=128, width=160, lines=96), seed=2)
    f = sim.frame(contact_pose(scene, 0.004))
    g = sim.grid
    assert not g.inside[0, 0] and not g.inside[-1, 0] and g.inside[g.height // 2, g.width // 2]
    assert np.all(f.image[~g.inside] == 0)
    # the central column sees the plate at 45 mm below the arc apex
    c = g.width // 2
    z = f.pixel_to_tcp(f.full_bone_rows[c], c)[0, 2]
    assert z == pytest.approx(0.045 - 0.004, abs=g.dy)
    # towards the fan edges the flat plate is met obliquely: its echo fades
    con = f.bone_contrast_db
    mid = np.nanmean(con[c - 5 : c + 5])
    edge = np.nanmean(con[np.isfinite(con)][:10])
    assert mid - edge > 10.0


# ---------------------------------------------------------------- bone reflection law


def test_surface_echo_mirror_geometry_and_aperture_law():
    ap = ReceiveAperture(1.5, 1.2e-3, 19.2e-3, 4e-3, 38.4e-3)
    d = 0.02
    alphas = np.radians([0.0, 5.0, 10.0, 15.0, 20.0])
    e = np.zeros(3)
    ax, ay, az = np.eye(3)
    # plate at depth d tilted out of plane (normal in the y-z plane)
    nrm = np.column_stack([np.zeros(5), np.sin(alphas), -np.cos(alphas)])
    kw = dict(wavenumber=2 * math.pi * 7.5e6 / 1540, roughness_rms=0.0, facet_slope=1e-6)
    out = surface_echo(
        np.array([[0, 0, d]] * 5), nrm, np.array([[0, 0, 1.0]] * 5), e, ax, ay, az, 0.0, ap, **kw
    )
    assert np.allclose(np.degrees(out.incidence), [0, 5, 10, 15, 20])
    # the mirror ray lands d tan(2 alpha) away in elevation (~ 2 d tan(alpha))
    assert np.allclose(out.displacement[:, 1], d * np.tan(2 * alphas), atol=1e-9)
    assert np.allclose(out.displacement[:, 0], 0.0, atol=1e-12)
    sa = 0.5 * ap.height / math.sqrt(3)
    assert np.allclose(
        out.specular, np.exp(-0.5 * (d * np.tan(2 * alphas)) ** 2 / sa**2), rtol=1e-6
    )
    # in plane the aperture is d / F# wide, so the same tilt costs much less
    nrm_in = np.column_stack([np.sin(alphas), np.zeros(5), -np.cos(alphas)])
    inp = surface_echo(
        np.array([[0, 0, d]] * 5), nrm_in, np.array([[0, 0, 1.0]] * 5), e, ax, ay, az, 0.0, ap, **kw
    )
    assert np.all(inp.specular[1:] > out.specular[1:])
    # both fall far faster than the cos law of Burger et al. (n = 1): 6 % at 20 deg
    assert out.specular[4] < 1e-6 and inp.specular[3] < 0.5 * math.cos(alphas[3])
    # rough surfaces: the diffuse Lambertian part keeps some echo at any tilt
    rough = surface_echo(
        np.array([[0, 0, d]] * 5),
        nrm,
        np.array([[0, 0, 1.0]] * 5),
        e,
        ax,
        ay,
        az,
        0.0,
        ap,
        wavenumber=kw["wavenumber"],
        roughness_rms=4e-6,
        facet_slope=math.radians(3),
    )
    assert np.all(rough.diffuse > 0) and np.all(np.diff(rough.diffuse) < 0)
    assert rough.diffuse[0] < 0.05 * rough.specular[0]


def brightness_curve(scene, sim, mode, metric, point=None, indentation=0.003):
    frames = [
        sim.frame(contact_pose(scene, indentation, point=point, **{mode: math.radians(a)}))
        for a in TILTS
    ]
    return np.array([metric(f) for f in frames])


def test_bone_brightness_falls_with_tilt_much_faster_than_cos_on_a_flat_bone(plate):
    scene, sim = plate
    cos = np.cos(np.radians(TILTS))
    curves = {}
    for mode in ("out_of_plane", "in_plane"):
        lin = brightness_curve(scene, sim, mode, bone_line_intensity)
        grey = brightness_curve(scene, sim, mode, bone_line_contrast)
        curves[mode] = (lin / lin[0], grey / grey[0])
    (out_lin, out_grey), (in_lin, in_grey) = curves["out_of_plane"], curves["in_plane"]
    # the cos law (Burger et al. 2013, n = 1) keeps 94 % at 20 deg; the aperture law does not
    assert out_lin[2] < 0.5 and out_lin[3] < 0.1  # > 50 % lost by 10 deg, > 90 % by 15 deg
    assert in_lin[3] < 0.5 and in_lin[4] < 0.1
    assert np.all(out_lin[1:] < cos[1:] - 0.3) and np.all(in_lin[2:] < cos[2:] - 0.3)
    assert np.all(out_lin[1:] < in_lin[1:])  # out-of-plane tilt kills the echo fastest
    assert np.all(np.diff(out_lin) < 0) and np.all(np.diff(in_lin) < 0)
    # on the log-compressed display the bone line is less than half as bright by 20 deg
    assert out_grey[4] < 0.5 and out_grey[3] < in_grey[3] and np.all(np.diff(out_grey) < 0.05)


def test_forearm_bone_line_fades_with_out_of_plane_tilt_at_5_newton(forearm):
    scene, sim, p = forearm
    # about 2.5 to 3 mm of push at 5 N (contact model); tilted about the contact point
    out_grey = brightness_curve(scene, sim, "out_of_plane", bone_line_contrast, point=p)
    in_grey = brightness_curve(scene, sim, "in_plane", bone_line_contrast, point=p)
    out_lin = brightness_curve(scene, sim, "out_of_plane", bone_line_intensity, point=p)
    assert out_grey[0] > 80  # a bright bone line at normal incidence
    assert out_grey[3] < 0.5 * out_grey[0]  # > 50 % of the grey contrast lost by 15 deg
    assert out_lin[3] < 0.05 * out_lin[0]  # and > 95 % of the echo power
    assert np.all(np.diff(out_grey) < 5)
    assert in_grey[3] > out_grey[3] and in_grey[4] < in_grey[0]
    # transverse view (the radius as an arc, tilt along the bone): the crest echo fades too
    across = scene.probe_heading + math.pi / 2
    crest = [
        np.nanmax(
            sim.frame(
                contact_pose(scene, 0.003, point=p, heading=across, out_of_plane=math.radians(a))
            ).bone_contrast_db
        )
        for a in (0, 15)
    ]
    assert crest[0] > 25 and crest[0] - crest[1] > 10


def test_shadow_below_bone_is_dark(plate):
    scene, sim = plate
    f = sim.frame(contact_pose(scene, 0.003))
    r = int(np.nanmax(f.bone_rows))
    dy = f.pixel_spacing[1]
    below = f.image[r + int(2e-3 / dy) : r + int(10e-3 / dy)]
    above = f.image[int(5e-3 / dy) : r - int(2e-3 / dy)]
    assert below.mean() < 0.25 * above.mean()
    assert np.percentile(below, 95) < np.percentile(above, 50)


# ---------------------------------------------------------------- speckle


def test_speckle_envelope_is_rayleigh_before_log_compression():
    scene = gel_scene(plate_depth=None)
    cfg = BModeConfig(height=128, width=128, lines=128, keep_envelope=True)
    sim = UltrasoundSimulator(scene, "linear", cfg, seed=5)
    env = sim.frame(contact_pose(scene, 0.002)).envelope
    assert env is not None
    z = (np.arange(env.shape[0]) + 0.5) * sim.spacing
    band = env[(z > 0.012) & (z < 0.028), 8:-8].astype(np.float64)
    band = band / np.sqrt((band**2).mean(axis=1, keepdims=True))  # remove depth trends
    a = band.ravel()
    snr = a.mean() / a.std()
    assert snr == pytest.approx(math.sqrt(math.pi / (4 - math.pi)), rel=0.06)  # 1.91
    assert (a**2).mean() / a.mean() ** 2 == pytest.approx(4 / math.pi, rel=0.04)
    # the intensity is exponential: P(I > 2 <I>) = exp(-2)
    assert np.mean(a**2 > 2.0) == pytest.approx(math.exp(-2), abs=0.02)


def test_baseband_envelope_equals_the_hilbert_envelope_of_rf():
    pulse = Pulse(7.5e6, 0.6)
    rng = np.random.default_rng(0)
    depths = rng.uniform(0.002, 0.008, 40)
    amps = rng.standard_normal(40) + 1j * rng.standard_normal(40)
    fine = pulse.wavelength / 16
    n = int(0.01 / fine)
    env_rf = hilbert_envelope(rf_line(pulse, depths, amps, fine, n))
    z = (np.arange(n) + 0.5) * fine
    dz = z[:, None] - depths[None, :]
    base = (
        np.exp(-0.5 * (dz / pulse.sigma_z) ** 2) * amps * np.exp(-2j * pulse.wavenumber * depths)
    ).sum(1)
    inner = slice(n // 10, -n // 10)
    err = np.abs(env_rf[inner] - np.abs(base[inner])) / np.abs(base[inner]).max()
    assert err.max() < 0.01
    # the pulse-echo spectrum is centred on f0 with a -6 dB width of B f0 (depth z <-> 2 z / c)
    zz = np.arange(-4096, 4096) * fine
    spec = np.abs(np.fft.rfft(pulse.rf(zz)))
    f = np.fft.rfftfreq(zz.size, fine) * pulse.speed_of_sound / 2.0
    assert f[np.argmax(spec)] == pytest.approx(7.5e6, rel=0.01)
    band = f[spec >= 0.5 * spec.max()]
    assert band.max() - band.min() == pytest.approx(0.6 * 7.5e6, rel=0.02)


def test_speckle_is_tissue_fixed_translates_in_plane_and_decorrelates_out_of_plane(plate):
    scene, sim = plate
    pose = contact_pose(scene, 0.003)
    step = sim.probe.aperture / sim.beams.lines  # one line spacing
    lines_per_col = sim.grid.width / sim.beams.lines

    def moved(vec):
        q = pose.copy()
        q[:3, 3] += q[:3, :3] @ np.asarray(vec)
        return sim.frame(q, 0.0).image.astype(np.float64)

    a = sim.frame(pose, 0.0).image.astype(np.float64)
    rows = slice(10, int(0.015 / sim.grid.dy))  # tissue above the plate
    k = int(round(4 * lines_per_col))
    b = moved([4 * step, 0, 0])
    same = np.corrcoef(a[rows, k:].ravel(), b[rows, :-k].ravel())[0, 1]
    c = moved([0, 1e-3, 0])
    other = np.corrcoef(a[rows].ravel(), c[rows].ravel())[0, 1]
    assert same > 0.8 and abs(other) < 0.2


def test_frames_are_deterministic_under_a_seed(plate):
    scene, sim = plate
    pose = contact_pose(scene, 0.003, out_of_plane=0.05)
    f1, f2 = sim.frame(pose, 1.25), sim.frame(pose, 1.25)
    assert np.array_equal(f1.image, f2.image) and np.array_equal(f1.bone_mask, f2.bone_mask)
    twin = UltrasoundSimulator(scene, "linear", SMALL, seed=3)
    assert np.array_equal(twin.frame(pose, 1.25).image, f1.image)
    other = UltrasoundSimulator(scene, "linear", SMALL, seed=4).frame(pose, 1.25).image
    tissue = slice(10, int(0.015 / sim.grid.dy))  # speckle above the plate: another tissue
    r = np.corrcoef(other[tissue].ravel().astype(float), f1.image[tissue].ravel().astype(float))
    assert abs(r[0, 1]) < 0.2
    assert not f1.image.flags.writeable and not f1.bone_mask.flags.writeable


# ---------------------------------------------------------------- ground truth


def test_ground_truth_mask_curve_and_extent_agree_with_the_image(plate):
    scene, sim = plate
    f = sim.frame(contact_pose(scene, 0.003, in_plane=math.radians(4)))
    cols = np.flatnonzero(np.isfinite(f.bone_rows))
    assert f.g_left is not None and f.g_right is not None and f.g_left < f.g_right
    assert f.g_left == cols[0] and f.g_right == cols[-1]
    assert np.array_equal(np.flatnonzero(f.bone_mask.any(axis=0)), cols)
    thick = f.bone_mask.sum(axis=0)[cols] * f.pixel_spacing[1]
    assert np.all(np.abs(thick - sim.config.annotation_thickness) <= f.pixel_spacing[1] + 1e-12)
    assert np.all(f.full_bone_mask[f.bone_mask])
    # the annotated band holds the bone echo: much brighter than the tissue
    assert f.image[f.bone_mask].mean() > 1.5 * f.image[: int(np.nanmin(f.bone_rows)) - 10].mean()
    # ground truth only where the line is coupled to the skin
    assert np.all(f.coupled[cols])


def test_invisible_bone_is_in_the_full_mask_only(plate):
    scene, _ = plate
    cfg = BModeConfig(height=128, width=192, lines=96, visibility_db=20.0)
    sim = UltrasoundSimulator(scene, "linear", cfg, seed=3)
    normal = sim.frame(contact_pose(scene, 0.003))
    tilted = sim.frame(contact_pose(scene, 0.003, out_of_plane=math.radians(20)))
    assert np.isfinite(normal.bone_rows).all() and np.all(normal.bone_contrast_db > 20.0)
    # at 20 deg out of plane only the diffuse echo is left: below 20 dB over the speckle
    assert not tilted.bone_mask.any() and tilted.g_left is None
    assert np.isfinite(tilted.full_bone_rows).all() and tilted.full_bone_mask.any()
    assert np.all(tilted.bone_contrast_db < 20.0)


def test_probe_lifted_off_the_skin_gives_no_echo_and_no_visible_bone(plate):
    scene, sim = plate
    f = sim.frame(contact_pose(scene, -0.005))
    assert not f.coupled.any() and f.g_left is None and not f.bone_mask.any()
    assert f.full_bone_mask.any()  # the bone is still there
    assert f.image[: int(0.015 / sim.grid.dy)].mean() < 5


def test_breathing_moves_the_image_content_with_the_scene():
    scene = load_scene("lower_back")
    sim = UltrasoundSimulator(scene, "convex", BModeConfig(height=96, width=96, lines=64), seed=0)
    pose = contact_pose(scene, 0.003)
    t = 1.0  # quarter period at 0.25 Hz: full 2 mm amplitude
    off = scene.offset(t)
    shifted = pose.copy()
    shifted[:3, 3] -= off
    a, b = sim.frame(pose, t), sim.frame(shifted, 0.0)
    assert np.linalg.norm(off) == pytest.approx(0.002, rel=1e-6)
    assert np.allclose(a.full_bone_rows, b.full_bone_rows, equal_nan=True)


# ---------------------------------------------------------------- engines, validation, speed


def test_numpy_and_trimesh_engines_agree():
    scene = load_scene("forearm")
    bones = list(scene.bone_meshes().values())
    rng = np.random.default_rng(0)
    p = scene.contact_point_base
    o = p + np.column_stack(
        [rng.uniform(-0.02, 0.02, 40), rng.uniform(-0.02, 0.02, 40), np.full(40, 0.01)]
    )
    d = np.array([0.0, 0.0, -1.0]) + rng.normal(0, 0.1, (40, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for mesh in (scene.skin_mesh, bones[0]):
        a = MeshCaster(mesh, "numpy").cast(o, d, 0.1, n_hits=2)
        b = MeshCaster(mesh, "trimesh").cast(o, d, 0.1, n_hits=2)
        assert np.array_equal(a.face >= 0, b.face >= 0)
        hit = a.face >= 0
        assert np.allclose(a.t[hit], b.t[hit], atol=1e-6)
        assert np.allclose(a.normals[hit], b.normals[hit], atol=1e-6)


def test_a_ray_through_a_shared_edge_enters_and_leaves_once():
    # a box's top face is two triangles split along a diagonal: a ray down through the
    # diagonal meets both at the same distance; the second hit must be the bottom face
    # (the numpy engine returned the entry twice, and a scan line along a limb's ridge
    # lost all its tissue)
    import trimesh

    box = trimesh.creation.box(extents=(0.02, 0.02, 0.02))
    o = np.array([[0.0, 0.0, 0.05], [0.003, 0.003, 0.05], [0.004, -0.002, 0.05]])
    d = np.tile([0.0, 0.0, -1.0], (3, 1))
    for engine in ("numpy", "trimesh"):
        hits = MeshCaster(box, engine).cast(o, d, 0.2, n_hits=2)
        assert np.all(hits.face >= 0), engine
        assert np.allclose(hits.t[:, 0], 0.04, atol=1e-7), engine
        assert np.allclose(hits.t[:, 1], 0.06, atol=1e-7), engine


def test_the_shin_ridge_line_images_its_tissue_and_bone():
    scene = load_scene("shin")  # contact on the limb's ridge, where the mesh has its edges
    sim = UltrasoundSimulator(scene, "linear", BModeConfig(height=128, width=128), 0)
    fr = sim.frame(contact_pose(scene, 0.0014), 0.0)
    assert fr.coupled.all() and (fr.image.mean(axis=0) > 5).all()
    rows = np.flatnonzero(fr.bone_mask.any(axis=1)) * fr.pixel_spacing[1]
    assert rows.size and 0.0015 < rows.min() < 0.004  # 4 mm of tissue, 1.4 mm pushed


def test_smooth_normals_hide_the_tessellation(forearm):
    scene, _, _ = forearm
    radius = scene.bone_meshes()["radius"]
    caster = MeshCaster(radius, "numpy")
    axis_pt = radius.bounds.mean(axis=0)
    ang = np.linspace(0, 2 * math.pi, 50, endpoint=False)
    # rays from outside towards the axis of the cylinder (along base y, the limb axis)
    dirs = -np.column_stack([np.cos(ang), np.zeros(50), np.sin(ang)])
    hits = caster.cast(axis_pt - 0.05 * dirs, dirs, 0.1)
    assert np.all(hits.face[:, 0] >= 0)
    cos = -np.einsum("ij,ij->i", hits.normals[:, 0], dirs)
    assert np.all(cos > math.cos(math.radians(0.5)))  # facets are 5.6 deg apart


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"height": 4}, "height"),
        ({"elevation_rays": 4}, "elevation_rays"),
        ({"depth": -0.01}, "depth"),
        ({"frequency": float("nan")}, "frequency"),
        ({"bone_facet_slope": 0.0}, "bone_facet_slope"),
        ({"engine": "optix"}, "engine"),
        ({"layers": {"muscle": LayerAcoustics(0, 1, 1.7e6)}}, "default"),
    ],
)
def test_config_validation_names_the_field(kwargs, word):
    with pytest.raises(ValueError, match=word):
        BModeConfig(**kwargs)


def test_invalid_inputs_raise_value_errors(plate):
    scene, sim = plate
    with pytest.raises(ValueError, match="tcp2base"):
        sim.frame(np.eye(3))
    with pytest.raises(ValueError, match="probe"):
        UltrasoundSimulator(scene, "phased")
    with pytest.raises(ValueError, match="scene"):
        UltrasoundSimulator("forearm")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="striation"):
        LayerAcoustics(0.0, 1.0, 1.7e6, striation=-1.0)


def test_corner_normals_follow_their_definition_around_a_pole_of_many_faces():
    # A capped cylinder: each cap's centre vertex is shared by 48 faces, the others by 6.
    # Each corner's normal is the area-weighted mean of the normals of the faces around its
    # vertex within the crease angle of its own face's normal (computed here face by face).
    import trimesh

    from usacq.sim.bmode.raycast import corner_normals

    mesh = trimesh.creation.cylinder(radius=0.01, height=0.03, sections=48)
    crease = math.radians(30.0)
    got = corner_normals(mesh, crease)
    fn, area = mesh.face_normals, mesh.area_faces
    around: dict[int, list[int]] = {}
    for f, tri in enumerate(mesh.faces):
        for v in tri:
            around.setdefault(int(v), []).append(f)
    assert max(len(a) for a in around.values()) >= 48
    for f, tri in enumerate(mesh.faces):
        for k, v in enumerate(tri):
            near = [g for g in around[int(v)] if fn[g] @ fn[f] >= math.cos(crease)]
            want = sum(area[g] * fn[g] for g in near)
            want = want / np.linalg.norm(want)
            np.testing.assert_allclose(got[f, k], want, atol=1e-12)
    # a cap's corner is the cap's normal; a side corner leans only within the side
    top = int(np.argmax(fn[:, 2]))
    np.testing.assert_allclose(got[top], np.tile(fn[top], (3, 1)), atol=1e-12)
