"""Render a hand-held capture of objects on a textured table in a room with Cycles, and write it
as nerfstudio, instant-NGP and COLMAP captures.

Run inside Blender (3.x; tested with Debian's 3.4.1), headless::

    blender -b --factory-startup -P benchmarks/blender/room_capture.py -- --out DIR \\
        [--frames 120] [--width 240 --height 180] [--samples 48] [--seed 0] [--threads 2] \\
        [--python PYTHON] [--no-captures]

The scene (Blender's world, metres, +Z up): a closed room 8 x 8 x 3 m (a plank floor, brick
walls in four colours, a plain ceiling), a table (top 1.4 x 0.9 m at 0.75 m, four legs) under
a checked tablecloth, and on it the object: four primitives (a two-coloured Suzanne, a cube, a
two-coloured sphere, a torus lying flat), about 0.45 m across and 0.2 m tall. Every texture is
a procedural node (brick, checker, noise): nothing is downloaded. Light: a ceiling area light
over the table, a warm point light in a corner, a dim grey world.

The cameras follow a hand-held orbit: one turn around the object, 1.0-1.3 m from its axis and
0.3-0.6 m above the table, 60 degrees across, the azimuth, distance, height, aim and roll
(within about +-4 degrees) wobbling as sums of slow sines of random phase plus per-frame
jitter. Frames 13, 46 and 83 are motion-blurred (the camera turning by ``--blur-degrees``, 3:
about 12 px at 240 px, over the shutter, about an axis between its up and right axes: a
diagonal smear) and 29 and 101 defocused (f/0.9
focused at a third of the object's distance: about 10 px); all are training frames of
nerfstudio's interval split (every 8th frame, 0, 8, 16, ..., is held out). Renders: Cycles on
the CPU, ``--samples`` samples (adaptive; the blurred frames 4 times as many), light past the first bounce by Cycles' fast GI
approximation, the light paths clamped; Debian's Blender is built without OpenImageDenoise, so
nothing is denoised (the noise left: about 1.5% of full scale per pixel at 48 samples).
JPEG (quality 90), no alpha.

DIR then holds:

* ``images/frame_NNNNN.jpg``: the photos;
* ``renders.json``: per frame its camera-to-world matrix (Blender's ``matrix_world``: OpenGL
  camera axes, +X right, +Y up, looking down -Z), the intrinsics (fl_x, fl_y, cx, cy, w, h)
  and its blur (none, motion, defocus); the render settings and timings;
* ``object_mesh.ply``: the object's evaluated triangles in world coordinates (per-face colour),
  ``object.json``: its bounding box and the table top's height;
* ``scene_points.ply``: points sampled on every surface of the scene (the sparse points the
  captures carry).

Unless ``--no-captures``, ``write_captures.py`` (beside this file) then runs under ``--python``
(default: ``$PICAWARP_PYTHON``, else the ``python3`` on PATH; it needs numpy, Pillow, trimesh
and pycolmap) and writes the three captures of these renders (see its docstring).
"""

import argparse
import json
import math
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

import bpy
from mathutils import Euler, Matrix, Vector

sys.path.insert(0, str(Path(__file__).resolve().parent))
from render_nerf_synthetic import (Builder, compact_json, evaluated_triangles, bbox,  # noqa: E402
                                   island_split, srgb_to_linear, subdivide, write_ply)

LOG_PREFIX = "[room_capture]"
WRITER = Path(__file__).resolve().with_name("write_captures.py")
ROOM_HALF, ROOM_HEIGHT = 4.0, 3.0
TABLE_TOP, TABLE_HALF = 0.75, (0.7, 0.45)
TABLE_THICKNESS, LEG = 0.04, 0.05
OBJECT_CENTRE = Vector((0.0, 0.0, TABLE_TOP + 0.1))
CAMERA_ANGLE_X = math.radians(60.0)
MOTION_BLURRED, DEFOCUSED = (13, 46, 83), (29, 101)
BLURRED_SAMPLES = 4  # the blurred frames' samples, times --samples
SHAKE_AXIS = Vector((0.6, 0.8, 0.0))  # camera axes: a turn mostly about up, some about right
JPEG_QUALITY = 90
AREA_WATTS, POINT_WATTS = 90.0, 300.0


def log(message: str) -> None:
    print(f"{LOG_PREFIX} {message}", flush=True)


# ---- materials -----------------------------------------------------------------------------

def linear(srgb):
    return (*(srgb_to_linear(c) for c in srgb), 1.0)


def node_material(name: str, build) -> bpy.types.Material:
    """A Principled material whose base colour ``build(nodes, links)`` returns (a socket)."""
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = nodes["Principled BSDF"]
    bsdf.inputs["Roughness"].default_value = 0.8
    bsdf.inputs["Specular"].default_value = 0.1
    links.new(build(nodes, links), bsdf.inputs["Base Color"])
    return mat


def coordinates(nodes, kind: str = "Object"):
    """Texture coordinates in metres: "Object" (object space; the table top's) or "UV" (the
    planes' UV maps, laid out in metres along each plane)."""
    return nodes.new("ShaderNodeTexCoord").outputs[kind]


def brick_material(name: str, mortar, brick_a, brick_b) -> bpy.types.Material:
    """Bricks 0.5 x 0.2 m of two colours mixed by noise, in mortar."""
    def build(nodes, links):
        brick = nodes.new("ShaderNodeTexBrick")
        brick.inputs["Scale"].default_value = 2.0  # bricks of 0.5 m
        brick.inputs["Mortar Size"].default_value = 0.015
        brick.inputs["Color1"].default_value = linear(brick_a)
        brick.inputs["Color2"].default_value = linear(brick_b)
        brick.inputs["Mortar"].default_value = linear(mortar)
        links.new(coordinates(nodes, "UV"), brick.inputs["Vector"])
        return brick.outputs["Color"]
    return node_material(name, build)


def checker_material(name: str, a, b, squares_per_metre: float, noise: float = 0.0):
    """A checkerboard (squares 1/squares_per_metre wide), its colours varied by noise."""
    def build(nodes, links):
        checker = nodes.new("ShaderNodeTexChecker")
        checker.inputs["Scale"].default_value = squares_per_metre / 2.0  # two squares a period
        checker.inputs["Color1"].default_value = linear(a)
        checker.inputs["Color2"].default_value = linear(b)
        vector = coordinates(nodes)
        links.new(vector, checker.inputs["Vector"])
        if not noise:
            return checker.outputs["Color"]
        grain = nodes.new("ShaderNodeTexNoise")
        grain.inputs["Scale"].default_value = 6.0
        grain.inputs["Detail"].default_value = 2.0
        links.new(vector, grain.inputs["Vector"])
        mix = nodes.new("ShaderNodeMixRGB")
        mix.blend_type = "MULTIPLY"
        mix.inputs["Fac"].default_value = noise
        links.new(checker.outputs["Color"], mix.inputs["Color1"])
        links.new(grain.outputs["Color"], mix.inputs["Color2"])
        return mix.outputs["Color"]
    return node_material(name, build)


def plank_material(name: str) -> bpy.types.Material:
    """Floor planks: long bricks (1 x 0.15 m) of two browns, streaked by stretched noise."""
    def build(nodes, links):
        brick = nodes.new("ShaderNodeTexBrick")
        brick.inputs["Scale"].default_value = 1.0
        brick.inputs["Brick Width"].default_value = 1.0
        brick.inputs["Row Height"].default_value = 0.15
        brick.inputs["Mortar Size"].default_value = 0.006
        brick.inputs["Color1"].default_value = linear((0.55, 0.38, 0.24))
        brick.inputs["Color2"].default_value = linear((0.42, 0.28, 0.17))
        brick.inputs["Mortar"].default_value = linear((0.2, 0.13, 0.08))
        vector = coordinates(nodes, "UV")
        links.new(vector, brick.inputs["Vector"])
        stretch = nodes.new("ShaderNodeMapping")
        stretch.inputs["Scale"].default_value = (0.5, 8.0, 1.0)
        links.new(vector, stretch.inputs["Vector"])
        grain = nodes.new("ShaderNodeTexNoise")
        grain.inputs["Scale"].default_value = 3.0
        links.new(stretch.outputs["Vector"], grain.inputs["Vector"])
        mix = nodes.new("ShaderNodeMixRGB")
        mix.blend_type = "MULTIPLY"
        mix.inputs["Fac"].default_value = 0.35
        links.new(brick.outputs["Color"], mix.inputs["Color1"])
        links.new(grain.outputs["Color"], mix.inputs["Color2"])
        return mix.outputs["Color"]
    return node_material(name, build)


def plain_material(name: str, srgb) -> bpy.types.Material:
    return node_material(name, lambda nodes, links: _rgb(nodes, srgb))


def _rgb(nodes, srgb):
    rgb = nodes.new("ShaderNodeRGB")
    rgb.outputs["Color"].default_value = linear(srgb)
    return rgb.outputs["Color"]


# ---- the scene -----------------------------------------------------------------------------

def box_object(name: str, lo, hi, mat) -> bpy.types.Object:
    lo, hi = Vector(lo), Vector(hi)
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(lo + hi) / 2)
    obj = bpy.context.active_object
    obj.name = name
    obj.scale = hi - lo
    obj.data.materials.append(mat)
    bpy.ops.object.transform_apply(location=False, rotation=False, scale=True)
    return obj


def plane_object(name: str, corner, u, v, mat) -> bpy.types.Object:
    """The rectangle corner + [0, 1] u + [0, 1] v, one quad."""
    corner, u, v = Vector(corner), Vector(u), Vector(v)
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([corner, corner + u, corner + u + v, corner + v], [], [(0, 1, 2, 3)])
    uv = mesh.uv_layers.new(name="metres")  # (along u, along v) in metres: bricks run along walls
    for loop, (a, b) in zip(uv.data, ((0, 0), (u.length, 0), (u.length, v.length), (0, v.length))):
        loop.uv = (a, b)
    mesh.materials.append(mat)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def build_room() -> list:
    """Floor, ceiling, four walls, the table and its cloth; returns their objects."""
    w, h = ROOM_HALF, ROOM_HEIGHT
    walls = [("wall_x0", (-w, -w, 0), (0, 2 * w, 0), ((0.85, 0.85, 0.8), (0.35, 0.5, 0.7), (0.5, 0.62, 0.78))),
             ("wall_x1", (w, w, 0), (0, -2 * w, 0), ((0.85, 0.85, 0.8), (0.7, 0.35, 0.3), (0.8, 0.55, 0.45))),
             ("wall_y0", (w, -w, 0), (-2 * w, 0, 0), ((0.85, 0.85, 0.8), (0.4, 0.62, 0.4), (0.62, 0.78, 0.55))),
             ("wall_y1", (-w, w, 0), (2 * w, 0, 0), ((0.85, 0.85, 0.8), (0.75, 0.65, 0.3), (0.55, 0.45, 0.65)))]
    objects = [plane_object("floor", (-w, -w, 0), (2 * w, 0, 0), (0, 2 * w, 0), plank_material("planks")),
               plane_object("ceiling", (-w, w, h), (2 * w, 0, 0), (0, -2 * w, 0),
                            plain_material("ceiling", (0.9, 0.9, 0.88)))]
    for name, corner, u, colours in walls:
        objects.append(plane_object(name, corner, u, (0, 0, h), brick_material(name, *colours)))
    tx, ty = TABLE_HALF
    cloth = checker_material("tablecloth", (0.85, 0.82, 0.72), (0.55, 0.18, 0.16), 12.5, noise=0.25)
    objects.append(box_object("table_top", (-tx, -ty, TABLE_TOP - TABLE_THICKNESS),
                              (tx, ty, TABLE_TOP), cloth))
    wood = plain_material("legs", (0.3, 0.2, 0.13))
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (tx - 2 * LEG), sy * (ty - 2 * LEG)
            objects.append(box_object(f"leg_{sx}_{sy}", (x - LEG / 2, y - LEG / 2, 0),
                                      (x + LEG / 2, y + LEG / 2, TABLE_TOP - TABLE_THICKNESS), wood))
    return objects


def build_object() -> list:
    """The object on the table: (object, description) of each primitive, each resting on the
    table top (its lowest point 1 mm above it)."""
    b = Builder()
    ops = bpy.ops.mesh
    head = b.add(ops.primitive_monkey_add, "suzanne", [(0.85, 0.55, 0.25), (0.15, 0.35, 0.85)],
                 size=1.0, rotation=(math.radians(-20.0), 0.0, math.radians(15.0)))
    island_split(head)
    subdivide(head, 1)
    bpy.context.view_layer.update()
    head.scale = [0.22 / max(head.dimensions)] * 3
    head.location = (-0.09, 0.06, 0.0)
    b.add(ops.primitive_cube_add, "cube", (0.2, 0.6, 0.35), size=0.13,
          location=(0.14, 0.1, 0.0), rotation=(0.0, 0.0, math.radians(25.0)))
    b.add(ops.primitive_uv_sphere_add, "sphere", [(0.9, 0.85, 0.3), (0.6, 0.2, 0.55)],
          split=lambda c: c.z > 0.0, radius=0.065, segments=48, ring_count=24,
          location=(0.13, -0.12, 0.0))
    b.add(ops.primitive_torus_add, "torus", (0.9, 0.45, 0.1), major_radius=0.07,
          minor_radius=0.022, major_segments=64, minor_segments=20, location=(-0.08, -0.14, 0.0))
    bpy.context.view_layer.update()
    depsgraph = bpy.context.evaluated_depsgraph_get()
    for obj, _ in b.objects:  # each on the table
        lo, _ = bbox(evaluated_triangles(obj, depsgraph)[0])
        obj.location.z += TABLE_TOP + 0.001 - lo[2]
        bpy.context.view_layer.update()
    return b.objects


def describe_object(objects, out: Path) -> dict:
    """object_mesh.ply (world coordinates) and the object's bounding box."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    meshes, everything, described = [], [], []
    for obj, info in objects:
        verts, tris, mats = evaluated_triangles(obj, depsgraph)
        srgb = [obj.data.materials[m]["srgb"] for m in range(len(obj.data.materials))]
        meshes.append((verts, tris, [tuple(round(255 * c) for c in srgb[m]) for m in mats]))
        everything += verts
        lo, hi = bbox(verts)
        described.append({**info, "bbox_min": lo, "bbox_max": hi, "n_triangles": len(tris)})
    write_ply(out / "object_mesh.ply", meshes)
    lo, hi = bbox(everything)
    return {"mesh": "object_mesh.ply", "frame": "world", "bbox_min": lo, "bbox_max": hi,
            "table_top": TABLE_TOP, "objects": described}


def triangle_area(a, b, c) -> float:
    return 0.5 * (Vector(b) - Vector(a)).cross(Vector(c) - Vector(a)).length


def sample_points(objects, n: int, rng: random.Random, out: Path) -> int:
    """scene_points.ply: ``n`` points on all the scene's surfaces, area-weighted (ASCII PLY,
    x y z and a grey level by height: the sparse points a capture carries)."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    triangles = []
    for obj in objects:
        verts, tris, _ = evaluated_triangles(obj, depsgraph)
        triangles += [(verts[a], verts[b], verts[c]) for a, b, c in tris]
    areas = [triangle_area(*t) for t in triangles]
    chosen = rng.choices(triangles, weights=areas, k=n)
    lines = []
    for a, b, c in chosen:
        u, v = rng.random(), rng.random()
        if u + v > 1.0:
            u, v = 1.0 - u, 1.0 - v
        p = Vector(a) + u * (Vector(b) - Vector(a)) + v * (Vector(c) - Vector(a))
        grey = max(0, min(255, round(255 * p.z / ROOM_HEIGHT)))
        lines.append(f"{p.x:.6f} {p.y:.6f} {p.z:.6f} {grey} {grey} {grey}")
    header = ["ply", "format ascii 1.0", f"element vertex {n}", "property float x",
              "property float y", "property float z", "property uchar red", "property uchar green",
              "property uchar blue", "end_header"]
    (out / "scene_points.ply").write_text("\n".join(header + lines) + "\n")
    return n


def setup_lights() -> dict:
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.05, 0.05, 0.05, 1.0)
    bpy.context.scene.world = world
    area = bpy.data.lights.new("ceiling_light", "AREA")
    area.shape, area.size = "SQUARE", 1.5
    area.energy = AREA_WATTS
    area_obj = bpy.data.objects.new("ceiling_light", area)
    area_obj.location = (0.4, -0.3, ROOM_HEIGHT - 0.05)
    bpy.context.scene.collection.objects.link(area_obj)
    point = bpy.data.lights.new("corner_light", "POINT")
    point.energy, point.shadow_soft_size = POINT_WATTS, 0.3
    point.color = (1.0, 0.85, 0.7)
    point_obj = bpy.data.objects.new("corner_light", point)
    point_obj.location = (-2.8, 2.6, 2.2)
    bpy.context.scene.collection.objects.link(point_obj)
    return {"area": {"watts": AREA_WATTS, "size_m": 1.5, "at": list(area_obj.location)},
            "point": {"watts": POINT_WATTS, "at": list(point_obj.location)}, "world": 0.05}


def setup_render(width: int, height: int, samples: int, seed: int, threads: int) -> None:
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_adaptive_sampling = True
    scene.cycles.adaptive_threshold = 0.02
    scene.cycles.use_denoising = False  # Debian's Blender has no OpenImageDenoise
    scene.cycles.seed = seed
    scene.cycles.max_bounces = 3
    scene.cycles.diffuse_bounces = 2
    scene.cycles.use_fast_gi = True  # light past the first bounce approximated: less noise
    scene.cycles.ao_bounces_render = 1
    scene.cycles.glossy_bounces = 1
    scene.cycles.transmission_bounces = 0
    scene.cycles.volume_bounces = 0
    scene.cycles.sample_clamp_direct = 4.0
    scene.cycles.sample_clamp_indirect = 1.0
    scene.cycles.caustics_reflective = False
    scene.cycles.caustics_refractive = False
    scene.render.threads_mode = "FIXED" if threads else "AUTO"
    if threads:
        scene.render.threads = threads
    scene.render.use_persistent_data = False  # with it, motion blur rendered wrong textures
    scene.render.film_transparent = False
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    scene.render.image_settings.file_format = "JPEG"
    scene.render.image_settings.color_mode = "RGB"
    scene.render.image_settings.quality = JPEG_QUALITY
    scene.render.use_file_extension = True
    scene.cycles.motion_blur_position = "CENTER"
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0


def make_camera():
    data = bpy.data.cameras.new("camera")
    data.sensor_fit = "HORIZONTAL"
    data.angle = CAMERA_ANGLE_X
    data.clip_start, data.clip_end = 0.05, 50.0
    cam = bpy.data.objects.new("camera", data)
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    return cam


# ---- the hand-held path --------------------------------------------------------------------

class Wobble:
    """A slow random function of the path parameter s in [0, 1): a sum of sines of random
    phase (1 to 5 periods a turn, amplitudes falling as 1/k), scaled to about +-1."""

    def __init__(self, rng: random.Random):
        self.terms = [(k, rng.uniform(0, 2 * math.pi), rng.uniform(0.5, 1.0) / k) for k in range(1, 6)]
        self.norm = sum(a for _, _, a in self.terms)

    def __call__(self, s: float) -> float:
        return sum(a * math.sin(2 * math.pi * k * s + p) for k, p, a in self.terms) / self.norm


def hand_held_path(n: int, seed: int) -> list:
    """``n`` camera-to-world matrices along one wobbly turn around the object."""
    rng = random.Random(seed)
    azimuth, distance, height, roll = (Wobble(rng) for _ in range(4))
    aim = [Wobble(rng) for _ in range(3)]
    poses = []
    for i in range(n):
        s = i / n
        theta = 2 * math.pi * s + 0.12 * azimuth(s) + rng.gauss(0, 0.004)
        r = 1.15 + 0.15 * distance(s) + rng.gauss(0, 0.01)
        z = TABLE_TOP + 0.45 + 0.15 * height(s) + rng.gauss(0, 0.008)
        eye = Vector((r * math.cos(theta), r * math.sin(theta), z))
        target = OBJECT_CENTRE + Vector([0.04 * w(s) + rng.gauss(0, 0.004) for w in aim])
        rotation = (target - eye).to_track_quat("-Z", "Y").to_matrix().to_4x4()
        tilt = math.radians(4.0) * roll(s) + rng.gauss(0, math.radians(0.3))
        poses.append(Matrix.Translation(eye) @ rotation @ Matrix.Rotation(tilt, 4, "Z"))
    return poses


def render_frames(cam, poses, out: Path, blur_degrees: float, samples: int, indices=None) -> list:
    """Render the poses (those of ``indices``; all by default) into ``out/images``; frames
    MOTION_BLURRED turn by ``blur_degrees`` (about SHAKE_AXIS) over the shutter, frames
    DEFOCUSED are focused at a third of the distance to the object with the lens wide open.
    The blurred frames take BLURRED_SAMPLES times ``samples`` (their light paths vary more:
    at ``samples`` their noise would be several times the others')."""
    scene = bpy.context.scene
    (out / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for i in range(len(poses)) if indices is None else indices:
        pose = poses[i]
        blur = "motion" if i in MOTION_BLURRED else "defocus" if i in DEFOCUSED else None
        scene.cycles.samples = samples * (BLURRED_SAMPLES if blur else 1)
        cam.animation_data_clear()
        cam.matrix_world = pose
        scene.render.use_motion_blur = blur == "motion"
        cam.data.dof.use_dof = blur == "defocus"
        if blur == "motion":
            # keyframes a frame either side turned by -+blur_degrees about SHAKE_AXIS, linear:
            # the shutter (one frame, centred) sees it turn by blur_degrees, the pose in the
            # middle
            half = Matrix.Rotation(math.radians(blur_degrees), 4, SHAKE_AXIS)
            scene.render.motion_blur_shutter = 1.0
            cam.rotation_mode = "QUATERNION"
            previous = None
            for frame, turn in ((0, half.inverted()), (2, half)):
                location, rotation, _ = (pose @ turn).decompose()
                if previous is not None and previous.dot(rotation) < 0:
                    rotation.negate()  # the nearer of q and -q: no spin between the keys
                previous = rotation
                cam.location, cam.rotation_quaternion = location, rotation
                cam.keyframe_insert("location", frame=frame)
                cam.keyframe_insert("rotation_quaternion", frame=frame)
            for curve in cam.animation_data.action.fcurves:
                for key in curve.keyframe_points:
                    key.interpolation = "LINEAR"
            scene.frame_set(1)
        elif blur == "defocus":
            cam.data.dof.focus_distance = (OBJECT_CENTRE - pose.translation).length / 3
            cam.data.dof.aperture_fstop = 0.9
        bpy.context.view_layer.update()
        name = f"frame_{i:05d}"
        scene.render.filepath = str(out / "images" / name)
        t0 = time.time()
        bpy.ops.render.render(write_still=True)
        if not (out / "images" / f"{name}.jpg").is_file():
            raise RuntimeError(f"Blender did not write {out / 'images' / name}.jpg")
        frames.append({"file_path": f"images/{name}.jpg", "c2w": [list(row) for row in pose],
                       "blur": blur, "seconds": round(time.time() - t0, 2)})
        log(f"frame {i + 1}/{len(poses)}{' (' + blur + ')' if blur else ''} "
            f"({time.time() - t0:.2f} s)")
    cam.animation_data_clear()
    return frames


# ---- main ----------------------------------------------------------------------------------

def parse_args(argv):
    p = argparse.ArgumentParser(prog="blender -b --factory-startup -P room_capture.py --",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, type=Path, help="capture folder (created)")
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--width", type=int, default=240)
    p.add_argument("--height", type=int, default=180)
    p.add_argument("--samples", type=int, default=48, help="Cycles samples per pixel (at most)")
    p.add_argument("--seed", type=int, default=0, help="seeds the path and Cycles")
    p.add_argument("--threads", type=int, default=0, help="render threads (0: all cores)")
    p.add_argument("--blur-degrees", type=float, default=3.0,
                   help="the motion-blurred frames' turn over the shutter")
    p.add_argument("--points", type=int, default=4000, help="points in scene_points.ply")
    p.add_argument("--python", default=os.environ.get("PICAWARP_PYTHON") or shutil.which("python3"),
                   help="the Python that runs write_captures.py")
    p.add_argument("--no-captures", action="store_true",
                   help="only the renders and their record; write_captures.py not run")
    args = p.parse_args(argv)
    if args.frames < 2:
        p.error("--frames must be at least 2")
    for key in ("width", "height", "samples", "points"):
        if getattr(args, key) < 1:
            p.error(f"--{key} must be at least 1")
    return args


def main(argv) -> int:
    args = parse_args(argv)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    start = time.time()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    room = build_room()
    objects = build_object()
    obj_info = describe_object(objects, out)
    (out / "object.json").write_text(compact_json(obj_info))
    sample_points(room + [o for o, _ in objects], args.points, random.Random(args.seed + 1), out)
    lights = setup_lights()
    setup_render(args.width, args.height, args.samples, args.seed, args.threads)
    cam = make_camera()
    frames = render_frames(cam, hand_held_path(args.frames, args.seed), out, args.blur_degrees,
                           args.samples)
    fl = 0.5 * args.width / math.tan(0.5 * CAMERA_ANGLE_X)
    record = {
        "camera": {"fl_x": fl, "fl_y": fl, "cx": args.width / 2, "cy": args.height / 2,
                   "w": args.width, "h": args.height, "camera_angle_x": CAMERA_ANGLE_X},
        "frames": frames,
        "object": obj_info,
        "points": "scene_points.ply",
        "lights": lights,
        "render": {"blender": bpy.app.version_string, "engine": "CYCLES", "device": "CPU",
                   "samples": args.samples, "adaptive_threshold": 0.02, "denoising": False,
                   "resolution": [args.width, args.height], "seed": args.seed,
                   "blurred_frames_samples": args.samples * BLURRED_SAMPLES,
                   "jpeg_quality": JPEG_QUALITY, "motion_blurred": list(MOTION_BLURRED),
                   "defocused": list(DEFOCUSED), "blur_degrees": args.blur_degrees,
                   "defocus": {"fstop": 0.9, "focus": "a third of the distance to the object"},
                   "seconds": round(time.time() - start, 1)},
    }
    (out / "renders.json").write_text(compact_json(record))
    log(f"rendered {len(frames)} frames in {time.time() - start:.1f} s -> {out}")
    if args.no_captures:
        return 0
    if not args.python:
        log("no python3 found: run write_captures.py yourself")
        return 1
    command = [args.python, str(WRITER), str(out)]
    log("running " + " ".join(command))
    return subprocess.call(command)


if __name__ == "__main__":
    code = main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else [])
    sys.stdout.flush()
    os._exit(code)  # Blender's own exit status is 0 whatever the script returns
