"""Scenes: loading, exact normals, meshes agree with the height field, bone depth, breathing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from usacq.sim.scenes import (
    PlaneSurface,
    SceneError,
    SurfaceGrid,
    TissueLayer,
    TissueProperties,
    available_scenes,
    check_scenes,
    load_scene,
    scene_from_dict,
)


def _around(scene, offsets):
    """Base-frame xy of points offset (scene-frame x, y) from the contact point."""
    off = np.asarray(offsets, dtype=float) @ scene.scene2base[:2, :2].T
    return scene.contact_point_base[:2] + off


ALL = (
    "forearm",
    "forearm_radius",
    "leg",
    "lower_back",
    "phantom_0",
    "phantom_10",
    "phantom_15",
    "phantom_5",
    "shin",
    "upper_arm",
)


def test_bundled_scenes_are_listed():
    assert available_scenes() == ALL


@pytest.mark.parametrize("name", ALL)
def test_scene_loads_with_unit_normals_and_provenance(name):
    s = load_scene(name)
    assert s.name == name
    assert len(s.provenance) > 100 and "Jiang" in s.provenance
    assert s.skin_mesh.is_watertight
    assert s.bones, "every scene has a rigid layer (bone or the phantom's base)"
    xy = _around(s, [[dx, dy] for dx in (-0.02, 0, 0.02) for dy in (-0.005, 0, 0.005)])
    pts, nrm = s.surface_point_and_normal(xy)
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-12)
    assert np.all(nrm[:, 2] > 0.8)  # outward (up), the probe comes from above
    # the grid's interpolated normals agree with the analytic ones
    local = (xy - s.scene2base[:2, 3]) @ s.scene2base[:2, :2]
    g = s.grid.sample(local[:, 0], local[:, 1])
    nrm_scene = nrm @ s.scene2base[:3, :3]
    assert np.allclose(g[:, 1:4], nrm_scene, atol=2e-4)
    assert np.allclose(g[:, 0] + s.scene2base[2, 3], pts[:, 2], atol=2e-5)


@pytest.mark.parametrize("name", ALL)
def test_skin_mesh_is_the_height_field(name):
    s = load_scene(name)
    xy = _around(s, [[0.0, 0.0], [0.015, 0.004], [-0.01, -0.004]])
    pts, nrm = s.surface_point_and_normal(xy)
    origins = np.column_stack([xy, np.full(len(xy), 1.0)])
    locs, ray, tri = s.skin_mesh.ray.intersects_location(
        origins, np.tile([0.0, 0.0, -1.0], (len(xy), 1)), multiple_hits=False
    )
    order = np.argsort(ray)
    assert np.allclose(locs[order, 2], pts[:, 2], atol=3e-4)  # tessellation of curved skins
    face_n = s.skin_mesh.face_normals[tri[order]]
    ang = np.degrees(np.arccos(np.clip(np.sum(face_n * nrm, axis=1), -1, 1)))
    assert np.all(ang < 3.0)


@pytest.mark.parametrize("alpha", [0, 5, 10, 15])
def test_phantom_normal_is_the_slope(alpha):
    s = load_scene(f"phantom_{alpha}")
    n = s.true_normal(s.contact_point_base)
    assert math.degrees(math.acos(n[2])) == pytest.approx(alpha, abs=1e-9)
    # exact on the mesh too: the top face of the block
    top = s.skin_mesh.face_normals[np.argmax(s.skin_mesh.face_normals[:, 2])]
    assert np.allclose(top, n, atol=1e-12)
    # uniform foundation over the rigid base 50 mm below
    assert s.depth_to_bone(s.contact_point_base[:2]) == pytest.approx(0.05, abs=2e-4)


def test_forearm_radius_is_shallow_and_stiffer():
    s = load_scene("forearm")
    c = s.contact_point_base
    d_bone = float(s.depth_to_bone(c[:2]))
    assert 0.010 <= d_bone <= 0.022  # radius under 10-20 mm of soft tissue
    # stiffness is larger where the tissue over bone is thinner
    xy = _around(s, [[0.0, dy] for dy in np.linspace(-0.02, 0.02, 41)])
    depth = s.depth_to_bone(xy)
    k0 = s.foundation_modulus(xy)
    order = np.argsort(depth)
    assert k0[order[0]] > 1.5 * k0[order[-1]]


def _scene_dict(name):
    import tomllib
    from importlib import resources

    text = resources.files("usacq.sim").joinpath("scenes", f"{name}.toml").read_text("utf-8")
    return tomllib.loads(text)


def _patch_information(mesh, centre, up, half):
    """Point-to-plane information (6 x 6, rotation rows in metres) of the bone surface a
    probe above ``centre`` sees: surface samples facing ``up`` within ``half`` (m) of it."""
    import trimesh

    p, face = trimesh.sample.sample_surface(mesh, 200_000, seed=0)
    n = mesh.face_normals[face]
    keep = (n @ up > 0.3) & (np.linalg.norm((p - centre)[:, :2], axis=1) < half)
    p, n = p[keep], n[keep]
    q = p - p.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum(q * q, axis=1))))
    j = np.concatenate([np.cross(q, n) / scale, n], axis=1)
    return j.T @ j / len(j)


def test_featured_radius_fixes_all_six_motions_where_the_cylinder_fixes_four():
    """The forearm_radius scene's radius (long_bone) is oval, tapers, bows, carries its
    crest and flares: the bone surface under the probe fixes every rigid motion; the
    forearm scene's cylinder leaves the slide along and the roll about its axis free."""
    ratios = {}
    for name in ("forearm", "forearm_radius"):
        s = load_scene(name)
        bone = s.bone_meshes()["radius"]
        assert bone.is_watertight
        c = s.contact_point_base
        top = c - np.array([0.0, 0.0, float(s.depth_to_bone(c[:2]))])
        ev = np.linalg.eigvalsh(_patch_information(bone, top, np.array([0.0, 0.0, 1.0]), 0.03))
        ratios[name] = ev[:2] / ev[-1]
    # the slide is free, the roll held only by the mesh's 64 facets
    assert ratios["forearm"][0] < 1e-6 and ratios["forearm"][1] < 1e-3
    assert ratios["forearm_radius"][0] > 3e-3  # none free


def test_long_bone_section_follows_its_parameters():
    from usacq.sim.scenes import LongBone

    b = LongBone(
        center=(0.002, 0.0),
        semi_axes=(0.0075, 0.006),
        length=0.25,
        taper=0.8,
        bow=(0.005, -0.002),
        bow_at=0.6,
        flare=(0.009, 0.003),
        flare_length=0.07,
        crest_height=0.002,
        crest_angle=math.radians(195.0),
    )
    phi = np.array([0.0, math.pi / 2, math.pi, 1.5 * math.pi])
    # the bow peaks at 60 % of the length from the proximal end (x = +0.025 m here)
    mid = b.section(np.array([0.025]), phi)[0]
    assert mid[1, 1] == pytest.approx(0.002 + 0.005, abs=1e-9)  # phi = 90 deg: y is the axis
    assert mid[3, 1] == pytest.approx(0.002 + 0.005, abs=1e-9)
    # mid-shaft half-height, widened by the taper; the distal end adds the flare
    assert 0.5 * (mid[1, 2] - mid[3, 2]) == pytest.approx(0.006 * (1 + 0.8 * 0.025), abs=1e-8)
    end = b.section(np.array([0.125]), phi)[0]
    assert 0.5 * (end[0, 1] - end[2, 1]) == pytest.approx(0.0075 * 1.1 + 0.009, abs=1e-9)
    # the crest stands out towards 195 deg, away from the flare
    on, off = b.section(np.array([-0.05]), np.radians([195.0, 165.0]))[0]
    centre = b.section(np.array([-0.05]), np.radians([0.0, 180.0]))[0].mean(axis=0)
    assert np.linalg.norm(on - centre) - np.linalg.norm(off - centre) > 0.0015
    with pytest.raises(SceneError, match=r"bones\[0\].*bow_at"):
        scene_from_dict(
            {
                **_scene_dict("forearm_radius"),
                "bones": [{"name": "r", "type": "long_bone", "center": [0, 0],
                           "semi_axes": [0.007, 0.006], "length": 0.2, "bow_at": 1.5}],
            }
        )  # fmt: skip


def test_upper_arm_is_softest_and_humerus_deep():
    k = {
        n: float(load_scene(n).foundation_modulus(load_scene(n).contact_point_base[:2]))
        for n in ALL
    }
    assert min(k, key=k.get) == "upper_arm"
    ua = load_scene("upper_arm")
    assert ua.depth_to_bone(ua.contact_point_base[:2]) > 0.025


def test_shin_bone_is_subcutaneous_and_its_tissue_stiff():
    shin = load_scene("shin")
    xy = shin.contact_point_base[:2]
    assert 0.003 <= shin.depth_to_bone(xy) <= 0.006
    # thin tissue over bone is the stiffest foundation of all scenes
    k = {n: float(load_scene(n).foundation_modulus(load_scene(n).contact_point_base[:2]))
         for n in ALL}  # fmt: skip
    assert max(k, key=k.get) == "shin"


def test_breathing_moves_only_the_lower_back():
    back = load_scene("lower_back")
    assert back.breathing is not None
    assert back.breathing.frequency == pytest.approx(0.25)
    z = np.array([back.offset(t)[2] for t in np.linspace(0, 4, 401)])
    assert 3e-3 <= z.max() - z.min() <= 6e-3  # a few mm
    assert back.offset(1.0)[2] == pytest.approx(back.breathing.amplitude)  # quarter period
    assert np.all(back.offset(1.0, breathing=False) == 0)
    moved = back.skin_mesh_at(1.0)
    assert moved.bounds[1, 2] - back.skin_mesh.bounds[1, 2] == pytest.approx(
        back.breathing.amplitude
    )
    for name in ALL:
        if name != "lower_back":
            assert load_scene(name).breathing is None


def test_grid_is_exact_for_a_plane_and_cliffs_at_its_border():
    tissue = TissueProperties((TissueLayer("gel", math.inf, 1e5),), max_depth=0.05)
    plane = PlaneSurface(0.01, math.radians(7), (0.2, 0.2, 0.05))
    grid = SurfaceGrid.from_surface(plane, tissue, (-0.03, 0.03), (-0.02, 0.02), 1e-3)
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-0.03, 0.03, 50), rng.uniform(-0.02, 0.02, 50)
    h, hx, hy, _ = plane.height_and_gradient(x, y)
    g = grid.sample(x, y)
    assert np.allclose(g[:, 0], h, atol=1e-12)
    assert np.allclose(g[:, 1], math.sin(math.radians(7)), atol=1e-12)
    assert np.allclose(g[:, 4], 0.05) and np.allclose(g[:, 5], 1e5 / 0.05)
    assert grid.sample([0.2], [0.0])[0, 0] < -0.99  # beyond the grid: no tissue (h = -1 m)


def test_layered_modulus_is_series_springs():
    t = TissueProperties(
        (
            TissueLayer("skin", 0.002, 100e3),
            TissueLayer("fat", 0.004, 5e3),
            TissueLayer("muscle", math.inf, 20e3),
        ),
        max_depth=0.05,
    )
    d = 0.02
    expect = d / (0.002 / 100e3 + 0.004 / 5e3 + 0.014 / 20e3)
    assert t.effective_modulus(d) == pytest.approx(expect)
    assert t.foundation_modulus(0.01) > t.foundation_modulus(0.02) > t.foundation_modulus(0.04)


def test_unknown_scene_names_the_choices():
    with pytest.raises(SceneError, match="unknown scene 'elbow'.*forearm"):
        load_scene("elbow")


def test_check_scenes_names_every_unknown_scene_and_refuses_none():
    assert check_scenes("shin") == ("shin",)
    assert check_scenes(n for n in ("forearm", "shin")) == ("forearm", "shin")
    with pytest.raises(SceneError, match=r"unknown scenes \['elbow', 'knee'\]; available: .*shin"):
        check_scenes(["forearm", "elbow", "knee"])
    with pytest.raises(SceneError, match="no scene given"):
        check_scenes([])


def test_scene_file_errors_name_the_key():
    with pytest.raises(SceneError, match="missing key 'placement'"):
        scene_from_dict({"name": "x", "kind": "phantom"})
    with pytest.raises(SceneError, match="surface.type"):
        scene_from_dict(
            {
                "name": "x",
                "kind": "phantom",
                "placement": {"origin": [0, 0, 0], "yaw_deg": 0.0},
                "surface": {"type": "blob"},
            }
        )


def test_off_surface_query_raises():
    s = load_scene("forearm")
    far = s.scene2base[:3, :3] @ np.array([0.0, 0.2, 0.0]) + s.scene2base[:3, 3]
    with pytest.raises(ValueError, match="no skin"):
        s.surface_point_and_normal(far[:2])


@pytest.mark.parametrize("name", ["forearm", "upper_arm", "phantom_10"])
def test_probe_axis_meets_the_skin(name):
    s = load_scene(name)
    c = s.contact_point_base
    d = np.array([0.2, -0.1, -1.0])
    hit = s.intersect_line(c - 0.01 * d, d)
    assert np.allclose(hit, c, atol=1e-9)
    moved = load_scene("lower_back")
    p = moved.contact_point_base
    assert moved.intersect_line(p + [0, 0, 0.01], [0, 0, -1], t=1.0)[2] == pytest.approx(
        p[2] + 0.002
    )


def test_closest_skin_point_is_the_foot_of_the_normal():
    s = load_scene("upper_arm")  # a cylinder: the foot is radial
    top = s.contact_point_base
    n = s.true_normal(top)
    inside = top - 0.008 * n + s.scene2base[:3, :3] @ [0.0, 0.003, 0.0]
    foot, normal, depth = s.closest_point(inside)
    assert depth > 0.007
    assert np.allclose(foot - depth * normal, inside, atol=1e-9)
    assert np.allclose(s.true_normal(foot), normal, atol=1e-12)
    flat = load_scene("phantom_10")
    p = flat.contact_point_base
    nf = flat.true_normal(p)
    foot, normal, depth = flat.closest_point(p - 0.003 * nf)
    assert np.allclose(foot, p, atol=1e-9) and depth == pytest.approx(0.003)
