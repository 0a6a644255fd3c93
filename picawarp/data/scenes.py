"""Synthetic NeRF datasets from triangle meshes, and the built-in scene.

A mesh is first turned so that its up axis is +Z (``picawarp.data.up_axis``: given, or found
from its format and where it stands) and normalized into the scene (its bounding-box centre to
the origin, its largest half-extent to ``box_half - margin``), ``x_scene = s R (x_mesh -
offset)``; cameras sit on a Fibonacci sphere (or upper hemisphere) around the origin, +Z up
(Blender), looking at the origin; images are ray-cast with Warp (``kernels/raycast.py``)
through the rays of ``ops.camera_rays`` and shaded with Lambert under two fixed directional
lights plus ambient, so that colour never depends on the view. Antialiasing: each pixel
averages n x n stratified jittered rays (``supersample`` = n); the depth map is that of the
rays through pixel centres.

A dataset folder written by :func:`make_mesh_dataset` is NeRF-synthetic (see ``picawarp.data``)
with three extra top-level keys in every ``transforms_*.json``:

* ``"picawarp_box"``: [[lo], [hi]], the axis-aligned scene box: the normalized mesh's bounds
  grown by ``margin`` on every side (inside [-box_half, box_half]^3);
* ``"picawarp_normalization"``: {"scale": s, "offset": [..]} and, where the mesh was turned,
  "rotation": R (3 rows), with x_scene = s R (x_mesh - offset) (R the identity without it);
  :func:`denormalize_points` / :func:`denormalize_mesh` undo it;
* ``"picawarp_up"``: {"axis": the mesh's up axis (``+y``, ...), "chosen": how},

and ``scene_mesh.ply``, the normalized mesh itself (scene coordinates, with its colours).
"""

from __future__ import annotations

import contextlib
import math
import time
from pathlib import Path

import numpy as np
import torch
import warp as wp

from picawarp.checks import UserError, check_memory
from picawarp.data.cameras import look_at
from picawarp.data.images import to_uint8
from picawarp.data import up_axis
from picawarp.data.nerf_synthetic import BOX_KEY, NORMALIZATION_KEY, SPLITS, UP_KEY, write_split
from picawarp.data.orientation import orient_faces
from picawarp.files import prepare_output_dir
from picawarp.kernels import raycast as raycast_kernels
from picawarp.progress import bar as progress_bar
from picawarp.warp_ops import bridge, ops

CLAY = (0.72, 0.70, 0.66)  # albedo of a mesh without colours
# (unit direction towards the light, intensity); plus AMBIENT. Key light from the front right
# above, fill from the back left slightly below, so that no side of an object is flat black.
LIGHTS = (((0.35, -0.55, 0.76), 0.62), ((-0.55, 0.70, -0.20), 0.28))
AMBIENT = 0.30
MAX_RAYS_PER_LAUNCH = 1 << 21
SCENE_MESH_FILE = "scene_mesh.ply"
IMAGE_BYTES_PER_PIXEL = 48  # a view in memory: RGBA and depth in float32, the PNG, ray buffers


# ---- normalization -------------------------------------------------------------------------

def normalize_mesh(mesh, box_half: float = 1.25, margin: float = 0.25, rotation=None):
    """(normalized copy of ``mesh``, {"scale": s, "offset": [3]} and, given a ``rotation`` R
    other than the identity, "rotation": R's rows) with x_scene = s R (x_mesh - offset).

    R (3, 3), a proper rotation (default the identity), turns the mesh's up axis to +Z
    (:mod:`picawarp.data.up_axis`); offset is the centre of the turned mesh's bounding box (in
    the mesh's own coordinates), s maps its largest half-extent to ``box_half - margin``, so
    that the mesh lies in [-box_half, box_half]^3 with at least ``margin`` to spare.
    """
    if not 0 <= margin < box_half:
        raise ValueError(f"need 0 <= margin < box_half, got margin={margin}, box_half={box_half}")
    R = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)
    turned = np.asarray(mesh.vertices, np.float64)
    if not np.array_equal(R, np.eye(3)):
        turned = turned @ R.T
    used = turned[mesh.referenced_vertices]  # the faces' bounds, as trimesh's mesh.bounds
    lo, hi = used.min(0), used.max(0)
    centre = 0.5 * (lo + hi)
    half_extent = 0.5 * float(np.max(hi - lo))
    if not half_extent > 0:
        raise UserError("the mesh has zero extent: all its vertices coincide")
    scale = (box_half - margin) / half_extent
    out = mesh.copy()
    out.vertices = scale * (turned - centre)
    normalization = {"scale": float(scale), "offset": [float(v) for v in R.T @ centre]}
    if not np.array_equal(R, np.eye(3)):
        normalization["rotation"] = R.tolist()
    return out, normalization


def denormalize_points(points, normalization: dict) -> np.ndarray:
    """Scene coordinates back to the source mesh's: x_mesh = R^T x_scene / s + offset (R: the
    normalization's "rotation", the identity without one)."""
    points = np.asarray(points) / normalization["scale"]
    if normalization.get("rotation") is not None:
        points = points @ np.asarray(normalization["rotation"], np.float64)
    return points + np.asarray(normalization["offset"])


def denormalize_mesh(mesh, normalization: dict):
    """A copy of a scene-space mesh (e.g. one extracted from the field) in source-mesh units."""
    out = mesh.copy()
    out.vertices = denormalize_points(mesh.vertices, normalization)
    return out


def scene_box(mesh, margin: float = 0.25) -> np.ndarray:
    """(2, 3) lo, hi: the mesh's axis-aligned bounds grown by ``margin`` on every side."""
    lo, hi = mesh.bounds
    return np.stack([lo - margin, hi + margin]).astype(np.float64)


# ---- cameras -------------------------------------------------------------------------------

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


def fibonacci_directions(n: int, hemisphere: bool = False, phase: float = 0.0) -> np.ndarray:
    """(n, 3) unit vectors of a Fibonacci spiral: z_i = 1 - (i + 1/2) h / n (h = 2, or 1 for z > 0),
    azimuth_i = i * golden angle + phase."""
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (i + 0.5) * (1.0 if hemisphere else 2.0) / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    phi = i * GOLDEN_ANGLE + phase
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def sphere_cameras(n: int, radius: float, hemisphere: bool = False, seed: int = 0) -> np.ndarray:
    """(n, 4, 4) cameras on a Fibonacci sphere (or upper hemisphere) of ``radius``, looking at
    the origin, +Z up. ``seed`` turns the spiral by a deterministic azimuth (distinct views per split)."""
    phase = float(np.random.default_rng(seed).uniform(0.0, 2.0 * math.pi))
    eyes = radius * fibonacci_directions(n, hemisphere, phase)
    return np.array([look_at(eye) for eye in eyes]).reshape(n, 4, 4)


def pinhole_intrinsics(W: int, H: int, fov_x: float) -> np.ndarray:
    """(fx, fy, cx, cy) of square pixels with horizontal field of view fov_x (radians)."""
    f = 0.5 * W / math.tan(0.5 * fov_x)
    return np.array([f, f, 0.5 * W, 0.5 * H])


def camera_radius(mesh, fov_x: float, W: int, H: int, box=None, fill: float = 0.95) -> float:
    """Distance at which the mesh's bounding sphere (about the origin) fills ``fill`` of the
    narrower field of view; never inside ``box``."""
    fov = min(fov_x, 2.0 * math.atan(math.tan(0.5 * fov_x) * H / W))
    r = float(np.linalg.norm(mesh.vertices, axis=1).max())
    radius = r / (fill * math.sin(0.5 * fov))
    if box is not None:
        radius = max(radius, 1.05 * float(np.linalg.norm(np.abs(np.asarray(box)).max(0))))
    return radius


# ---- rendering -----------------------------------------------------------------------------

def corner_colors(mesh) -> np.ndarray:
    """(F, 3, 3) float32 RGB albedo at each face's corners from the mesh's colours, else clay."""
    faces = np.asarray(mesh.faces)
    visual = mesh.visual
    if visual.kind == "texture":
        try:
            visual = visual.to_color()
        except Exception:  # a texture trimesh cannot sample: fall back to clay
            visual = None
    if visual is not None and visual.kind == "face":
        c = np.asarray(visual.face_colors)[:, :3] / 255.0
        return np.repeat(c[:, None, :], 3, axis=1).astype(np.float32)
    if visual is not None and visual.kind == "vertex":
        return (np.asarray(visual.vertex_colors)[:, :3] / 255.0)[faces].astype(np.float32)
    return np.broadcast_to(np.asarray(CLAY, np.float32), (len(faces), 3, 3)).copy()


class MeshRenderer:
    """A mesh on a device, ready to be ray-cast and shaded from any camera."""

    def __init__(self, mesh, device=None, lights=LIGHTS, ambient: float = AMBIENT):
        bridge.init_warp()
        self.device = torch.device(device or bridge.best_device())
        kw = dict(device=self.device, dtype=torch.float32)
        vertices = torch.as_tensor(np.asarray(mesh.vertices), **kw).contiguous()
        indices = torch.as_tensor(np.asarray(mesh.faces, np.int32).reshape(-1), device=self.device)
        self._points = wp.from_torch(vertices, dtype=wp.vec3)
        self._indices = wp.from_torch(indices.contiguous())
        self.mesh = wp.Mesh(points=self._points, indices=self._indices)
        self.colors = torch.as_tensor(corner_colors(mesh), **kw).contiguous()
        self.light_dirs = torch.nn.functional.normalize(
            torch.tensor([d for d, _ in lights], **kw), dim=1).contiguous()
        self.light_power = torch.tensor([p for _, p in lights], **kw)
        self.ambient = float(ambient)
        lo, hi = mesh.bounds
        self.box = torch.tensor(np.stack([lo, hi]), **kw)

    def cast(self, origins: torch.Tensor, dirs: torch.Tensor, max_t: float = 1e30):
        """Nearest hits of rays (R, 3) float32: dict of depth, hit, face, normal, bary (raycast kernel)."""
        n = origins.shape[0]
        kw = dict(device=self.device, dtype=torch.float32)
        out = dict(depth=torch.empty(n, **kw), hit=torch.empty(n, device=self.device, dtype=torch.int32),
                   face=torch.empty(n, device=self.device, dtype=torch.int32),
                   normal=torch.empty(n, 3, **kw), bary=torch.empty(n, 3, **kw))
        v = bridge.launch_arg
        bridge.launch(raycast_kernels.raycast, n,
                      [self.mesh.id, v(origins), v(dirs), float(max_t), v(out["depth"]), v(out["hit"]),
                       v(out["face"]), v(out["normal"]), v(out["bary"])], origins)
        return out

    def shade(self, dirs: torch.Tensor, hits: dict) -> torch.Tensor:
        """(R, 3) Lambert colour of the hits of ``cast`` (0 on a miss)."""
        rgb = torch.empty(dirs.shape[0], 3, device=self.device, dtype=torch.float32)
        v = bridge.launch_arg
        bridge.launch(raycast_kernels.shade_lambert, dirs.shape[0],
                      [v(dirs), v(hits["hit"]), v(hits["face"]), v(hits["normal"]), v(hits["bary"]),
                       v(self.colors), v(self.light_dirs), v(self.light_power), self.ambient, v(rgb)], dirs)
        return rgb

    def render(self, c2w, intrinsics, H: int, W: int, supersample: int = 3, seed: int = 0):
        """One view: (rgba (H, W, 4) straight alpha, depth (H, W), inf off the mesh), float32.

        Each pixel casts n x n stratified jittered rays (n = ``supersample``; n = 1: the centre
        only): alpha = the fraction that hit, rgb = the mean colour of those that hit (0 where
        none does). depth = distance along the ray through the pixel centre. Launches only
        (no torch arithmetic): a few per batch of rows, one batch for small images.
        """
        n = int(supersample)
        if n < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        rays_per_pixel = 1 if n == 1 else n * n + 1
        kw = dict(device=self.device, dtype=torch.float32)
        c2w = _tensor(c2w, **kw).reshape(1, 4, 4)
        intrinsics = _tensor(intrinsics, **kw).reshape(1, 4)
        rgba, depth = torch.empty(H * W, 4, **kw), torch.empty(H * W, **kw)
        rows_per_batch = max(1, MAX_RAYS_PER_LAUNCH // (W * rays_per_pixel))
        with _single_torch_thread():
            for y0 in range(0, H, rows_per_batch):
                self._render_rows(c2w, intrinsics, y0, min(H, y0 + rows_per_batch), W, n, seed,
                                  rgba, depth)
        return rgba.reshape(H, W, 4), depth.reshape(H, W)

    def _render_rows(self, c2w, intrinsics, y0, y1, W, n, seed, rgba, depth):
        """Rows y0:y1 of a view into the flat (H W, 4) ``rgba`` and (H W,) ``depth``."""
        v = bridge.launch_arg
        n_pix = (y1 - y0) * W
        rays_per_pixel = 1 if n == 1 else n * n + 1
        pixels = torch.empty(n_pix * rays_per_pixel, 2, device=self.device, dtype=torch.float32)
        bridge.launch(raycast_kernels.pixel_samples, n_pix, [y0, W, n, int(seed) & 0x7FFFFFFF, v(pixels)],
                      pixels)
        cam = torch.zeros(pixels.shape[0], device=self.device, dtype=torch.int32)
        rays = ops.camera_rays(c2w, intrinsics, cam, pixels, self.box)
        hits = self.cast(rays.origins, rays.dirs)
        rgb = self.shade(rays.dirs, hits)
        bridge.launch(raycast_kernels.resolve_pixels, n_pix,
                      [n, v(hits["hit"]), v(rgb), v(hits["depth"]),
                       v(rgba[y0 * W:y1 * W]), v(depth[y0 * W:y1 * W])], rgb)


def _tensor(x, device, dtype) -> torch.Tensor:
    """A contiguous copy of an array or tensor."""
    if isinstance(x, torch.Tensor):
        return x.detach().to(device=device, dtype=dtype).clone().contiguous()
    return torch.tensor(np.array(x), device=device, dtype=dtype)


@contextlib.contextmanager
def _single_torch_thread():
    """Run the enclosed torch calls on one thread: the render's torch calls are tiny, and on a
    busy CPU each costs milliseconds of thread-pool hand-off with more (measured: 9 ms vs 10 us)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def render_mesh(mesh, c2w, intrinsics, H: int, W: int, supersample: int = 3, seed: int = 0,
                device=None, progress=None):
    """Render views of a mesh: (rgba (N, H, W, 4), depth (N, H, W)) float32 CPU tensors.

    c2w: (N, 4, 4) (or (4, 4)) OpenGL camera-to-world; intrinsics: (N, 4) or (4,) fx, fy, cx, cy.
    ``progress(k)`` is called after each view (e.g. a tqdm's ``update``).
    """
    c2w = np.asarray(c2w, np.float64).reshape(-1, 4, 4)
    intrinsics = np.broadcast_to(np.asarray(intrinsics, np.float64).reshape(-1, 4), (len(c2w), 4))
    renderer = MeshRenderer(mesh, device)
    rgba = torch.empty(len(c2w), H, W, 4)
    depth = torch.empty(len(c2w), H, W)
    for i in range(len(c2w)):
        view_rgba, view_depth = renderer.render(c2w[i], intrinsics[i], H, W, supersample, seed * 1000003 + i)
        rgba[i], depth[i] = view_rgba.cpu(), view_depth.cpu()
        if progress is not None:
            progress(1)
    return rgba, depth


# ---- datasets ------------------------------------------------------------------------------

def load_mesh(path, maintain_order: bool = False):
    """A trimesh from any file trimesh reads (a scene's meshes are concatenated), as stored: no
    vertex merging or reordering, so per-vertex data stays aligned with the file's vertices
    and a mesh of any scale keeps its vertices (trimesh merges by an absolute tolerance); only
    faces wound against their neighbours, or closed parts wound inward, are reversed
    (:func:`picawarp.data.orientation.orient_faces`: normals and volumes need one winding).
    maintain_order: an OBJ's vertices are its v lines, in order, not split where a vertex has
    several texture coordinates (it keeps one of them). UserError otherwise."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise UserError(f"mesh file {path} does not exist" if not path.exists() else f"{path} is not a file")
    try:
        loaded = trimesh.load(path, process=False, **({"maintain_order": True} if maintain_order else {}))
    except ImportError:  # a loader trimesh lacks the module of: the file is not what it says
        raise UserError(f"cannot read mesh {path}: not a mesh file trimesh can read") from None
    except Exception as e:  # trimesh raises many kinds for unreadable files
        detail = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(f"cannot read mesh {path}: {detail}") from None
    mesh = as_mesh(loaded, f"mesh {path}",  # bytes trimesh's parsers skip leave no face
                   empty=f"cannot read mesh {path}: no faces in it (not a mesh file, or an empty one)")
    faces = orient_faces(mesh.vertices, mesh.faces)
    if np.any(faces != mesh.faces):
        mesh.faces = faces
    return mesh


MAX_COORDINATE = 1e36  # a mesh's coordinates: float32 (PLY, GLB) holds up to 3.4e38


def as_mesh(obj, name: str = "the mesh", empty: str | None = None):
    """A Trimesh with faces and finite vertices from a Trimesh or a Scene (its meshes joined, in
    world placement); UserError otherwise (``empty``: its message where there is no face)."""
    import trimesh

    if isinstance(obj, trimesh.Scene):
        meshes = [g for g in obj.dump() if isinstance(g, trimesh.Trimesh)] if obj.geometry else []
        obj = trimesh.util.concatenate(meshes) if meshes else None
    if not isinstance(obj, trimesh.Trimesh) or len(obj.faces) == 0:
        raise UserError(empty or f"{name} has no faces")
    if not np.all(np.isfinite(obj.vertices)):
        raise UserError(f"{name} has non-finite vertex coordinates")
    reach = float(np.abs(obj.vertices).max())
    if reach > MAX_COORDINATE:
        raise UserError(f"{name} has vertex coordinates up to {reach:.3g}, beyond +-{MAX_COORDINATE:g}: "
                        "the meshes picawarp writes back in its units (float32) could not hold them; "
                        "rescale it")
    if not obj.area > 0:
        raise UserError(f"{name} has no area: all its faces are degenerate (zero-area)")
    return obj


def make_mesh_dataset(mesh_or_path, out_dir, n_train: int = 100, n_val: int = 10, n_test: int = 20,
                      H: int = 64, W: int = 64, hemisphere: bool = False, fov: float = 40.0,
                      seed: int = 0, supersample: int = 3, box_half: float = 1.25, margin: float = 0.25,
                      overwrite: bool = False, progress: bool = True, device=None,
                      up: str = "auto") -> dict:
    """Write a NeRF-synthetic dataset of a mesh (a Trimesh or Scene, or a file) into ``out_dir``.

    The mesh is turned so that its ``up`` axis (``+x -x +y -y +z -z``, or ``auto``:
    :func:`picawarp.data.up_axis.choose_up`) becomes +Z and normalized
    (:func:`normalize_mesh`), cameras of each split lie on a Fibonacci
    sphere (hemisphere: z > 0) turned by a seeded azimuth, ``fov`` is the horizontal field of
    view in degrees. A non-empty ``out_dir`` is refused unless ``overwrite``, which replaces the
    dataset's own files only. Everything is rendered before anything is written, and
    ``transforms_train.json`` is written last: its presence marks a complete dataset.
    Returns a summary (paths, box, normalization, the up axis and how it was chosen, radius,
    seconds).
    """
    start = time.perf_counter()
    up_axis.check_up(up)
    from_file = isinstance(mesh_or_path, (str, Path))
    mesh = load_mesh(mesh_or_path) if from_file else as_mesh(mesh_or_path)
    check_memory(float(H) * float(W) * IMAGE_BYTES_PER_PIXEL, f"a {W}x{H} image", "--res")
    out = _prepare_dataset_dir(out_dir, overwrite)
    up, up_chosen = up_axis.choose_up(mesh, up, mesh_or_path if from_file else None)
    mesh, normalization = normalize_mesh(mesh, box_half, margin, up_axis.rotation_to_z(up))
    box = scene_box(mesh, margin)
    fov_x = math.radians(fov)
    radius = camera_radius(mesh, fov_x, W, H, box)
    K = pinhole_intrinsics(W, H, fov_x)
    extra = {BOX_KEY: box.tolist(), NORMALIZATION_KEY: normalization,
             UP_KEY: {"axis": up, "chosen": up_chosen}}
    counts = dict(zip(SPLITS, (n_train, n_val, n_test)))
    renderer = MeshRenderer(mesh, device)
    bar = _progress_bar(sum(counts.values()), progress)
    rendered = {}
    for index, (split, n) in enumerate(counts.items()):
        bar.set_description(split)
        c2w = sphere_cameras(n, radius, hemisphere, seed=seed * 3 + index)
        images = np.empty((n, H, W, 4), np.uint8)
        for i in range(n):
            rgba, _ = renderer.render(c2w[i], K, H, W, supersample, seed=(seed * 3 + index) * 1000003 + i)
            images[i] = to_uint8(rgba)
            bar.update(1)
        rendered[split] = (images, c2w)
    bar.close()
    mesh.export(out / SCENE_MESH_FILE)
    paths = {}
    for split in reversed(SPLITS):  # transforms_train.json last: it marks a complete dataset
        if counts[split]:
            paths[split] = write_split(out, split, *rendered[split], fov_x, extra)
    return dict(out_dir=out, transforms=paths, box=box, normalization=normalization, up=up,
                up_chosen=up_chosen, radius=radius, camera_angle_x=fov_x,
                seconds=time.perf_counter() - start)


def _prepare_dataset_dir(out_dir, overwrite: bool) -> Path:
    """Create ``out_dir``; refuse a non-empty one unless ``overwrite`` (then drop our old files)."""
    out = Path(out_dir)
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise UserError(f"output folder {out} is not empty; choose another folder or pass --overwrite")
        for split in SPLITS:
            (out / f"transforms_{split}.json").unlink(missing_ok=True)
            if (out / split).is_dir():
                for old in (out / split).glob("r_*.png"):
                    old.unlink()
        (out / SCENE_MESH_FILE).unlink(missing_ok=True)
    return prepare_output_dir(out, overwrite=True, what="dataset")


def _progress_bar(total: int, enabled: bool):
    return progress_bar(total=total, unit="view", enabled=enabled)


# ---- the built-in scene --------------------------------------------------------------------

BUILTIN_PARTS = {  # name: colour (RGB 0-255); flat and curved parts, distinct colours
    "box": (217, 64, 51),
    "sphere": (51, 115, 217),
    "cylinder": (242, 191, 51),
    "torus": (64, 179, 89),
}


def builtin_scene_mesh():
    """The default scene, made in code: a red box with a blue sphere resting on it, a yellow
    cylinder standing beside it and a green torus lying in front, +Z up, inside about [-1, 1]^3.

    Separate (some overlapping) shells with per-face colours: flat faces and curved ones side by
    side, so that cubic stylization shows.
    """
    import trimesh
    from trimesh import creation

    def part(mesh, name, at):
        mesh.apply_translation(at)
        mesh.visual.face_colors = (*BUILTIN_PARTS[name], 255)
        return mesh

    parts = [
        part(creation.box(extents=(1.1, 0.9, 0.7)), "box", (-0.3, 0.05, -0.45)),
        part(creation.icosphere(subdivisions=3, radius=0.42), "sphere", (-0.3, 0.05, 0.3)),
        part(creation.cylinder(radius=0.27, height=1.0, sections=48), "cylinder", (0.6, 0.45, -0.3)),
        part(creation.torus(major_radius=0.28, minor_radius=0.1, major_sections=48, minor_sections=16),
             "torus", (0.55, -0.45, -0.7)),
    ]
    return trimesh.util.concatenate(parts)


def builtin_dataset(out_dir, res: int | tuple[int, int] = 64, n_train: int = 100, n_val: int = 10,
                    n_test: int = 20, seed: int = 0, overwrite: bool = False, progress: bool = True,
                    **kw) -> dict:
    """Render the built-in scene into a NeRF-synthetic dataset (``res``: W or (W, H)); see
    :func:`make_mesh_dataset` for the other arguments. The defaults (64x64, 100 training views)
    keep CPU training short."""
    W, H = (res, res) if isinstance(res, int) else res
    return make_mesh_dataset(builtin_scene_mesh(), out_dir, n_train, n_val, n_test, H=H, W=W,
                             seed=seed, overwrite=overwrite, progress=progress, **{"up": "+z", **kw})

