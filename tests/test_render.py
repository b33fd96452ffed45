"""Camera, renderer and perspective surface conversions against exact geometry."""
import json

import numpy as np
import pytest
import trimesh

from shapemodel.camera import Camera, CameraFileError, Pose, load_camera, load_pose, occlusal_pose
from shapemodel.monge import HeightMap
from shapemodel.reflectance import Lambert
from shapemodel.render import ImageFileError, read_grayscale, render, write_png16
from shapemodel.surface import height_map_to_camera_mesh, radial_depth_map, to_tooth_height_map

CAMERA = Camera(fx=420.0, fy=400.0, cx=80.3, cy=61.7, width=160, height=120, k1=-0.08, k2=0.02)


def _plane(point, normal, size=80.0):
    """A square of two triangles through ``point`` with ``normal`` (facing it)."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross(normal, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    corners = point + size * np.array([-u - v, u - v, u + v, -u + v])
    return trimesh.Trimesh(corners, [[0, 1, 2], [0, 2, 3]], process=False)


def test_projection_and_rays_are_inverse_with_distortion():
    pixels = np.stack(np.meshgrid(np.arange(0, 160, 7.3), np.arange(0, 120, 5.1)), axis=-1)
    points = CAMERA.rays(pixels) * 37.0
    np.testing.assert_allclose(CAMERA.project(points), pixels, atol=1e-6)
    # a scaled camera sees pixel c of the original at factor * (c + 1/2) - 1/2
    np.testing.assert_allclose(CAMERA.scaled(3).project(points), 3 * (pixels + 0.5) - 0.5, atol=1e-5)


def test_depth_matches_ray_plane_intersection():
    point, normal = np.array([2.0, -1.0, 40.0]), np.array([0.3, -0.2, -1.0])
    result = render(_plane(point, normal), CAMERA, Pose(np.eye(3), np.zeros(3)), Lambert())
    assert result.mask.all()
    rays = CAMERA.rays()
    unit = normal / np.linalg.norm(normal)
    expected = (point @ unit) / (rays @ unit)
    np.testing.assert_allclose(result.distance, expected, rtol=2e-6)
    np.testing.assert_allclose(result.depth, expected * rays[..., 2], rtol=2e-6)
    np.testing.assert_allclose(result.normals.reshape(-1, 3) @ unit, 1.0, atol=1e-6)


def test_depth_matches_ray_sphere_intersection_and_mask():
    centre, radius = np.array([-1.0, 0.5, 32.0]), 6.0
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    result = render(sphere, CAMERA, Pose(np.eye(3), centre), Lambert(), supersample=2)
    rays = CAMERA.rays()
    b = rays @ centre
    disc = b**2 - (centre @ centre - radius**2)
    hit = disc > 0
    assert np.mean(result.mask == hit) > 0.99  # only rim pixels may differ
    distance = b - np.sqrt(np.where(hit, disc, 0))
    cos_theta = -np.einsum("ijk,ijk->ij", (distance[..., None] * rays - centre) / radius, rays)
    frontal = result.mask & hit & (cos_theta > 0.3)
    assert np.max(np.abs(result.distance[frontal] - distance[frontal])) < 0.01  # icosphere chord error


def test_perturbations_do_what_they_say():
    plane = _plane(np.array([0.0, 0.0, 30.0]), [0, 0, -1])
    identity = Pose(np.eye(3), np.zeros(3))
    camera = Camera(fx=400, fy=400, cx=79.5, cy=59.5, width=160, height=120)
    clean = render(plane, camera, identity, Lambert(albedo=900.0))
    patch = render(plane, camera, identity, Lambert(albedo=900.0),
                   albedo_patch={"centre_px": (40, 30), "radius_px": 6, "factor": 0.5})
    np.testing.assert_allclose(patch.image[30, 40] / clean.image[30, 40], 0.5)
    np.testing.assert_allclose(patch.image[30, 60], clean.image[30, 60])
    vignetted = render(plane, camera, identity, Lambert(albedo=900.0), vignetting=0.2)
    # pixel (0, 0) is the corner farthest from the principal point; the loss grows as distance squared
    assert vignetted.image[0, 0] / clean.image[0, 0] == pytest.approx(0.8, rel=1e-9)
    assert vignetted.image[30, 40] / clean.image[30, 40] == pytest.approx(
        1 - 0.2 * (np.hypot(39.5, 29.5) / np.hypot(79.5, 59.5)) ** 2, rel=1e-9)
    noisy = render(plane, camera, identity, Lambert(albedo=900.0), noise_sd=0.01, rng=3)
    assert np.std(noisy.image - clean.image) == pytest.approx(0.01 * clean.image.max(), rel=0.05)
    shiny = render(plane, camera, identity, Lambert(albedo=900.0), specular={"strength": 90.0, "exponent": 50})
    centre = (60, 80)
    assert shiny.image[centre] / clean.image[centre] == pytest.approx(1.1, rel=1e-3)


def test_radial_depth_and_height_map_round_trip():
    rows, cols = np.mgrid[0:30, 0:30]
    heights = 2.0 - 0.004 * ((rows - 14.5) ** 2 + (cols - 14.5) ** 2)
    hm = HeightMap(heights=heights, mask=np.ones((30, 30), bool), pixel_size=0.3, origin=np.array([-4.35, -4.35]),
                   axis=np.array([0.0, 0.0, 1.0]), frame=np.eye(3))
    camera = Camera(fx=500, fy=500, cx=99.5, cy=99.5, width=200, height=200)
    pose = occlusal_pose(30.0, in_plane_deg=25.0, tilt_deg=(4.0, -3.0), shift_mm=(0.5, -0.4))
    depth = radial_depth_map(hm, camera, pose)
    assert depth.mask.sum() > 5000
    np.testing.assert_allclose(depth.seed_u, depth.radial / 500.0)
    mesh = depth.to_mesh()
    assert np.all(mesh.face_normals[:, 2] < 0)  # faces the camera
    back = to_tooth_height_map(mesh, pose, hm)
    inner = np.zeros_like(hm.mask)
    inner[3:-3, 3:-3] = True
    assert back.mask[inner].all()
    assert np.max(np.abs(back.heights[inner] - heights[inner])) < 0.01
    placed = height_map_to_camera_mesh(hm, pose)
    np.testing.assert_allclose(placed.vertices, pose.apply(hm.points()))


def test_camera_and_pose_files(tmp_path):
    good = {"fx": 500, "fy": 500, "cx": 127.5, "cy": 127.5, "width": 256, "height": 256, "k1": 0, "k2": 0}
    (tmp_path / "cam.json").write_text(json.dumps(good))
    assert load_camera(tmp_path / "cam.json") == Camera(500, 500, 127.5, 127.5, 256, 256)
    (tmp_path / "bad.json").write_text(json.dumps({k: v for k, v in good.items() if k != "fy"}))
    with pytest.raises(CameraFileError, match=r"bad.json: missing field fy \(a camera file has") as error:
        load_camera(tmp_path / "bad.json")
    assert "\n" not in str(error.value)
    (tmp_path / "neg.json").write_text(json.dumps({**good, "fx": -3}))
    with pytest.raises(CameraFileError, match="field fx"):
        load_camera(tmp_path / "neg.json")
    (tmp_path / "pose.json").write_text(json.dumps({"distance_mm": 30, "in_plane_deg": 90}))
    pose = load_pose(tmp_path / "pose.json")
    np.testing.assert_allclose(pose.apply([1.0, 0.0, 0.0]), [0.0, 1.0, 30.0], atol=1e-12)
    (tmp_path / "pose2.json").write_text(json.dumps({"in_plane_deg": 90}))
    with pytest.raises(CameraFileError, match="missing field distance_mm"):
        load_pose(tmp_path / "pose2.json")


def test_png16_round_trip_and_grayscale_check(tmp_path):
    from PIL import Image

    image = np.linspace(0, 2e-3, 64 * 48).reshape(48, 64)
    scale = write_png16(tmp_path / "a.png", image)
    counts = read_grayscale(tmp_path / "a.png")
    assert counts.max() == 60000
    np.testing.assert_allclose(counts / scale, image, atol=0.5 / scale)
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "rgb.png")
    with pytest.raises(ImageFileError, match="rgb.png: not a grayscale image"):
        read_grayscale(tmp_path / "rgb.png")
    Image.fromarray(np.zeros((8, 8), np.float32)).save(tmp_path / "float.tiff")
    with pytest.raises(ImageFileError, match="not an 8- or 16-bit grayscale image"):
        read_grayscale(tmp_path / "float.tiff")
