"""The COLMAP reader (picawarp.data.colmap) on a binary model that COLMAP's own code wrote
(tests/fixtures/colmap: pycolmap 4.2, with its tracks, rigs and frames; make_model.py writes it),
against what COLMAP computed of it (expected.json): the cameras, names and points as written,
and every point on picawarp's ray through the pixel where COLMAP projects it."""

import json
import shutil
from pathlib import Path

import numpy as np
import torch

from picawarp.data import captures, colmap, distortion
from picawarp.data.images import write_png
from picawarp.warp_ops import ops

FIXTURE = Path(__file__).parent / "fixtures" / "colmap"
EXPECTED = json.loads((FIXTURE / "expected.json").read_text())
BIG_BOX = torch.tensor([[-100.0] * 3, [100.0] * 3])


def test_the_reader_reads_what_colmap_wrote():
    model = colmap.read_model(FIXTURE / "sparse" / "0")
    assert {str(c): (cam.model, cam.width, cam.height, cam.params.tolist())
            for c, cam in model.cameras.items()} == {
        c: (e["model"], e["width"], e["height"], e["params"]) for c, e in EXPECTED["cameras"].items()}
    assert {str(i): (im.name, im.camera_id) for i, im in model.images.items()} == {
        i: (e["name"], e["camera_id"]) for i, e in EXPECTED["images"].items()}
    np.testing.assert_array_equal(model.points, np.array(EXPECTED["points"]))


def test_each_point_lies_on_the_ray_through_its_colmap_pixel():
    model = colmap.read_model(FIXTURE / "sparse" / "0")
    points = np.array(EXPECTED["points"])
    for iid, image in model.images.items():
        expected = EXPECTED["images"][str(iid)]
        c2w = colmap.camera_to_world(image)
        np.testing.assert_allclose(c2w[:3, 3], expected["centre"], atol=1e-12)
        (fx, fy, cx, cy), coeffs = colmap.pinhole_and_distortion(model.cameras[image.camera_id], "fixture")
        intrinsics = torch.tensor([fx, fy, cx, cy], dtype=torch.float64)
        pixels = torch.tensor(expected["pixels"], dtype=torch.float64)
        pinhole = distortion.undistort_pixels(pixels, intrinsics, torch.tensor(coeffs, dtype=torch.float64))
        rays = ops.camera_rays(torch.tensor(c2w)[None], intrinsics[None],
                               torch.zeros(len(points), dtype=torch.int32), pinhole, BIG_BOX)
        o, d = rays.origins.numpy(), rays.dirs.numpy()
        off_ray = (points - o) - ((points - o) * d).sum(-1, keepdims=True) * d
        assert ((points - o) * d).sum(-1).min() > 0  # in front of the camera
        np.testing.assert_allclose(np.linalg.norm(off_ray, axis=-1), 0, atol=1e-6)


def test_a_capture_of_the_model_loads(tmp_path):
    """sparse/0/ + images/ as COLMAP lays a capture out: every registered image is a view."""
    shutil.copytree(FIXTURE / "sparse", tmp_path / "sparse")
    for image in EXPECTED["images"].values():
        write_png(tmp_path / "images" / image["name"], np.full((12, 16, 3), 0.5, np.float32))
    split = captures.load_split(tmp_path, "train")
    assert split.capture["format"] == "colmap"
    assert split.capture["normalized_by"] == "the sparse points"
    assert (split.H, split.W) == (12, 16) and split.distortion is not None
    # each view's camera sits at COLMAP's projection centre, in the scene box's coordinates
    scale, offset = split.normalization["scale"], np.array(split.normalization["offset"])
    centres = {e["name"]: e["centre"] for e in EXPECTED["images"].values()}
    names = [Path(f).name for f in split.file_names]
    assert len(names) == 5 and set(names) < set(centres)
    np.testing.assert_allclose(split.c2w[:, :3, 3].numpy(),
                               scale * (np.array([centres[n] for n in names]) - offset), atol=1e-5)
