"""Regenerate the bundled example meshes (run once; the outputs are committed).

    PYTHONPATH=src python src/textmesh4d/assets/generate.py --force

``cube.obj`` (+ ``cube.mtl``, ``cube.png``): a closed box, each side split 4×4, with its
six sides laid out as a 4×3 cross in one 256×192 texture — so the UV charts are cut along
seams while the positions are welded: 98 vertices, 192 faces, 125 distinct UVs (150
corners of the side grids, less those shared by neighbouring cells of the cross).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from textmesh4d.errors import TextMesh4DError
from textmesh4d.geometry.mesh import Mesh, save_obj

SEGMENTS = 4
CELL = 64  # texture pixels per side
# side: (outward normal, tangent, bitangent) with tangent × bitangent = normal, and its
# (column, row) in the cross, row 0 at the bottom of the image
SIDES = [
    ((1, 0, 0), (0, 0, -1), (0, 1, 0), (2, 1)),
    ((-1, 0, 0), (0, 0, 1), (0, 1, 0), (0, 1)),
    ((0, 1, 0), (1, 0, 0), (0, 0, -1), (1, 2)),
    ((0, -1, 0), (1, 0, 0), (0, 0, 1), (1, 0)),
    ((0, 0, 1), (1, 0, 0), (0, 1, 0), (1, 1)),
    ((0, 0, -1), (-1, 0, 0), (0, 1, 0), (3, 1)),
]
COLORS = [
    (0.85, 0.25, 0.2),
    (0.2, 0.6, 0.85),
    (0.3, 0.75, 0.3),
    (0.9, 0.75, 0.2),
    (0.6, 0.35, 0.8),
    (0.9, 0.5, 0.2),
]


def cube() -> Mesh:
    n = SEGMENTS
    s = np.linspace(-0.5, 0.5, n + 1)
    S, R = np.meshgrid(s, s, indexing="xy")  # (n+1, n+1), S along the tangent
    positions, uvs, faces = [], [], []
    for k, (normal, t, b, (col, row)) in enumerate(SIDES):
        p = 0.5 * np.asarray(normal) + S[..., None] * np.asarray(t) + R[..., None] * np.asarray(b)
        positions.append(p.reshape(-1, 3))
        uvs.append(np.stack([(col + S + 0.5) / 4, (row + R + 0.5) / 3], -1).reshape(-1, 2))
        idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1) + k * (n + 1) ** 2
        a, bb, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
        faces.append(
            np.concatenate(
                [np.stack([a, bb, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
            )
        )
    p, uv, f = np.concatenate(positions), np.concatenate(uvs), np.concatenate(faces)
    # weld positions (sides share their edges); UVs stay per corner
    _, first, inverse = np.unique(p, axis=0, return_index=True, return_inverse=True)
    uv_unique, uv_inverse = np.unique(uv, axis=0, return_inverse=True)
    return Mesh(
        vertices=torch.from_numpy(p[first].astype(np.float32)),
        faces=torch.from_numpy(inverse.reshape(-1)[f].astype(np.int64)),
        uvs=torch.from_numpy(uv_unique.astype(np.float32)),
        uv_faces=torch.from_numpy(uv_inverse.reshape(-1)[f].astype(np.int64)),
        texture=torch.from_numpy(_texture()),
    )


def _texture() -> np.ndarray:
    """(192,256,3): each side's cell a checkerboard in its own color, unused cells grey."""
    img = np.full((3 * CELL, 4 * CELL, 3), 0.5, np.float32)
    yy, xx = np.mgrid[0:CELL, 0:CELL]
    checker = (((yy // 16) + (xx // 16)) % 2)[..., None]
    border = ((yy < 2) | (xx < 2) | (yy >= CELL - 2) | (xx >= CELL - 2))[..., None]
    for (_, _, _, (col, row)), color in zip(SIDES, COLORS):
        c = np.asarray(color, np.float32)
        cell = np.where(checker, c, 0.6 * c + 0.4)
        cell = np.where(border, 0.1, cell)
        top = (2 - row) * CELL  # image row 0 is the top; UV row 0 the bottom
        img[top : top + CELL, col * CELL : (col + 1) * CELL] = cell
    return img


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--force", action="store_true", help="overwrite the existing files")
    args = parser.parse_args()
    try:
        out = save_obj(cube(), Path(__file__).with_name("cube.obj"), force=args.force)
    except TextMesh4DError as exc:
        raise SystemExit(f"error: {exc}") from None
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
