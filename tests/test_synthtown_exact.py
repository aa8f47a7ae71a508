"""synthtown's renderers give the bytes of their plain formulation, bit for bit.

The camera, LiDAR and aerial renderers were rewritten for speed (index arrays, in-place arithmetic, BLAS in
row blocks, a paired noise lattice) on the promise that every output byte stays the same. The reference
below is the code before that rewrite (commit 2f6deb4), kept verbatim but for names; the tiny preset's
frames and tiles must match it exactly.
"""

from __future__ import annotations

import importlib

import numpy as np
import open3d as o3d
import pytest

from datasets_tools.geodesy import KITTI360_FRAME
from datasets_tools.synthtown import PRESETS
from datasets_tools.synthtown.aerial import _PAD, _pixel_grid, render_roadmap, render_satellite, tile_set
from datasets_tools.synthtown.drive import AERIAL_LIGHTING, plan_drives
from datasets_tools.synthtown.materials import (
    MATERIAL_ID,
    MATERIALS,
    NOISE_AMP,
    NOISE_FREQ,
    REFLECTANCE,
    ROADMAP_BACKGROUND,
    ROADMAP_BUILDING_OUTLINE,
    ROADMAP_COLOURS,
    ROADMAP_ROAD_CASING,
)
from datasets_tools.synthtown.mesh import MeshArrays, Scene, cars_mesh, map_mesh, static_mesh
from datasets_tools.synthtown.sensors import Rig, _camera_rays, render_camera, scan_lidar
from datasets_tools.synthtown.shading import rows_matmul, value_noise
from datasets_tools.synthtown.world import CURB_HEIGHT, FLOOR_HEIGHT, generate_world, parked_cars
from datasets_tools.tiles import TILE_SIZE

generate_mod = importlib.import_module("datasets_tools.synthtown.generate")


# ---------------------------------------------------------------- reference: the code at 2f6deb4
class RefScene:
    def __init__(self, mesh: MeshArrays) -> None:
        self.mesh = mesh
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                  o3d.core.Tensor(mesh.triangles.astype(np.uint32)))

    def cast(self, origins, dirs):
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        ans = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        prim[~np.isfinite(t)] = -1
        return {"t": t, "prim": prim, "normal": ans["primitive_normals"].numpy()}

    def occluded(self, origins, dirs):
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        return self._scene.test_occlusions(o3d.core.Tensor(rays)).numpy().astype(bool)


def ref_value_noise(p, seed):
    lat = np.random.default_rng([seed, 99]).random(128**3, dtype=np.float32)
    f = np.floor(p)
    i = f.astype(np.int64) & 127
    w = (p - f).astype(np.float32)
    w = w * w * (3 - 2 * w)
    j = (i + 1) & 127
    ix = [i[:, 0] * 128 * 128, j[:, 0] * 128 * 128]
    iy = [i[:, 1] * 128, j[:, 1] * 128]
    iz = [i[:, 2], j[:, 2]]
    wx = [1 - w[:, 0], w[:, 0]]
    wy = [1 - w[:, 1], w[:, 1]]
    wz = [1 - w[:, 2], w[:, 2]]
    out = np.zeros(len(p), np.float32)
    for a in (0, 1):
        for b in (0, 1):
            base = ix[a] + iy[b]
            wab = wx[a] * wy[b]
            out += wab * (wz[0] * lat[base + iz[0]] + wz[1] * lat[base + iz[1]])
    return out


def ref_texture(points, material, seed):
    freq = NOISE_FREQ[material][:, None].astype(np.float64)
    n = 0.65 * ref_value_noise(points * freq, seed) + 0.35 * ref_value_noise(points * freq * 4.1, seed + 1)
    return 1.0 + NOISE_AMP[material] * (2.0 * n - 1.0) * 1.6


def ref_albedo(scene, points, prim, seed):
    mesh = scene.mesh
    mat = mesh.material[prim]
    col = mesh.colour[prim].astype(np.float64) * ref_texture(points, mat, seed)[:, None]
    facade = mat == MATERIAL_ID["facade"]
    if facade.any():
        tan = mesh.tangent[prim[facade]]
        u = points[facade, 0] * tan[:, 0] + points[facade, 1] * tan[:, 1]
        v = points[facade, 2] - CURB_HEIGHT
        window = ((u % 2.6) > 0.7) & ((u % 2.6) < 1.9) & ((v % FLOOR_HEIGHT) > 0.9) & (
            (v % FLOOR_HEIGHT) < 2.3)
        glass = np.array([0.16, 0.20, 0.26]) * (0.8 + 0.4 * ref_value_noise(points[facade] * 0.5, seed + 2))[:, None]
        col[facade] = np.where(window[:, None], glass, col[facade])
    return col


def ref_shade(scene, points, normals, dirs, prim, light, seed):
    n = normals * np.where((normals * dirs).sum(1) > 0, -1.0, 1.0)[:, None]
    sun = light.sun_dir
    cos = np.clip(n @ sun, 0.0, None)
    lit = cos > 0
    shadow = np.zeros(len(points), bool)
    if lit.any():
        origins = points[lit] + n[lit] * 0.02
        shadow[lit] = scene.occluded(origins, np.tile(sun, (int(lit.sum()), 1)))
    sky_fill = 0.75 + 0.25 * n[:, 2]
    light_rgb = light.ambient * sky_fill[:, None] + (light.direct * cos * ~shadow)[:, None] * np.asarray(
        light.sun_colour)
    return np.clip(ref_albedo(scene, points, prim, seed) * light_rgb * 1.15, 0.0, 1.0)


def ref_sky(dirs, light):
    el = np.clip(dirs[:, 2], 0.0, 1.0)[:, None] ** 0.6
    horizon, zenith = np.array([0.80, 0.85, 0.90]), np.array([0.33, 0.52, 0.82])
    col = horizon * (1 - el) + zenith * el
    glow = np.clip(dirs @ light.sun_dir, 0, 1)[:, None] ** 8 * 0.35
    return np.clip(col * (0.85 + 0.15 * np.asarray(light.sun_colour)) + glow * np.asarray(light.sun_colour), 0, 1)


def ref_render_camera(scene, cam_to_world, rig, light, seed, rng):
    w, h = rig.image_size
    d_cam, vignette = _camera_rays(rig)
    dirs = d_cam @ cam_to_world[:3, :3].T
    origins = np.broadcast_to(cam_to_world[:3, 3], dirs.shape)
    hit = scene.cast(origins, dirs)
    ok = hit["prim"] >= 0
    img = np.empty((len(dirs), 3))
    img[~ok] = ref_sky(dirs[~ok], light)
    pts = origins[ok] + dirs[ok] * hit["t"][ok, None]
    img[ok] = ref_shade(scene, pts, hit["normal"][ok], dirs[ok], hit["prim"][ok], light, seed)
    img *= vignette[:, None]
    img += rng.normal(0.0, 0.012, img.shape)
    return np.round(np.clip(img, 0, 1) * 255).astype(np.uint8).reshape(h, w, 3)


def ref_scan_lidar(scene, velo_to_world, rig, beams, columns, max_range, rng):
    el = np.radians(np.linspace(rig.velo_fov_deg[0], rig.velo_fov_deg[1], beams))
    az = np.arange(columns) * (2 * np.pi / columns)
    ee, aa = np.meshgrid(el, az, indexing="ij")
    d_sensor = np.stack([np.cos(ee) * np.cos(aa), np.cos(ee) * np.sin(aa), np.sin(ee)], -1).reshape(-1, 3)
    dirs = d_sensor @ velo_to_world[:3, :3].T
    origins = np.tile(velo_to_world[:3, 3], (len(dirs), 1))
    hit = scene.cast(origins, dirs)
    t = hit["t"]
    ok = (hit["prim"] >= 0) & (t < max_range) & (t > 1.0)
    mat = scene.mesh.material[np.where(ok, hit["prim"], 0)]
    cos = np.abs((hit["normal"] * dirs).sum(1))
    p_drop = 0.03 + 0.25 * (1 - cos) ** 3 + 0.6 * (mat == MATERIAL_ID["car_glass"])
    ok &= rng.random(len(t)) >= p_drop
    rng_noisy = t[ok] + rng.normal(0.0, 0.02, int(ok.sum()))
    xyz = d_sensor[ok] * rng_noisy[:, None]
    refl = REFLECTANCE[mat[ok]] * (0.55 + 0.45 * cos[ok]) * (1 + rng.normal(0.0, 0.05, int(ok.sum())))
    return np.column_stack([xyz, np.clip(refl, 0.0, 1.0)]).astype(np.float32)


def _ref_cast_down(scene, x, y):
    xx, yy = np.meshgrid(x, y)
    origins = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, 500.0)], 1)
    dirs = np.tile([0.0, 0.0, -1.0], (len(origins), 1))
    return origins, dirs, scene.cast(origins, dirs)


def ref_render_satellite(scene, tile, frame, centre_xy, light, seed):
    x, y = _pixel_grid(tile, frame, centre_xy)
    origins, dirs, hit = _ref_cast_down(scene, x, y)
    img = np.tile(np.asarray(MATERIALS[MATERIAL_ID["field"]].colour) * 0.8, (len(origins), 1))
    ok = hit["prim"] >= 0
    pts = origins[ok] + dirs[ok] * hit["t"][ok, None]
    img[ok] = ref_shade(scene, pts, hit["normal"][ok], dirs[ok], hit["prim"][ok], light, seed)
    rng = np.random.default_rng([seed, 5, tile.z, tile.x, tile.y])
    img = img * 0.95 + rng.normal(0.0, 0.015, img.shape)
    return np.round(np.clip(img, 0, 1) * 255).astype(np.uint8).reshape(TILE_SIZE, TILE_SIZE, 3)


def ref_render_roadmap(scene, tile, frame, centre_xy):
    import cv2

    x, y = _pixel_grid(tile, frame, centre_xy, pad=_PAD)
    n = len(x)
    _, _, hit = _ref_cast_down(scene, x, y)
    mat = np.where(hit["prim"] >= 0, scene.mesh.material[np.maximum(hit["prim"], 0)], 0).reshape(n, n)
    img = np.empty((n, n, 3), np.uint8)
    img[:] = ROADMAP_BACKGROUND
    for name, colour in ROADMAP_COLOURS.items():
        img[mat == MATERIAL_ID[name]] = colour
    kernel = np.ones((5, 5), np.uint8)
    for names, colour in (({"asphalt", "marking"}, ROADMAP_ROAD_CASING),
                          ({"roof", "facade"}, ROADMAP_BUILDING_OUTLINE)):
        mask = np.isin(mat, [MATERIAL_ID[m] for m in names]).astype(np.uint8)
        edge = (mask > 0) & (cv2.erode(mask, kernel) == 0)
        img[edge] = colour
    return img[_PAD:-_PAD, _PAD:-_PAD].copy()


# ---------------------------------------------------------------- tests
@pytest.fixture(scope="module")
def tiny():
    p = PRESETS["tiny"]
    world = generate_world(p, 0)
    return p, world, static_mesh(world, 0)


def test_rows_matmul_is_the_one_call_product():
    """Row blocks of the BLAS product give the one-call product's bits (rows over and under a block)."""
    rng = np.random.default_rng(0)
    for n in (1, 2047, 2048, 5000, 132352):
        a = rng.normal(size=(n, 3))
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        m = np.eye(4)
        m[:3, :3] = q
        assert rows_matmul(a, m[:3, :3].T).tobytes() == (a @ m[:3, :3].T).tobytes()
        assert rows_matmul(a, q[0]).tobytes() == (a @ q[0]).tobytes()


def test_value_noise_matches_reference():
    rng = np.random.default_rng(1)
    p = np.concatenate([rng.uniform(-300, 300, (4000, 3)), np.array([[0.0, 0.0, 0.0], [-0.0, 127.999, -128.0]])])
    for seed in (0, 3):
        assert value_noise(p, seed).tobytes() == ref_value_noise(p, seed).tobytes()


def test_frames_match_reference(tiny):
    """Two frames of each tiny drive: camera PNG bytes and LiDAR bytes as the reference renders them."""
    p, world, static = tiny
    rig = Rig(image_size=p.image_size)
    for d in plan_drives(world, p.n_sequences, p.route_m, p.frame_spacing_m, 0):
        arrays = MeshArrays.concat([static, cars_mesh(parked_cars(world, d.cars_seed))])
        new, ref = Scene(arrays), RefScene(arrays)
        local = generate_mod._vehicle_poses_local(d, rig)
        for k in (0, len(local) // 2):
            cam, velo = local[k] @ rig.cam_to_vehicle, local[k] @ rig.velo_to_vehicle
            out = []
            for scene, cam_fn, lidar_fn in ((new, render_camera, scan_lidar),
                                           (ref, ref_render_camera, ref_scan_lidar)):
                rng = np.random.default_rng([0, 7, d.index, k])
                img = cam_fn(scene, cam, rig, d.lighting, 0, rng)
                pts = lidar_fn(scene, velo, rig, p.lidar_beams, p.lidar_columns, p.lidar_range_m, rng)
                out.append((img, pts))
            (img, pts), (img_ref, pts_ref) = out
            assert img.dtype == img_ref.dtype and img.tobytes() == img_ref.tobytes()
            assert generate_mod._png_bytes(img) == generate_mod._png_bytes(img_ref)
            assert pts.dtype == pts_ref.dtype and pts.shape == pts_ref.shape and pts.tobytes() == pts_ref.tobytes()


def test_tiles_match_reference(tiny):
    p, world, static = tiny
    frame = KITTI360_FRAME
    cx, cy = (float(v) for v in frame.to_xy(generate_mod.DEFAULT_LAT, generate_mod.DEFAULT_LON))
    z20 = tile_set(frame, (cx, cy), p.extent_m / 2 + p.tile_margin_m, p.zooms)[20]
    sat = MeshArrays.concat([static, cars_mesh(parked_cars(world, 999))])
    road = map_mesh(world)
    for t in (z20[len(z20) // 3], z20[len(z20) // 2]):
        a = render_satellite(Scene(sat), t, frame, (cx, cy), AERIAL_LIGHTING, 0)
        b = ref_render_satellite(RefScene(sat), t, frame, (cx, cy), AERIAL_LIGHTING, 0)
        assert a.tobytes() == b.tobytes()
        a = render_roadmap(Scene(road), t, frame, (cx, cy))
        b = ref_render_roadmap(RefScene(road), t, frame, (cx, cy))
        assert a.tobytes() == b.tobytes()
