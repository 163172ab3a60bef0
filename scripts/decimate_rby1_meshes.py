#!/usr/bin/env python3
"""Remake the decimated visual meshes of the shipped RB-Y1 model (mof_core/assets/rby1a/).

    pip install fast-simplification        # a maintainer tool, not a dependency of mof
    scripts/decimate_rby1_meshes.py UPSTREAM_MUJOCO_DIR [--out mof_core/assets/rby1a/mujoco] [--reduction 0.75]

UPSTREAM_MUJOCO_DIR holds the upstream `flat_act_v1.2.xml` and its `assets/` (README.md there
names the RB-Y1 SDK commit). Only meshes that no colliding geom uses (contype = conaffinity = 0,
the `visual` and `in-model-collision` classes) are decimated, with quadric edge collapse
(fast-simplification) to ``1 - reduction`` of their faces (meshes under 400 faces are kept);
every mesh a colliding geom uses is copied unchanged, and every body of the file has an explicit
`<inertial>`, so masses, inertias and contact geometry, hence the physics, stay bit for bit the
upstream model's (`tests/core/test_robot_model.py` checks both properties).
"""

from __future__ import annotations

import argparse
import pathlib
import re
import shutil

import mujoco
import numpy as np

MJCF = "flat_act_v1.2.xml"
HEADER = "# decimated from the RB-Y1 SDK mesh (quadric edge collapse, fast-simplification): see ../../README.md\n"


def visual_only_meshes(mjcf: pathlib.Path) -> tuple[list[str], list[str]]:
    """(files of meshes no colliding geom uses, every mesh file) of an MJCF."""
    xml = mjcf.read_text()
    model = mujoco.MjModel.from_xml_path(str(mjcf))
    colliding = {
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_MESH, int(model.geom_dataid[g]))
        for g in range(model.ngeom)
        if (model.geom_contype[g] or model.geom_conaffinity[g]) and model.geom_dataid[g] >= 0
    }
    names_of: dict[str, set[str]] = {}
    for tag in re.findall(r"<mesh\b[^>]*>", xml):
        file = re.search(r'file="([^"]+)"', tag)
        if file:
            name = re.search(r'name="([^"]+)"', tag)
            names_of.setdefault(file.group(1), set()).add(name.group(1) if name else pathlib.Path(file.group(1)).stem)
    files = sorted(names_of)
    return [f for f in files if not (names_of[f] & colliding)], files


def read_obj(path: pathlib.Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (merged where equal) and triangles (polygons fanned) of an OBJ file."""
    verts, faces = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            idx = [int(t.split("/")[0]) - 1 for t in line.split()[1:]]
            faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    unique, inverse = np.unique(np.asarray(verts).round(9), axis=0, return_inverse=True)
    tri = inverse.reshape(-1)[np.asarray(faces, dtype=np.int64)]
    keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    return unique, tri[keep]


def main() -> int:
    import fast_simplification

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("upstream", type=pathlib.Path)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("mof_core/assets/rby1a/mujoco"))
    parser.add_argument("--reduction", type=float, default=0.75)
    args = parser.parse_args()
    decimate, files = visual_only_meshes(args.upstream / MJCF)
    shutil.copy2(args.upstream / MJCF, args.out / MJCF)
    before = after = 0
    for f in files:
        target = args.out / f
        target.parent.mkdir(parents=True, exist_ok=True)
        if f not in decimate:
            shutil.copy2(args.upstream / f, target)
            continue
        verts, tri = read_obj(args.upstream / f)
        before += len(tri)
        if len(tri) > 400:
            verts, tri = fast_simplification.simplify(verts.astype(np.float32), tri.astype(np.int32),
                                                      target_reduction=args.reduction)  # fmt: skip
        after += len(tri)
        with open(target, "w") as out:
            out.write(HEADER)
            out.writelines(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in verts)
            out.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in tri)
    print(f"{len(decimate)} of {len(files)} meshes decimated ({before} → {after} faces); the rest copied unchanged")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
