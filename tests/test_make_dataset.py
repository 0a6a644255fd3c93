"""Mesh ray casting and shading, mesh datasets, the built-in scene and the make_dataset CLI."""

import json
import math
import subprocess

import numpy as np
import pytest
import torch
import trimesh
from reference import look_at, pinhole_dirs

from picawarp.cli import make_dataset
from picawarp.data import nerf_synthetic, scenes

CPU = "cpu"


def _cube(colour=(200, 100, 50)):
    mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))  # [-0.5, 0.5]^3
    mesh.visual.face_colors = (*colour, 255)
    return mesh


def _camera(W, H, fov_x=0.8):
    f = 0.5 * W / math.tan(0.5 * fov_x)
    return np.array([f, f, W / 2, H / 2])


def test_raycast_depth_face_normal_barycentrics():
    cube = _cube()
    r = scenes.MeshRenderer(cube, CPU)
    o = torch.tensor([[0.1, -0.2, 3.0], [3.0, 0.25, 0.1], [2.0, 2.0, 2.0], [0.0, 0.0, 0.0]])
    d = torch.nn.functional.normalize(torch.tensor([[0, 0, -1.0], [-1.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]]), dim=1)
    hits = r.cast(o, d)
    assert hits["hit"].tolist() == [1, 1, 0, 1]
    torch.testing.assert_close(hits["depth"][[0, 1, 3]], torch.tensor([2.5, 2.5, 0.5]))
    assert math.isinf(hits["depth"][2]) and hits["face"][2] == -1
    torch.testing.assert_close(hits["normal"][[0, 1, 3]].abs(), torch.tensor([[0, 0, 1.0], [1.0, 0, 0], [0, 1.0, 0]]))
    # barycentrics rebuild the hit point from the face's corners
    for k in (0, 1, 3):
        corners = torch.as_tensor(cube.vertices[cube.faces[hits["face"][k]]], dtype=torch.float32)
        torch.testing.assert_close(hits["bary"][k] @ corners, o[k] + hits["depth"][k] * d[k])
        assert torch.all(hits["bary"][k] >= -1e-6) and abs(hits["bary"][k].sum() - 1) < 1e-6


def test_cube_from_above_depth_alpha_and_shading_match_the_analytic_values():
    """Camera at +4z looking down at the unit cube: the top face z = 0.5 fills |u - cx| < f / 7."""
    W = H = 33  # odd: the centre pixel's centre is the principal point
    K = _camera(W, H)
    f, c = K[0], K[2]
    c2w = look_at((0.0, 0.0, 4.0), up=(0.0, 1.0, 0.0))
    rgba, depth = scenes.render_mesh(_cube(), c2w, K, H, W, supersample=3, device=CPU)
    rgba, depth = rgba[0].double(), depth[0].double()
    assert abs(depth[16, 16] - 3.5) < 1e-6
    # an off-centre pixel by hand: (u, v) = (20.5, 13.5), d_cam = ((u - c)/f, -(v - c)/f, -1);
    # the world ray is d_cam / |d_cam|, it meets z = 0.5 after t = 3.5 |d_cam|
    x, y = 20, 13
    d_cam = np.array([(x + 0.5 - c) / f, -(y + 0.5 - c) / f, -1.0])
    assert np.all(np.abs(3.5 * d_cam[:2]) < 0.5)  # on the top face
    assert abs(depth[y, x] - 3.5 * np.linalg.norm(d_cam)) < 1e-5
    # and every pixel through the top face, from the float64 reference camera
    u, v = torch.meshgrid(torch.arange(W) + 0.5, torch.arange(H) + 0.5, indexing="xy")
    dirs = pinhole_dirs(c2w, f, f, c, c, u.double(), v.double())
    t = 3.5 / -dirs[..., 2]
    p = t[..., None] * dirs
    on_top = (p[..., 0].abs() < 0.5) & (p[..., 1].abs() < 0.5)
    torch.testing.assert_close(depth[on_top], t[on_top], rtol=1e-6, atol=1e-6)
    assert torch.all(torch.isinf(depth[~on_top]))
    # alpha: 1 exactly where the whole pixel sees the top face, 0 exactly where none of it does
    half = f * 0.5 / 3.5  # the face's half-width in pixels
    lo_px, hi_px = torch.arange(W).double(), torch.arange(W).double() + 1
    inside_1d = (lo_px > c - half) & (hi_px < c + half)
    outside_1d = (hi_px < c - half) | (lo_px > c + half)
    inside = inside_1d[:, None] & inside_1d[None, :]
    outside = outside_1d[:, None] | outside_1d[None, :]
    assert inside.sum() > 50 and outside.sum() > 50
    assert torch.all(rgba[..., 3][inside] == 1) and torch.all(rgba[..., 3][outside] == 0)
    assert abs(rgba[..., 3].sum() - (2 * half) ** 2) < 0.2 * 8 * half  # coverage ~ area, edges antialiased
    # colour: albedo (ambient + sum_k I_k max(0, n . l_k)) with n = +z
    light = scenes.AMBIENT + sum(p * max(0.0, d[2] / np.linalg.norm(d)) for d, p in scenes.LIGHTS)
    expected = torch.tensor([200, 100, 50], dtype=torch.float64) / 255 * light
    torch.testing.assert_close(rgba[..., :3][inside], expected.expand(int(inside.sum()), 3), atol=1e-6, rtol=0)
    assert torch.all(rgba[..., :3][outside] == 0)


def test_oblique_view_of_a_plane_matches_ray_plane_depth_everywhere():
    plane = trimesh.Trimesh(vertices=[[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]],
                            faces=[[0, 1, 2], [0, 2, 3]])
    W, H = 24, 18
    K = _camera(W, H, fov_x=1.0)
    eye = torch.tensor([0.5, -3.0, 2.0], dtype=torch.float64)
    c2w = look_at(eye, target=(0.2, 0.3, 1.0))
    rgba, depth = scenes.render_mesh(plane, c2w, K, H, W, supersample=1, device=CPU)
    u, v = torch.meshgrid(torch.arange(W) + 0.5, torch.arange(H) + 0.5, indexing="xy")
    dirs = pinhole_dirs(c2w, *K, u.double(), v.double())
    t = -eye[2] / dirs[..., 2]  # o_z + t d_z = 0
    p = eye + t[..., None] * dirs
    hit = (t > 0) & (p[..., :2].abs().max(-1).values < 50)
    far = hit & (p[..., :2].abs().max(-1).values > 49)  # grazing hits near the edge: skip
    assert 0 < hit.sum() < W * H  # the horizon is in view
    torch.testing.assert_close(depth[0].double()[hit & ~far], t[hit & ~far], rtol=1e-5, atol=1e-5)
    assert torch.equal(rgba[0, ..., 3][~far] == 1, hit[~far]) and torch.all(torch.isinf(depth[0][~hit]))
    assert torch.all(rgba[0, ..., 3][~hit & ~far] == 0)


def test_vertex_colours_are_interpolated():
    tri = trimesh.Trimesh(vertices=[[-1, -1, 0], [1, -1, 0], [0, 1, 0]], faces=[[0, 1, 2]], process=False)
    tri.visual.vertex_colors = [[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255]]
    colors = scenes.corner_colors(tri)
    np.testing.assert_allclose(colors[0], np.eye(3))
    r = scenes.MeshRenderer(tri, CPU, lights=(((0.0, 0.0, 1.0), 0.5),), ambient=0.5)
    o = torch.tensor([[0.0, 0.0, 2.0], [0.5, -0.5, -2.0]])
    d = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])  # from above, and from below
    hits = r.cast(o, d)
    rgb = r.shade(d, hits)
    # the side seen is shaded: lit from above (light 1), only ambient from below (light 0.5)
    torch.testing.assert_close(rgb, hits["bary"] * torch.tensor([[1.0], [0.5]]), atol=1e-6, rtol=0)
    torch.testing.assert_close(hits["bary"][0], torch.tensor([0.25, 0.25, 0.5]))


def test_normalization_round_trip_and_cameras():
    mesh = trimesh.creation.box(extents=(4.0, 2.0, 1.0))
    mesh.apply_translation((10.0, -3.0, 2.0))
    normalized, norm = scenes.normalize_mesh(mesh, box_half=1.25, margin=0.25)
    np.testing.assert_allclose(normalized.bounds, [[-1, -0.5, -0.25], [1, 0.5, 0.25]], atol=1e-12)
    assert norm == {"scale": 0.5, "offset": [10.0, -3.0, 2.0]}
    np.testing.assert_allclose(scenes.denormalize_points(normalized.vertices, norm), mesh.vertices, atol=1e-12)
    np.testing.assert_allclose(scenes.scene_box(normalized, 0.25), [[-1.25, -0.75, -0.5], [1.25, 0.75, 0.5]])
    c2w = scenes.sphere_cameras(50, 3.0, hemisphere=True, seed=1)
    eyes = c2w[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(eyes, axis=1), 3.0)
    assert np.all(eyes[:, 2] > 0)
    np.testing.assert_allclose(c2w[:, :3, 2], eyes / 3.0, atol=1e-12)  # looking at the origin (down -Z)
    np.testing.assert_allclose(c2w[:, :3, :3].transpose(0, 2, 1) @ c2w[:, :3, :3], np.broadcast_to(np.eye(3), (50, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(c2w[:, 2, 0], 0, atol=1e-12)  # image x stays horizontal (+Z up)
    np.testing.assert_array_equal(c2w, scenes.sphere_cameras(50, 3.0, hemisphere=True, seed=1))
    assert not np.allclose(c2w, scenes.sphere_cameras(50, 3.0, hemisphere=True, seed=2))
    full = scenes.sphere_cameras(400, 1.0)[:, :3, 3]
    assert abs(full.mean(0)).max() < 0.02  # a Fibonacci sphere is balanced


def test_write_load_round_trip_reproduces_cameras_and_images(tmp_path):
    mesh = _cube((30, 160, 220))
    mesh.apply_scale((2.0, 1.0, 1.0))
    info = scenes.make_mesh_dataset(mesh, tmp_path, n_train=4, n_val=2, n_test=0, H=20, W=24, fov=50,
                                    seed=3, progress=False, device=CPU)
    assert sorted(p.name for p in tmp_path.iterdir()) == [scenes.SCENE_MESH_FILE, "train", "transforms_train.json",
                                                         "transforms_val.json", "val"]
    s = nerf_synthetic.load_split(tmp_path, "train", background=(0, 0, 0))
    expected = scenes.sphere_cameras(4, info["radius"], seed=3 * 3 + 0)
    np.testing.assert_allclose(s.c2w.numpy(), expected, atol=1e-6)
    f = 0.5 * 24 / math.tan(math.radians(25))
    np.testing.assert_allclose(s.intrinsics.numpy(), [[f, f, 12, 10]] * 4, rtol=1e-6)
    torch.testing.assert_close(s.box, torch.tensor([[-1.25, -0.75, -0.75], [1.25, 0.75, 0.75]]))
    assert s.normalization == {"scale": 1.0, "offset": [0.0, 0.0, 0.0]}
    # re-rendering from the loaded cameras gives the stored pixels (8-bit)
    normalized, _ = scenes.normalize_mesh(mesh)
    rgba, _ = scenes.MeshRenderer(normalized, CPU).render(s.c2w[1], s.intrinsics[1], 20, 24, seed=(9 * 1000003 + 1))
    np.testing.assert_allclose(s.alpha[1].numpy(), scenes.to_uint8(rgba)[..., 3] / 255.0, atol=1e-6)
    assert 0.05 < s.alpha.mean() < 0.9
    assert len(nerf_synthetic.load_split(tmp_path, "val")) == 2
    loaded = trimesh.load(tmp_path / scenes.SCENE_MESH_FILE)
    np.testing.assert_allclose(loaded.bounds, normalized.bounds, atol=1e-6)


def test_load_mesh_reads_files_and_joins_scenes(tmp_path):
    box, ball = trimesh.creation.box(), trimesh.creation.icosphere(subdivisions=1)
    ball.apply_translation((2.0, 0.0, 0.0))
    trimesh.Scene([box, ball]).export(tmp_path / "two.glb")
    joined = scenes.load_mesh(tmp_path / "two.glb")
    assert len(joined.faces) == len(box.faces) + len(ball.faces)
    np.testing.assert_allclose(joined.bounds, [[-0.5, -1, -1], [3, 1, 1]], atol=1e-6)
    for ext in ("obj", "ply", "off", "stl"):
        box.export(tmp_path / f"box.{ext}")
        assert len(scenes.load_mesh(tmp_path / f"box.{ext}").faces) == 12


def test_builtin_scene_has_flat_and_curved_coloured_parts_inside_the_box(tmp_path):
    mesh = scenes.builtin_scene_mesh()
    assert np.all(np.abs(mesh.bounds) <= 1.0)
    assert len(np.unique(mesh.visual.face_colors, axis=0)) == len(scenes.BUILTIN_PARTS)
    axis_aligned = (np.abs(mesh.face_normals).max(1) > 1 - 1e-9)
    assert 0.05 < np.average(axis_aligned, weights=mesh.area_faces) < 0.7  # flat and curved
    info = scenes.builtin_dataset(tmp_path, res=16, n_train=3, n_val=1, n_test=1, progress=False, device=CPU)
    box = np.asarray(info["box"])
    assert np.all(box[0] >= -1.25) and np.all(box[1] <= 1.25)
    s = nerf_synthetic.load_split(tmp_path, "test")
    assert (len(s), s.H, s.W) == (1, 16, 16) and 0.1 < s.alpha.mean() < 0.9


# ---- the CLI ---------------------------------------------------------------------------------

def _assert_one_line_error(result, pattern):
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.stderr and pattern in lines[0]


def test_cli_bad_meshes_exit_2_with_one_line(tmp_path, capsys):
    out = tmp_path / "out"
    _assert_one_line_error(_main(capsys, tmp_path / "missing.obj", out), "does not exist")
    (tmp_path / "junk.glb").write_bytes(b"junk")
    _assert_one_line_error(_main(capsys, tmp_path / "junk.glb", out), "cannot read mesh")
    (tmp_path / "points.ply").write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n"
                                         "property float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n")
    _assert_one_line_error(_main(capsys, tmp_path / "points.ply", out), "no faces in it")
    bad_args = _main(capsys, "builtin", out, "--res", 1, 2, 3)  # argparse's way: usage, then the error
    assert bad_args.returncode == 2 and bad_args.stderr.splitlines()[-1] == "error: --res takes W or W H, not 3 numbers"
    assert not out.exists()


def test_cli_writes_a_dataset_and_never_overwrites_without_flag(tmp_path, capsys):
    mesh = tmp_path / "cube.obj"
    _cube().export(mesh)
    out = tmp_path / "out"
    args = ["--views", 2, "--val", 1, "--test", 1, "--res", 12, 10, "--quiet"]
    done = _main(capsys, mesh, out, *args)
    assert done.returncode == 0 and "wrote 4 views of 12x10" in done.stdout, done.stderr
    meta = json.loads((out / "transforms_train.json").read_text())
    assert len(meta["frames"]) == 2 and nerf_synthetic.BOX_KEY in meta and nerf_synthetic.NORMALIZATION_KEY in meta
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    _assert_one_line_error(_main(capsys, "builtin", out, *args), "not empty")
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before
    assert _main(capsys, "builtin", out, *args[:6], "--res", 8, "--overwrite", "--quiet").returncode == 0
    assert nerf_synthetic.load_split(out, "train").W == 8


def _main(capsys, *args):
    """The CLI's main in this process (faster than a new one), as a CompletedProcess."""
    capsys.readouterr()
    try:
        rc = make_dataset.main(list(map(str, args)))
    except SystemExit as e:
        rc = e.code
    captured = capsys.readouterr()
    return subprocess.CompletedProcess(args, rc, captured.out, captured.err)


@pytest.mark.parametrize("scale, offset", [(1e-9, 0.0), (1e30, 0.0), (1e6, 1e12)])
def test_meshes_of_any_scale_and_place_make_a_dataset(tmp_path, scale, offset):
    """trimesh's vertex merging (an absolute tolerance) once collapsed tiny meshes and meshes
    far from the origin to a point ("zero extent"); they are normalized into the box like any."""
    import trimesh

    from picawarp.data import scenes

    m = trimesh.creation.icosphere(subdivisions=2)
    m.vertices = m.vertices * scale + offset
    m.export(tmp_path / "m.ply")
    info = scenes.make_mesh_dataset(tmp_path / "m.ply", tmp_path / "d", n_train=2, n_val=1, n_test=1,
                                    H=8, W=8, progress=False)
    assert (tmp_path / "d" / "transforms_train.json").is_file() and info["radius"] > 0
    assert len(scenes.load_mesh(tmp_path / "d" / scenes.SCENE_MESH_FILE).vertices) == len(m.vertices)
