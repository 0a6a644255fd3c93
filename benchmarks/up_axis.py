"""How well ``--up auto`` finds a mesh's up axis, on Liu & Jacobson's meshes and the built-in scene.

    benchmarks/lj_reference.sh            # clones their repository (its meshes/ folder) into build/
    python benchmarks/up_axis.py [--meshes build/lj_reference/CubicStylization_Cpp/meshes]
        [--tilts 0 4] [--out docs/results/up_axis/up_axis.json]

For every mesh (the folder's OBJ files, and the built-in scene) it gives:

- ``as stored``: the axis auto picks for the file as it is (an OBJ: the convention is +y), and
  how (``picawarp.data.up_axis.choose_up``);
- ``up``: the mesh's up axis as a person sees it (:data:`KNOWN_UP`, from renders of each mesh
  with each of the six axes up; none where the object has no one up: a blob, a flat flower, a
  machine part);
- for a mesh with an up: copies turned so that their up is each of the six axes, then tilted by
  each of ``--tilts`` degrees (about X, and half that about Y), each judged with the
  convention of an OBJ file (+y) and of a PLY file (+z): how many of the 12 copies a tilt
  auto gives their up back, and which not (as ``axis.suffix->chosen``).

Prints a Markdown table and writes the rows as JSON (--out) and the table beside it (.md).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from picawarp.data import scenes, up_axis  # noqa: E402

# the up a person sees in each mesh (None: no one up)
KNOWN_UP = {"beetle": "+y", "bob": "+y", "bumpy": None, "bunny": "+z", "cactus": "+y",
            "horse": "+y", "kleinBottle": "+y", "lilium": None, "ogre": "+y", "rockerArm": None,
            "spot": "+y", "builtin": "+z"}
CONVENTIONS = (".obj", ".ply")


def tilt(degrees: float) -> np.ndarray:
    """A turn by ``degrees`` about X, then by half that about Y."""
    a, b = math.radians(degrees), math.radians(degrees / 2)
    about_x = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    about_y = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    return about_y @ about_x


def turned_copies(mesh, up: str, degrees: float) -> tuple[int, list[str]]:
    """(how many of the copies auto gives their up back, the others as 'axis.suffix->chosen')."""
    right, wrong = 0, []
    for target in up_axis.UP_AXES:
        R = up_axis.rotation_to_z(target).T @ tilt(degrees) @ up_axis.rotation_to_z(up)
        copy = mesh.copy()
        copy.vertices = np.asarray(mesh.vertices) @ R.T
        for suffix in CONVENTIONS:
            chosen, _ = up_axis.choose_up(copy, "auto", "copy" + suffix)
            if chosen == target:
                right += 1
            else:
                wrong.append(f"{target}{suffix}->{chosen}")
    return right, wrong


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--meshes", default=str(ROOT / "build/lj_reference/CubicStylization_Cpp/meshes"),
                   help="a folder of Liu & Jacobson's meshes (their repository's meshes/)")
    p.add_argument("--tilts", type=float, nargs="+", default=[0.0, 4.0], help="degrees")
    p.add_argument("--out", default=str(ROOT / "docs/results/up_axis/up_axis.json"))
    args = p.parse_args(argv)
    files = sorted(Path(args.meshes).glob("*.obj"))
    if not files:
        p.error(f"no .obj files in {args.meshes} (benchmarks/lj_reference.sh clones them)")
    meshes = {f.stem: (scenes.load_mesh(f), f) for f in files}
    meshes["builtin"] = (scenes.builtin_scene_mesh(), Path("builtin.ply"))  # +z up, as a PLY
    rows = []
    for name, (mesh, path) in meshes.items():
        chosen, how = up_axis.choose_up(mesh, "auto", path)
        row = {"mesh": name, "vertices": len(mesh.vertices), "as_stored": chosen, "how": how,
               "up": KNOWN_UP.get(name), "turned": {}}
        if row["up"] is not None:
            for degrees in args.tilts:
                right, wrong = turned_copies(mesh, row["up"], degrees)
                row["turned"][f"{degrees:g}"] = {"right": right, "of": 6 * len(CONVENTIONS), "wrong": wrong}
        rows.append(row)
    head = ["mesh", "up", "auto as stored", *(f"turned, tilt {d:g} deg" for d in args.tilts)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["mesh"], r["up"] or "-", r["as_stored"]]
        for d in args.tilts:
            t = r["turned"].get(f"{d:g}")
            wrong = "" if t is None or not t["wrong"] else \
                f" ({', '.join(t['wrong'])})" if len(t["wrong"]) <= 2 else " (the wrong ones: the JSON)"
            cells.append("-" if t is None else f"{t['right']}/{t['of']}{wrong}")
        lines.append("| " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    print(table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=2) + "\n")
    out.with_suffix(".md").write_text(table + "\n")


if __name__ == "__main__":
    main()
