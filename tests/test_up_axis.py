"""A mesh's up axis (--up): found or given, turned to +Z before its dataset is rendered, recorded
and undone on the way back to the mesh's own coordinates."""

import json
import subprocess

import numpy as np
import pytest
import trimesh

from picawarp.checks import UserError
from picawarp.cli import make_dataset
from picawarp.cli import train as train_cli
from picawarp.data import nerf_synthetic, scenes, up_axis
from picawarp.train import config
from picawarp.train.run import DATASET_SOURCE, dataset_root

CPU = "cpu"
SMALL = dict(n_train=1, n_val=0, n_test=1, H=8, W=8, supersample=1, progress=False, device=CPU)
BASE_TOP = 0.3  # the pedestal's base: y in [0, 0.3] (Y-up), its column above up to y = 2


def pedestal(up="+y", place=(5.0, -2.0, 1.0)):
    """A wide flat base (2 x 0.3 x 1.6) with a thin column (0.4 x 1.7 x 0.4) standing on it off
    centre, modelled Y-up with the base's bottom at y = 0, then turned so that its up is ``up``
    and moved to ``place``."""
    base = trimesh.creation.box(extents=(2.0, BASE_TOP, 1.6))
    base.apply_translation((0.0, BASE_TOP / 2, 0.0))
    column = trimesh.creation.box(extents=(0.4, 1.7, 0.4))
    column.apply_translation((0.3, BASE_TOP + 0.85, 0.2))
    mesh = trimesh.util.concatenate([base, column])
    # y-up -> +z (rotation_to_z("+y")), then +z -> up (the inverse of rotation_to_z(up))
    turn = up_axis.rotation_to_z(up).T @ up_axis.rotation_to_z("+y")
    mesh.vertices = mesh.vertices @ turn.T + np.asarray(place)
    return mesh


@pytest.mark.parametrize("up", ["auto", "+y"])
def test_a_y_up_obj_is_rendered_base_down(tmp_path, up):
    """A Y-up OBJ, --up auto or +y: in the scene its base's bottom is the lowest (+Z up), the
    column's top the highest, the lowest vertices span the wide base; the recorded rotation is
    proper and undoing the normalization gives the file's own coordinates back."""
    path = tmp_path / "pedestal.obj"
    pedestal("+y").export(path)
    info = scenes.make_mesh_dataset(path, tmp_path / "d", up=up, **SMALL)
    assert info["up"] == "+y"
    source = scenes.load_mesh(path)  # the vertices in the order scene_mesh.ply keeps them
    scene = trimesh.load(tmp_path / "d" / scenes.SCENE_MESH_FILE, process=False)
    y, z = source.vertices[:, 1], scene.vertices[:, 2]
    assert len(z) == len(y)
    np.testing.assert_array_equal(np.isclose(z, z.min(), atol=1e-6), np.isclose(y, y.min()))
    np.testing.assert_array_equal(np.isclose(z, z.max(), atol=1e-6), np.isclose(y, y.max()))
    base = y <= y.min() + BASE_TOP + 1e-9
    assert z[base].max() <= z[~base].min() + 1e-6  # the base below the column
    lowest = scene.vertices[np.isclose(z, z.min(), atol=1e-6)]
    spans = np.sort(lowest[:, :2].max(0) - lowest[:, :2].min(0))
    np.testing.assert_allclose(spans, np.array([1.6, 2.0]) * info["normalization"]["scale"], rtol=1e-6)
    meta = json.loads((tmp_path / "d" / "transforms_train.json").read_text())
    R = np.array(meta[nerf_synthetic.NORMALIZATION_KEY]["rotation"])
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])
    assert meta[nerf_synthetic.UP_KEY]["axis"] == "+y"
    split = nerf_synthetic.load_split(tmp_path / "d", "test")
    np.testing.assert_allclose(scenes.denormalize_points(scene.vertices, split.normalization),
                               source.vertices, atol=1e-5)


def test_up_plus_z_leaves_a_y_up_obj_on_its_side(tmp_path):
    """--up +z renders the file as stored: the Y-up pedestal's base is then not at the bottom."""
    path = tmp_path / "pedestal.obj"
    pedestal("+y").export(path)
    info = scenes.make_mesh_dataset(path, tmp_path / "d", up="+z", **SMALL)
    source = scenes.load_mesh(path)
    z = trimesh.load(tmp_path / "d" / scenes.SCENE_MESH_FILE, process=False).vertices[:, 2]
    y = source.vertices[:, 1]
    assert info["up"] == "+z" and "rotation" not in info["normalization"]
    assert not np.array_equal(np.isclose(z, z.min(), atol=1e-6), np.isclose(y, y.min()))


@pytest.mark.parametrize("up", list(up_axis.UP_AXES))
@pytest.mark.parametrize("suffix", [".obj", ".ply", ".glb", ".stl"])
def test_auto_finds_the_base_whichever_way_the_file_has_it(tmp_path, up, suffix):
    """The pedestal stored with each of the six axes up, in files of either convention: auto
    finds that axis (the format's convention where it stands that way, else its base)."""
    path = tmp_path / f"pedestal{suffix}"
    pedestal(up).export(path)
    mesh = scenes.load_mesh(path)
    chosen, how = up_axis.choose_up(mesh, "auto", path)
    assert chosen == up, how
    assert ("convention, and the mesh stands" in how) == (up == up_axis.format_up(path))


def test_auto_keeps_the_convention_for_a_mesh_with_no_base(tmp_path):
    """A ball stands on no base: auto takes the format's convention."""
    ball = trimesh.creation.icosphere(subdivisions=3)
    for suffix, expected in ((".obj", "+y"), (".glb", "+y"), (".ply", "+z"), (".off", "+z")):
        path = tmp_path / f"ball{suffix}"
        ball.export(path)
        chosen, how = up_axis.choose_up(scenes.load_mesh(path), "auto", path)
        assert chosen == expected and "no axis" in how
    assert up_axis.choose_up(ball, "auto")[0] == "+z"  # a mesh in memory
    assert up_axis.choose_up(ball, "-x", "ball.obj") == ("-x", "given")


def test_a_mesh_turned_off_the_axes_takes_the_convention():
    """A pedestal stored Z-up and then tilted 4 degrees stands on no level ground plane: auto
    takes the format's convention (+y for an OBJ, +z for a PLY), as for a mesh with no base."""
    mesh = pedestal("+z")
    c, s = np.cos(np.radians(4)), np.sin(np.radians(4))
    mesh.vertices = mesh.vertices @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]]).T
    for name, expected in (("tilted.obj", "+y"), ("tilted.ply", "+z")):
        chosen, how = up_axis.choose_up(mesh, "auto", name)
        assert chosen == expected and "no axis" in how


def test_rotations_are_proper_and_take_each_axis_to_plus_z():
    for up, direction in up_axis.UP_AXES.items():
        R = up_axis.rotation_to_z(up)
        np.testing.assert_array_equal(R @ R.T, np.eye(3))
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_array_equal(R @ np.array(direction, np.float64), [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(up_axis.rotation_to_z("+y") @ [1.0, 2.0, 3.0], [1.0, -3.0, 2.0])
    with pytest.raises(ValueError):
        up_axis.rotation_to_z("auto")


def test_a_gltf_scene_graph_is_applied_when_loading(tmp_path):
    """A GLB whose node turns and moves its mesh: load_mesh gives the mesh where the node puts
    it, and auto finds it standing Y-up there."""
    lying = pedestal("+x", place=(0.0, 0.0, 0.0))
    node = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1])  # +x -> +y
    node[:3, 3] = [10.0, 0.0, -3.0]
    scene = trimesh.Scene()
    scene.add_geometry(lying, transform=node)
    scene.export(tmp_path / "posed.glb")
    loaded = scenes.load_mesh(tmp_path / "posed.glb")
    expected = lying.vertices @ node[:3, :3].T + node[:3, 3]
    np.testing.assert_allclose(loaded.bounds, [expected.min(0), expected.max(0)], atol=1e-5)
    assert up_axis.choose_up(loaded, "auto", tmp_path / "posed.glb")[0] == "+y"


def test_a_normalization_rotation_is_read_and_checked(tmp_path):
    rgba = np.zeros((1, 4, 4, 4), np.uint8)
    c2w = np.eye(4)[None]
    R = up_axis.rotation_to_z("-x").tolist()
    good = {"scale": 2.0, "offset": [1.0, 2.0, 3.0], "rotation": R}
    nerf_synthetic.write_split(tmp_path, "train", rgba, c2w, 0.7, extra={nerf_synthetic.NORMALIZATION_KEY: good})
    assert nerf_synthetic.load_split(tmp_path, "train").normalization == good
    p = np.array([[0.5, -1.0, 2.0]])
    np.testing.assert_allclose(scenes.denormalize_points(p, good), p / 2.0 @ np.array(R) + [1.0, 2.0, 3.0])
    for bad in (np.diag([1.0, 1.0, -1.0]).tolist(), [[1, 0], [0, 1]], "x", (2 * np.eye(3)).tolist()):
        nerf_synthetic.write_split(tmp_path, "train", rgba, c2w, 0.7,
                                   extra={nerf_synthetic.NORMALIZATION_KEY: {**good, "rotation": bad}})
        with pytest.raises(UserError, match="rotation"):
            nerf_synthetic.load_split(tmp_path, "train")


# ---- the commands --------------------------------------------------------------------------

def _main(capsys, main, *args):
    capsys.readouterr()
    try:
        rc = main(list(map(str, args)))
    except SystemExit as e:
        rc = e.code
    captured = capsys.readouterr()
    return subprocess.CompletedProcess(args, rc, captured.out, captured.err)


def test_make_dataset_takes_up_and_refuses_other_values(tmp_path, capsys):
    path = tmp_path / "pedestal.ply"
    pedestal("-y").export(path)
    small = ["--views", 1, "--val", 0, "--test", 1, "--res", 8, "--supersample", 1, "--quiet"]
    done = _main(capsys, make_dataset.main, path, tmp_path / "a", *small, "--up", "-y")  # not --up=-y
    assert done.returncode == 0 and "up axis -y (given)" in done.stdout, done.stderr
    done = _main(capsys, make_dataset.main, path, tmp_path / "b", *small)
    assert done.returncode == 0 and "up axis -y (auto: " in done.stdout, done.stderr
    ball = tmp_path / "ball.obj"  # no base: the file's convention decides
    trimesh.creation.icosphere(subdivisions=2).export(ball)
    done = _main(capsys, make_dataset.main, ball, tmp_path / "e", *small)
    assert done.returncode == 0 and "up axis +y (auto: OBJ files are +y up by convention" in done.stdout
    for value in ("y", "up", "+Y", "auto-y"):
        bad = _main(capsys, make_dataset.main, path, tmp_path / "c", *small, "--up", value)
        assert bad.returncode == 2, bad.stderr
        assert bad.stderr.splitlines()[-1].startswith(f"error: argument --up: invalid choice: '{value}'")
        assert "Traceback" not in bad.stderr
    assert not (tmp_path / "c").exists()
    with pytest.raises(UserError, match="--up 'y'"):
        scenes.make_mesh_dataset(path, tmp_path / "d", up="y", **SMALL)


def test_train_refuses_a_bad_up(tmp_path, capsys):
    path = tmp_path / "pedestal.obj"
    pedestal("+y").export(path)
    bad = _main(capsys, train_cli.main, "--mesh", path, "--up", "z", "--out", tmp_path / "run")
    assert bad.returncode == 2 and bad.stderr.splitlines()[-1].startswith("error: argument --up: invalid choice")
    assert not (tmp_path / "run").exists()
    with pytest.raises(UserError, match="up"):
        config.checked_settings({"up": "sideways"})


def test_a_runs_dataset_follows_its_up_and_keeps_older_stamps(tmp_path):
    """train --mesh renders RUN/dataset with the run's --up and again when --up changes; a
    dataset stamped without an up axis was rendered +z and is kept for a +z run (its resume)."""
    path = tmp_path / "pedestal.obj"
    pedestal("+y").export(path)
    run = tmp_path / "run"

    def axis():
        meta = json.loads((run / "dataset" / "transforms_train.json").read_text())
        return meta[nerf_synthetic.UP_KEY]["axis"]

    cfg = config.TrainConfig(mesh=str(path), res=4)
    dataset_root(cfg, run)
    assert cfg.up == "auto" and axis() == "+y"
    cfg.up = "+z"
    dataset_root(cfg, run)
    assert axis() == "+z"
    stamp = run / "dataset" / DATASET_SOURCE
    older = json.loads(stamp.read_text())
    del older["up"]
    stamp.write_text(json.dumps(older))
    rendered = (run / "dataset" / "transforms_train.json").stat().st_mtime_ns
    dataset_root(cfg, run)
    assert (run / "dataset" / "transforms_train.json").stat().st_mtime_ns == rendered
    assert config.TrainConfig.from_dict({"mesh": str(path)}).up == "+z"  # a checkpoint from before --up
