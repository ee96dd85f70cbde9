"""The generated room (gsplatloc.synthetic): format, exactness, conventions."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from gsplatloc.data.readers import colmap as colmap_reader
from gsplatloc.errors import SceneError
from gsplatloc.geometry import look_at, project, rotation_angle_deg
from gsplatloc.data.scene import Camera
from gsplatloc.synthetic import (
    SyntheticConfig, generate, layout, make_room, make_scene, render_view, room_of_scene, trajectory,
)

TINY = dict(width=160, height=120, num_mapping=12, num_query=4)


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory) -> Path:
    return make_scene(tmp_path_factory.mktemp("gen") / "room", seed=0, **TINY)


class _Faces(dict):
    """{frame name: (face ids, edge mask)} of a generated scene, each frame re-rendered on
    first use only (the tests read the faces of a few frames), and checked to be the frame
    that ``generate`` rendered."""

    def __init__(self, g):
        super().__init__()
        self.g = g
        self.frames = {f.name: f for f in g.mapping + g.queries}

    def __missing__(self, name: str):
        f, g = self.frames[name], self.g
        rgb, depth, face, edge = render_view(g.room, f.R, f.t, f.camera, return_faces=True)
        assert np.array_equal(rgb, g.images[name]) and np.array_equal(depth, g.depths[name])
        self[name] = (face, edge)
        return self[name]


@pytest.fixture(scope="module")
def gen320():
    """In memory, 320x240, with the face ids of the frames (for masks)."""
    g = generate(3, width=320, height=240, num_mapping=16, num_query=5)
    return g, _Faces(g)


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# --------------------------------------------------------------------------- format


def test_canonical_scene_is_valid(tiny_scene: Path):
    rec = pycolmap.Reconstruction(str(tiny_scene / "sparse" / "0"))
    assert rec.num_images() == 16
    assert rec.num_points3D() > 1000
    (cam,) = rec.cameras.values()
    assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (160, 120)
    fx, fy, cx, cy = cam.params
    assert fx == fy == pytest.approx(525.0 / 4) and (cx, cy) == (80.0, 60.0)

    queries = (tiny_scene / "test.txt").read_text().split()
    assert queries == [f"query_{i:04d}.png" for i in range(4)]
    names = sorted(img.name for img in rec.images.values())
    assert names == sorted([f"map_{i:04d}.png" for i in range(12)] + queries)
    for name in names:
        img = _read_rgb(tiny_scene / "images" / name)
        assert img.shape == (120, 160, 3)
        depth = cv2.imread(str(tiny_scene / "depths" / (Path(name).stem + ".png")), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.shape == (120, 160)
        assert depth.min() > 200 and depth.max() < 7000  # millimetres inside a 5 x 4 m room
    meta = json.loads((tiny_scene / "scene.json").read_text())
    assert meta["name"] == "generated_room" and meta["units"] == "metres" and meta["seed"] == 0
    assert "CC0" in meta["license"] and meta["generator"]["num_mapping"] == 12


def test_written_scene_matches_memory(tiny_scene: Path):
    """PNG is lossless, depth PNG is the rounded millimetre camera Z, poses round-trip."""
    g = generate(0, **TINY)
    rec = pycolmap.Reconstruction(str(tiny_scene / "sparse" / "0"))
    by_name = {img.name: img for img in rec.images.values()}
    for f in g.mapping + g.queries:
        assert np.array_equal(_read_rgb(tiny_scene / "images" / f.name), g.images[f.name])
        mm = cv2.imread(str(tiny_scene / "depths" / (Path(f.name).stem + ".png")), cv2.IMREAD_UNCHANGED)
        assert np.abs(mm / 1000.0 - g.depths[f.name]).max() <= 0.0005 + 1e-6
        T = by_name[f.name].cam_from_world()
        T = T() if callable(T) else T
        M = T.matrix()
        assert np.abs(M[:, :3] - f.R).max() < 1e-9 and np.abs(M[:, 3] - f.t).max() < 1e-9
    pts = np.array([p.xyz for p in rec.points3D.values()])
    assert len(pts) == len(g.points)


def test_loads_through_scene_reader(tiny_scene: Path):
    from gsplatloc.data import load_scene

    assert colmap_reader.detect(tiny_scene)  # the written scene is a COLMAP scene

    scene = load_scene(tiny_scene)
    assert len(scene.mapping) == 12 and len(scene.queries) == 4
    assert scene.units == "metres" and scene.has_depth


def test_room_of_scene_renders_the_written_images(tiny_scene: Path):
    """Later tests can rebuild the room from scene.json and ray-cast any pose."""
    room = room_of_scene(tiny_scene)
    g = generate(0, **TINY)
    q = g.queries[2]
    rgb, depth = render_view(room, q.R, q.t, q.camera)
    assert np.array_equal(rgb, _read_rgb(tiny_scene / "images" / q.name))
    room2, mp, qp = layout(0, SyntheticConfig(**TINY))
    assert room2.describe() == room.describe() and np.allclose(qp[2][1], q.t)
    # a perturbed pose renders a different, still valid view
    rgb2, depth2 = render_view(room, q.R, q.t + np.array([0.03, 0.0, 0.0]), q.camera)
    assert not np.array_equal(rgb2, rgb) and depth2.min() > 0.2


def test_deterministic_for_a_seed(tiny_scene: Path, tmp_path: Path):
    again = make_scene(tmp_path / "again", seed=0, **TINY)
    for sub in ("images/map_0003.png", "images/query_0001.png", "depths/map_0007.png",
                "sparse/0/images.txt", "sparse/0/points3D.txt", "test.txt", "scene.json"):
        assert (again / sub).read_bytes() == (tiny_scene / sub).read_bytes(), sub
    other = generate(1, **TINY)
    same = generate(0, **TINY)
    assert not np.array_equal(other.images["map_0000.png"], same.images["map_0000.png"])
    assert not np.allclose(other.mapping[0].t, same.mapping[0].t)
    assert other.room.describe() != same.room.describe()


# --------------------------------------------------------------------------- exactness


def _backproject(fa, depth_a, cam):
    """World points [H*W,3] of every pixel centre of frame a at depth_a (camera Z)."""
    H, W = depth_a.shape
    v, u = np.mgrid[0:H, 0:W]
    Xc = np.stack([(u + 0.5 - cam.cx) / cam.fx * depth_a, (v + 0.5 - cam.cy) / cam.fy * depth_a, depth_a], -1)
    return (Xc.reshape(-1, 3) - fa.t) @ fa.R  # R^T (x - t)


def _reproject(fa, fb, depth_a, cam):
    """Pixels of frame a back-projected with depth_a, projected into frame b."""
    return project(_backproject(fa, depth_a, cam), fb.R, fb.t, cam.K)


def _bilinear(img, x, y):
    """img [H,W(,C)] at OpenCV-convention points (pixel centre = integer)."""
    x0 = np.floor(x).astype(int)
    y0 = np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    if img.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    return (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x0 + 1] * fx * (1 - fy)
            + img[y0 + 1, x0] * (1 - fx) * fy + img[y0 + 1, x0 + 1] * fx * fy)


def _covisible(faces, fa, fb, depth_a, cam, strict=False):
    """Reproject frame a into b: OpenCV points (x, y), depths z in b and the mask of
    pixels that are on the same face at all four bilinear neighbours in b (visible in
    both, away from depth edges); ``strict`` also drops b's anti-aliased edge pixels."""
    H, W = depth_a.shape
    uv, z = _reproject(fa, fb, depth_a.astype(np.float64), cam)
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    ok = (x >= 0) & (y >= 0) & (x < W - 1) & (y < H - 1) & (z > 0)
    face_a, edge_a = faces[fa.name]
    face_b, edge_b = faces[fb.name]
    x0 = np.clip(np.floor(x).astype(int), 0, W - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, H - 2)
    ok &= ~edge_a.reshape(-1)
    for dy in (0, 1):
        for dx in (0, 1):
            ok &= face_b[y0 + dy, x0 + dx] == face_a.reshape(-1)
            if strict:
                ok &= ~edge_b[y0 + dy, x0 + dx]
    return x, y, z, ok


def _pairs(g):
    m = g.mapping
    return [(m[0], m[1]), (m[5], m[6]), (m[10], m[12]), (g.queries[0], None), (g.queries[3], None)]


def _nearest_mapping(g, q):
    return min(g.mapping, key=lambda f: np.linalg.norm(f.center - q.center)
               + 0.02 * rotation_angle_deg(f.R, q.R))


@pytest.mark.parametrize("quantised", [False, True])
def test_depth_reprojection_is_exact(gen320, quantised):
    """A pixel back-projected with its depth lands, in another frame, where that frame's
    depth agrees: to float precision with float depth, to 1 mm with the PNG millimetres."""
    g, faces = gen320
    cam = g.mapping[0].camera
    checked = 0
    for fa, fb in _pairs(g):
        fb = fb or _nearest_mapping(g, fa)
        da, db = g.depths[fa.name], g.depths[fb.name]
        if quantised:
            da, db = np.round(da * 1000) / 1000, np.round(db * 1000) / 1000
        x, y, z, ok = _covisible(faces, fa, fb, da, cam)
        assert ok.mean() > 0.2, (fa.name, fb.name)
        # inverse depth is affine in the pixel coordinates on a plane: bilinear is exact
        zb = 1.0 / _bilinear(1.0 / db.astype(np.float64), x[ok], y[ok])
        err = np.abs(zb - z[ok])
        if quantised:
            assert np.median(err) < 0.0006 and err.max() < 0.0025, (fa.name, fb.name, err.max())
        else:
            assert err.max() < 2e-5, (fa.name, fb.name, err.max())
        checked += ok.sum()
    assert checked > 50000


def test_photometric_consistency(gen320):
    """Lambertian world: colours agree across views up to anti-aliasing (mip filtering)."""
    g, faces = gen320
    cam = g.mapping[0].camera
    H, W = cam.height, cam.width
    for fa, fb in _pairs(g):
        fb = fb or _nearest_mapping(g, fa)
        x, y, z, ok = _covisible(faces, fa, fb, g.depths[fa.name], cam, strict=True)
        ca = g.images[fa.name].reshape(-1, 3)[ok].astype(np.float64)
        cb = _bilinear(g.images[fb.name].astype(np.float64), x[ok], y[ok])
        diff = np.abs(ca - cb).mean(axis=1)
        assert np.median(diff) < 2.5 and np.percentile(diff, 90) < 8.0, (fa.name, fb.name, np.median(diff))
        # a pose 2 cm off is clearly worse: the colours carry the geometry
        Xw = _backproject(fa, g.depths[fa.name].astype(np.float64), cam)[ok]
        uvw, _ = project(Xw, fb.R, fb.t + np.array([0.02, 0.0, 0.0]), cam.K)
        inside = (uvw[:, 0] > 1) & (uvw[:, 1] > 1) & (uvw[:, 0] < W - 1) & (uvw[:, 1] < H - 1)
        cw = _bilinear(g.images[fb.name].astype(np.float64), uvw[inside, 0] - 0.5, uvw[inside, 1] - 0.5)
        assert np.abs(ca[inside] - cw).mean() > 2 * diff[inside].mean() + 0.5, (fa.name, fb.name)


def test_pixel_convention_wall_and_floor():
    """Camera facing a wall squarely: depth is exactly the distance; below the wall-floor
    line (at v = cy + fy h / d in image points) the floor depth is fy h / (v + 0.5 - cy)."""
    room = make_room(0, furniture=False)
    cam = Camera(64, 48, 40.0, 40.0, 31.3, 20.7)  # off-centre principal point on purpose
    d, h = 1.7, 0.55
    C = np.array([2.5, d, h])  # wall y = 0 is 1.7 m ahead when looking along -y
    R, t = look_at(C, C + np.array([0.0, -1.0, 0.0]))
    rgb, depth = render_view(room, R, t, cam)
    vline = cam.cy + cam.fy * h / d  # image row where the wall meets the floor
    vc = np.arange(cam.height) + 0.5
    wall = vc < vline
    # rays above the wall-floor line hit the wall, which is fronto-parallel at distance d
    assert np.abs(depth[wall] - d).max() < 1e-5
    fl = depth[~wall]
    expected = cam.fy * h / (vc[~wall] - cam.cy)
    assert np.abs(fl - expected[:, None]).max() < 1e-5
    # a half-pixel shift of the convention would be far outside that tolerance
    shifted = cam.fy * h / (vc[~wall] - 0.5 - cam.cy)
    assert np.abs(fl - shifted[:, None]).min() > 1e-3
    assert rgb.std() > 5


def test_pixel_convention_box_top():
    """Looking straight down at a box: pixels whose centre (u+0.5, v+0.5) falls inside the
    projected top face see it at exactly the analytic depth, the others see further."""
    room = make_room(2)
    box = room.boxes[6]  # the low table in the middle, nothing on it
    cam = Camera(80, 60, 50.0, 50.0, 41.3, 29.8)
    top = box.z0 + box.size[2]
    C = np.array([box.center[0] + 0.05, box.center[1] - 0.03, top + 0.9])
    R, t = look_at(C, C + np.array([0.0, 0.0, -1.0]))
    _, depth = render_view(room, R, t, cam)
    quad, _ = project(box.corners()[1::2], R, t, cam.K)  # the four top corners (k = +1)
    quad = quad[[0, 1, 3, 2]]  # in order around the face
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    p = np.stack([u + 0.5, v + 0.5], -1).reshape(-1, 2)
    x, y = quad[:, 0], quad[:, 1]
    orient = np.sign(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    dists = []
    for i in range(4):
        a, b = quad[i], quad[(i + 1) % 4]
        e = (b - a) / np.linalg.norm(b - a)
        dists.append(orient * (e[0] * (p[:, 1] - a[1]) - e[1] * (p[:, 0] - a[0])))  # px, > 0 inside
    margin = np.min(dists, axis=0)
    d = depth.reshape(-1)
    inside = margin > 1e-3
    outside = margin < -1e-3
    assert inside.sum() > 200 and outside.sum() > 200
    assert np.abs(d[inside] - 0.9).max() < 1e-5
    assert d[outside].min() > 0.9 + 1e-3


# --------------------------------------------------------------------------- trajectories


def test_trajectories_smooth_and_clear():
    cfg = SyntheticConfig()
    room = make_room(0)
    mp = trajectory(room, cfg.num_mapping, "mapping", 0)
    qp = trajectory(room, cfg.num_query, "query", 0)
    cm = np.array([-R.T @ t for R, t in mp])
    cq = np.array([-R.T @ t for R, t in qp])
    assert room.clearance(np.concatenate([cm, cq])).min() >= cfg.min_clearance
    assert np.all((cm[:, 2] > 1.1) & (cm[:, 2] < 1.8))
    steps = np.linalg.norm(np.diff(np.concatenate([cm, cm[:1]]), axis=0), axis=1)
    assert steps.max() < 0.25 and steps.min() > 0.02  # a hand-held walk, closed loop
    turns = [rotation_angle_deg(mp[i][0], mp[(i + 1) % len(mp)][0]) for i in range(len(mp))]
    assert max(turns) < 20.0
    # queries are a separate walk: none near a mapping pose
    dmin = np.linalg.norm(cq[:, None] - cm[None], axis=2).min(axis=1)
    assert dmin.min() > 0.15


def test_queries_see_mapped_surfaces():
    """With the default trajectories (at low resolution), nearly every query pixel
    back-projects close to a points3D point, which come from mapping frames only."""
    from scipy.spatial import cKDTree

    g = generate(0, width=160, height=120, point_stride=2)
    assert len(g.mapping) == 60 and len(g.queries) == 18
    tree = cKDTree(g.points)
    cam = g.mapping[0].camera
    for q in g.queries:
        dist, _ = tree.query(_backproject(q, g.depths[q.name].astype(np.float64), cam))
        assert np.mean(dist < 0.1) > 0.95, (q.name, np.mean(dist < 0.1))
    # the point cloud lies on the surfaces
    assert g.room.clearance(g.points).max() < 1e-4


def test_default_point_cloud_size():
    """points3D at the defaults: ~10k-50k points (checked on a few frames' worth)."""
    g = generate(0, width=320, height=240, num_mapping=60, num_query=1, point_stride=2)
    assert 10000 < len(g.points) < 50000


def test_images_are_photos(gen320):
    g, _ = gen320
    for name, img in list(g.images.items())[::4]:
        grey = img.astype(np.float64).mean(axis=2)
        assert img.std() > 20, name
        gx, gy = np.diff(grey, axis=1), np.diff(grey, axis=0)
        assert np.mean(np.abs(gx)) + np.mean(np.abs(gy)) > 3.0, name
        assert len(np.unique(img.reshape(-1, 3), axis=0)) > 2000, name


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("kwargs, match", [
    (dict(width=0), "image size"),
    (dict(height=-5), "image size"),
    (dict(num_mapping=1), "num_mapping"),
    (dict(num_query=0), "num_query"),
    (dict(seed=-1), "seed"),
    (dict(room_size=(5.0, 0.0, 2.6)), "room size"),
])
def test_bad_input(tmp_path: Path, kwargs, match):
    with pytest.raises(SceneError, match=match) as exc:
        make_scene(tmp_path / "bad", **kwargs)
    assert "\n" not in str(exc.value)
    assert not (tmp_path / "bad").exists()


def test_unknown_option(tmp_path: Path):
    with pytest.raises(SceneError, match="unknown scene option"):
        make_scene(tmp_path / "bad", num_frames=3)


def test_existing_output(tiny_scene: Path):
    with pytest.raises(SceneError, match="already exists") as exc:
        make_scene(tiny_scene, **TINY)
    assert "\n" not in str(exc.value) and str(tiny_scene) in str(exc.value)


def test_empty_existing_output_is_written(tmp_path: Path):
    """An existing empty folder (what a writability check leaves) is written into; with
    ``overwrite`` a non-empty one is replaced."""
    (tmp_path / "empty").mkdir()
    out = make_scene(tmp_path / "empty", seed=0, **TINY)
    assert (out / "scene.json").is_file()
    (out / "extra.txt").write_text("x")
    make_scene(out, seed=0, overwrite=True, **TINY)
    assert (out / "scene.json").is_file() and not (out / "extra.txt").exists()
