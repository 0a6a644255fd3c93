"""Render a NeRF-synthetic dataset with Blender's Cycles, laid out like the original scenes.

Run inside Blender (3.x; tested with 3.4.1), headless::

    blender -b --factory-startup -P benchmarks/blender/render_nerf_synthetic.py -- \\
        --scene suzanne --res 100 --train 100 --val 10 --test 20 --out DIR \\
        [--seed 0] [--samples 32] [--hemisphere | --full-sphere]

It builds a scene from Blender primitives (coloured Principled materials, mostly diffuse, lit
by a sun and a grey world), places cameras on a sphere of radius 4 looking at the origin and
renders them on the CPU with a transparent film. ``DIR`` then holds exactly what the original
Blender scenes (lego, chair, ...) hold, minus their depth and normal maps::

    DIR/transforms_{train,val,test}.json   {"camera_angle_x": 0.6911..., "frames": [
                                              {"file_path": "./train/r_0", "rotation": ...,
                                               "transform_matrix": 4x4 camera-to-world}, ...]}
    DIR/{train,val,test}/r_{i}.png         RGBA, 8 bit, straight alpha, transparent background

``transform_matrix`` is the camera's ``matrix_world``: Blender/OpenGL camera axes (+X right,
+Y up, looking down -Z), world +Z up. Train and val cameras are seeded uniform random
positions on the upper hemisphere (``--full-sphere``: the whole sphere); test cameras follow a
circle at ``--test-elevation`` degrees with evenly spaced azimuths, the first one in front
(on -Y, where Suzanne's face points). Two further files describe the scene, outside the
transforms files:

* ``DIR/scene.json``: the scene's name, its objects (primitive, colours in sRGB, world-space
  bounding box, triangle count), the bounding box of them all, the render settings.
* ``DIR/scene_mesh.ply``: every object's evaluated (subdivided) mesh, triangulated, in world
  coordinates, binary little-endian PLY with a per-face sRGB colour; the exact geometry that
  was rendered, for geometry comparisons.

Every object lies inside the conventional NeRF-synthetic box [-1.5, 1.5]^3 (checked). Scenes:

=============  ===========================================================================
``suzanne``    Blender's monkey head, 2 units across, subdivided and smooth; eyes in a
               second colour
``cubes``      three cubes of different colours and sizes, about 2 units across together
``small``      a two-coloured UV sphere 0.3 units across (a tenth of the box), centred
``large``      a two-coloured torus 2.6 units across (0.76 thick), about as large as an
               object at the origin can be and stay whole in every view: at radius 4 with
               this field of view, a bounding sphere of radius 4 sin(0.3456) = 1.355 just
               touches the image edges; the torus's (1.30) leaves the 1.5 px pixel filter room
``offcentre``  a cylinder capped by a cone, 1 unit tall, centred at (0.5, -0.4, 0.3)
``mixed``      a sphere, a box and a torus on a round table top, about 2 units across
=============  ===========================================================================
"""

import argparse
import json
import math
import random
import re
import struct
import sys
import time
from pathlib import Path

import bmesh
import bpy
from mathutils import Matrix, Vector

CAMERA_ANGLE_X = 0.6911112070083618  # the original scenes' horizontal field of view (radians)
FRAME_ROTATION = 0.012566370614359171  # the originals' (unused) per-frame "rotation" value
CAMERA_RADIUS = 4.0
BOX = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
SCENES = ("suzanne", "cubes", "small", "large", "offcentre", "mixed")
LOG_PREFIX = "[render_nerf_synthetic]"


def log(message: str) -> None:
    print(f"{LOG_PREFIX} {message}", flush=True)


# ---- materials and objects -----------------------------------------------------------------

def srgb_to_linear(c: float) -> float:
    return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4


def material(name: str, srgb) -> bpy.types.Material:
    """A mostly diffuse Principled material of sRGB colour ``srgb`` (3 floats in [0, 1])."""
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (*(srgb_to_linear(c) for c in srgb), 1.0)
    bsdf.inputs["Roughness"].default_value = 0.7
    bsdf.inputs["Specular"].default_value = 0.15
    mat.diffuse_color = (*srgb, 1.0)
    mat["srgb"] = list(srgb)
    return mat


class Builder:
    """Adds primitives to the scene and remembers what each one is."""

    def __init__(self):
        self.objects = []  # (object, description dict)

    def add(self, op, name: str, colours, split=None, smooth: bool = True, **kwargs):
        """Add primitive ``op`` (a bpy.ops.mesh function) with its keyword arguments.

        colours: one sRGB colour, or two with ``split``, a function of a polygon's centre
        (object coordinates) that is True for the faces taking the second colour.
        """
        op(**kwargs)
        obj = bpy.context.active_object
        obj.name = name
        mesh = obj.data
        colours = [colours] if isinstance(colours[0], (int, float)) else list(colours)
        for k, colour in enumerate(colours):
            mesh.materials.append(material(f"{name}_{k}", colour))
        if split is not None:
            for poly in mesh.polygons:
                poly.material_index = 1 if split(poly.center) else 0
        if smooth:
            for poly in mesh.polygons:
                poly.use_smooth = True
            mesh.use_auto_smooth = True  # keeps cylinder caps and cube faces flat
            mesh.auto_smooth_angle = math.radians(35.0)
        primitive = op.idname_py().split(".")[-1].removeprefix("primitive_").removesuffix("_add")
        self.objects.append((obj, {"name": name, "primitive": primitive,
                                   "colours_srgb": [list(c) for c in colours]}))
        return obj


def island_split(obj) -> None:
    """Give the faces outside the mesh's largest connected part material 1 (Suzanne's eyes)."""
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    bm.faces.ensure_lookup_table()
    seen, islands = set(), []
    for face in bm.faces:
        if face.index in seen:
            continue
        stack, island = [face], []
        seen.add(face.index)
        while stack:
            f = stack.pop()
            island.append(f.index)
            for edge in f.edges:
                for g in edge.link_faces:
                    if g.index not in seen:
                        seen.add(g.index)
                        stack.append(g)
        islands.append(island)
    bm.free()
    largest = max(islands, key=len)
    other = set(range(len(obj.data.polygons))) - set(largest)
    for poly in obj.data.polygons:
        poly.material_index = 1 if poly.index in other else 0


def subdivide(obj, levels: int) -> None:
    mod = obj.modifiers.new("subdivision", "SUBSURF")
    mod.levels = levels  # viewport levels: what the exported mesh evaluates to
    mod.render_levels = levels


def build_scene(name: str) -> tuple[list, tuple]:
    """Build scene ``name``; returns the Builder's objects and where their bbox centre goes."""
    b = Builder()
    ops = bpy.ops.mesh
    centre = (0.0, 0.0, 0.0)
    if name == "suzanne":
        head = b.add(ops.primitive_monkey_add, "suzanne", [(0.85, 0.55, 0.25), (0.15, 0.35, 0.85)],
                     size=2.0)
        island_split(head)
        subdivide(head, 2)
        bpy.context.view_layer.update()
        head.scale = [2.0 / max(head.dimensions)] * 3  # 2 units across (its width, ear to ear)
    elif name == "cubes":
        b.add(ops.primitive_cube_add, "cube_large", (0.80, 0.20, 0.15), size=1.0,
              location=(-0.35, 0.2, -0.25), rotation=(0.0, 0.0, math.radians(20.0)))
        b.add(ops.primitive_cube_add, "cube_medium", (0.20, 0.55, 0.85), size=0.7,
              location=(0.55, -0.25, -0.4), rotation=(0.0, 0.0, math.radians(-15.0)))
        b.add(ops.primitive_cube_add, "cube_small", (0.95, 0.80, 0.20), size=0.5,
              location=(-0.3, 0.15, 0.5), rotation=(math.radians(10.0), 0.0, math.radians(45.0)))
    elif name == "small":
        b.add(ops.primitive_uv_sphere_add, "sphere", [(0.20, 0.70, 0.30), (0.90, 0.45, 0.15)],
              split=lambda c: c.z > 0.0, radius=0.15, segments=48, ring_count=24)
    elif name == "large":
        b.add(ops.primitive_torus_add, "torus", [(0.85, 0.30, 0.55), (0.25, 0.65, 0.75)],
              split=lambda c: c.x > 0.0, major_radius=0.92, minor_radius=0.38,
              major_segments=96, minor_segments=32)
    elif name == "offcentre":
        b.add(ops.primitive_cylinder_add, "cylinder", (0.30, 0.45, 0.85), radius=0.3, depth=0.6,
              vertices=48, location=(0.0, 0.0, 0.3))
        b.add(ops.primitive_cone_add, "cone", (0.90, 0.35, 0.20), radius1=0.38, radius2=0.0,
              depth=0.4, vertices=48, location=(0.0, 0.0, 0.8))
        centre = (0.5, -0.4, 0.3)
    elif name == "mixed":
        b.add(ops.primitive_cylinder_add, "table", (0.75, 0.70, 0.62), radius=1.0, depth=0.08,
              vertices=96, location=(0.0, 0.0, -0.04))
        b.add(ops.primitive_uv_sphere_add, "sphere", (0.85, 0.25, 0.20), radius=0.38, segments=48,
              ring_count=24, location=(-0.42, 0.35, 0.38))
        b.add(ops.primitive_cube_add, "box", (0.25, 0.45, 0.85), size=0.6,
              location=(0.45, 0.3, 0.3), rotation=(0.0, 0.0, math.radians(25.0)))
        b.add(ops.primitive_torus_add, "torus", (0.95, 0.75, 0.20), major_radius=0.3,
              minor_radius=0.1, major_segments=64, minor_segments=24, location=(0.05, -0.5, 0.1))
    else:
        raise ValueError(f"unknown scene {name!r}; choose from {', '.join(SCENES)}")
    return b.objects, centre


# ---- geometry ------------------------------------------------------------------------------

def evaluated_triangles(obj, depsgraph):
    """World-space vertices, triangles and per-triangle material index of ``obj`` as rendered."""
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        mesh.calc_loop_triangles()
        world = evaluated.matrix_world
        verts = [tuple(world @ v.co) for v in mesh.vertices]
        tris = [tuple(t.vertices) for t in mesh.loop_triangles]
        mats = [t.material_index for t in mesh.loop_triangles]
    finally:
        evaluated.to_mesh_clear()
    return verts, tris, mats


def bbox(points):
    return ([min(p[i] for p in points) for i in range(3)], [max(p[i] for p in points) for i in range(3)])


def place(objects, centre) -> None:
    """Translate all objects together so their world bbox centre lands at ``centre``."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    points = [v for obj, _ in objects for v in evaluated_triangles(obj, depsgraph)[0]]
    lo, hi = bbox(points)
    shift = Vector(centre) - (Vector(lo) + Vector(hi)) / 2
    for obj, _ in objects:
        obj.location += shift
    bpy.context.view_layer.update()


def write_ply(path: Path, meshes) -> None:
    """Binary PLY of ``meshes``: (verts, tris, face colours as 0-255 RGB) per object."""
    n_verts = sum(len(v) for v, _, _ in meshes)
    n_faces = sum(len(t) for _, t, _ in meshes)
    header = ("ply\nformat binary_little_endian 1.0\ncomment NeRF-synthetic scene, world coordinates\n"
              f"element vertex {n_verts}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {n_faces}\nproperty list uchar int vertex_indices\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        for verts, _, _ in meshes:
            f.write(b"".join(struct.pack("<3f", *v) for v in verts))
        base = 0
        for verts, tris, colours in meshes:
            f.write(b"".join(struct.pack("<B3i3B", 3, a + base, b + base, c + base, *rgb)
                             for (a, b, c), rgb in zip(tris, colours)))
            base += len(verts)


def describe_geometry(objects, out: Path, export_mesh: bool) -> dict:
    """Bounding boxes (checked against BOX), triangle counts and, optionally, the PLY."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    described, meshes, everything = [], [], []
    for obj, info in objects:
        verts, tris, mats = evaluated_triangles(obj, depsgraph)
        lo, hi = bbox(verts)
        for axis in range(3):
            if lo[axis] < BOX[0][axis] or hi[axis] > BOX[1][axis]:
                raise RuntimeError(f"object {obj.name} (bbox {lo}, {hi}) leaves the box {BOX}")
        srgb = [obj.data.materials[m]["srgb"] for m in range(len(obj.data.materials))]
        colours = [tuple(round(255 * c) for c in srgb[m]) for m in mats]
        meshes.append((verts, tris, colours))
        everything += verts
        described.append({**info, "bbox_min": lo, "bbox_max": hi,
                          "n_vertices": len(verts), "n_triangles": len(tris)})
    if export_mesh:
        write_ply(out / "scene_mesh.ply", meshes)
    lo, hi = bbox(everything)
    return {"objects": described, "bbox_min": lo, "bbox_max": hi}


# ---- lights, camera, render settings -------------------------------------------------------

def setup_world_and_light() -> dict:
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    background = world.node_tree.nodes["Background"]
    grey = 0.35
    background.inputs["Color"].default_value = (grey, grey, grey, 1.0)
    background.inputs["Strength"].default_value = 1.0
    bpy.context.scene.world = world

    sun_data = bpy.data.lights.new("sun", "SUN")
    sun_data.energy = 3.0
    sun_data.angle = math.radians(5.0)
    sun = bpy.data.objects.new("sun", sun_data)
    sun.rotation_euler = (math.radians(40.0), 0.0, math.radians(30.0))
    bpy.context.scene.collection.objects.link(sun)
    direction = sun.rotation_euler.to_matrix() @ Vector((0.0, 0.0, -1.0))  # light travels along
    return {"world_colour_linear": [grey] * 3, "world_strength": 1.0,
            "sun_strength": 3.0, "sun_angle_deg": 5.0, "sun_direction": list(direction)}


def setup_render(res: int, samples: int, seed: int) -> None:
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_adaptive_sampling = True
    scene.cycles.use_denoising = False  # Debian's Blender has no OpenImageDenoise
    scene.cycles.seed = seed
    scene.cycles.max_bounces = 4
    scene.cycles.diffuse_bounces = 2
    scene.cycles.glossy_bounces = 1
    scene.cycles.transmission_bounces = 0
    scene.cycles.volume_bounces = 0
    scene.cycles.transparent_max_bounces = 4
    scene.cycles.caustics_reflective = False
    scene.cycles.caustics_refractive = False
    scene.render.use_persistent_data = True  # sync the scene once, not once per view
    scene.render.film_transparent = True
    scene.render.resolution_x = res
    scene.render.resolution_y = res
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGBA"
    scene.render.image_settings.color_depth = "8"
    scene.render.image_settings.compression = 90
    scene.render.use_file_extension = True
    scene.view_settings.view_transform = "Standard"  # colours as given, no filmic curve
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0


def make_camera():
    data = bpy.data.cameras.new("camera")
    data.sensor_fit = "HORIZONTAL"
    data.angle = CAMERA_ANGLE_X  # horizontal FOV: square images, so the vertical one too
    data.clip_start = 0.1
    data.clip_end = 100.0
    cam = bpy.data.objects.new("camera", data)
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    return cam


def look_at(position: Vector) -> Matrix:
    """Camera-to-world matrix at ``position`` looking at the origin, +Y as close to world +Z
    as it gets (what a Track To constraint with track -Z, up Y gives)."""
    rotation = (-position).to_track_quat("-Z", "Y").to_matrix().to_4x4()
    return Matrix.Translation(position) @ rotation


def random_positions(n: int, rng: random.Random, hemisphere: bool):
    """``n`` points uniform on the sphere of radius CAMERA_RADIUS (upper half if ``hemisphere``)."""
    points = []
    for _ in range(n):
        z = rng.uniform(0.0, 1.0) if hemisphere else rng.uniform(-1.0, 1.0)
        phi = rng.uniform(0.0, 2.0 * math.pi)
        r = math.sqrt(max(0.0, 1.0 - z * z))
        points.append(CAMERA_RADIUS * Vector((r * math.cos(phi), r * math.sin(phi), z)))
    return points


def circle_positions(n: int, elevation_deg: float):
    """``n`` evenly spaced azimuths at ``elevation_deg``, starting in front (on -Y)."""
    el = math.radians(elevation_deg)
    return [CAMERA_RADIUS * Vector((math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)))
            for az in (-math.pi / 2 + 2 * math.pi * i / n for i in range(n))]


def render_split(cam, out: Path, split: str, positions) -> float:
    """Render every position into ``out/split/r_i.png``; write ``transforms_split.json``."""
    scene = bpy.context.scene
    (out / split).mkdir(parents=True, exist_ok=True)
    frames, start = [], time.time()
    for i, position in enumerate(positions):
        cam.matrix_world = look_at(position)
        bpy.context.view_layer.update()
        scene.render.filepath = str(out / split / f"r_{i}")
        t0 = time.time()
        bpy.ops.render.render(write_still=True)
        if not (out / split / f"r_{i}.png").is_file():
            raise RuntimeError(f"Blender did not write {out / split / f'r_{i}.png'}")
        matrix = [list(row) for row in cam.matrix_world]
        frames.append({"file_path": f"./{split}/r_{i}", "rotation": FRAME_ROTATION,
                       "transform_matrix": matrix})
        log(f"{split} {i + 1}/{len(positions)} ({time.time() - t0:.2f} s)")
    meta = {"camera_angle_x": cam.data.angle_x, "frames": frames}
    (out / f"transforms_{split}.json").write_text(json.dumps(meta, indent=4) + "\n")
    return time.time() - start


def compact_json(value) -> str:
    """Indented JSON with floats rounded to 6 places and lists of numbers kept on one line."""
    def rounded(v):
        if isinstance(v, float):
            return round(v, 6)
        if isinstance(v, dict):
            return {k: rounded(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [rounded(x) for x in v]
        return v
    text = json.dumps(rounded(value), indent=2)
    return re.sub(r"\[[-+0-9.e,\s]*\]", lambda m: " ".join(m.group(0).split()), text) + "\n"


# ---- main ----------------------------------------------------------------------------------

def parse_args(argv):
    parser = argparse.ArgumentParser(
        prog="blender -b --factory-startup -P render_nerf_synthetic.py --",
        description="Render a NeRF-synthetic dataset of a primitive scene with Cycles.")
    parser.add_argument("--scene", required=True, choices=SCENES)
    parser.add_argument("--out", required=True, type=Path, help="dataset folder (created)")
    parser.add_argument("--res", type=int, default=100, help="image width = height in pixels")
    parser.add_argument("--train", type=int, default=100, help="train views")
    parser.add_argument("--val", type=int, default=10, help="val views")
    parser.add_argument("--test", type=int, default=20, help="test views (a circle)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the train/val cameras and Cycles")
    parser.add_argument("--samples", type=int, default=32, help="Cycles samples per pixel")
    parser.add_argument("--test-elevation", type=float, default=30.0, help="test circle elevation (deg)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--hemisphere", dest="hemisphere", action="store_true", default=True,
                       help="train/val cameras on the upper hemisphere (default, as the originals)")
    group.add_argument("--full-sphere", dest="hemisphere", action="store_false",
                       help="train/val cameras on the whole sphere")
    parser.add_argument("--no-mesh", dest="mesh", action="store_false", help="skip scene_mesh.ply")
    args = parser.parse_args(argv)
    for key in ("res", "train", "val", "test", "samples"):
        if getattr(args, key) < 1:
            parser.error(f"--{key} must be at least 1")
    return args


def main(argv) -> None:
    args = parse_args(argv)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    start = time.time()

    bpy.ops.wm.read_factory_settings(use_empty=True)
    objects, centre = build_scene(args.scene)
    place(objects, centre)
    geometry = describe_geometry(objects, out, args.mesh)
    lights = setup_world_and_light()
    setup_render(args.res, args.samples, args.seed)
    cam = make_camera()

    rng = random.Random(args.seed)
    positions = {"train": random_positions(args.train, rng, args.hemisphere),
                 "val": random_positions(args.val, rng, args.hemisphere),
                 "test": circle_positions(args.test, args.test_elevation)}
    seconds = {split: round(render_split(cam, out, split, pos), 2) for split, pos in positions.items()}

    info = {
        "name": args.scene,
        "box": [list(BOX[0]), list(BOX[1])],
        **geometry,
        "lights": lights,
        "render": {"blender": bpy.app.version_string, "engine": "CYCLES", "device": "CPU",
                   "samples": args.samples, "denoising": False, "resolution": [args.res, args.res],
                   "seed": args.seed, "views": {k: len(v) for k, v in positions.items()},
                   "camera_radius": CAMERA_RADIUS, "camera_angle_x": cam.data.angle_x,
                   "train_cameras": "upper hemisphere" if args.hemisphere else "full sphere",
                   "test_elevation_deg": args.test_elevation, "view_transform": "Standard",
                   "seconds": seconds, "total_seconds": round(time.time() - start, 2)},
    }
    (out / "scene.json").write_text(compact_json(info))
    log(f"done: {args.scene} at {args.res} px in {time.time() - start:.1f} s -> {out}")


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else [])
