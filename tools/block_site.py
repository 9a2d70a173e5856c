"""The courtyard bundle with its site as 96 triangles: the 200 m ground in 48 and its four blocks closed, 12 each.

Issue #14's sparse site: a big ground plane and a few blocks, the shape that made
137,000 surface nodes and a 289 MB prepare cache before the nodes followed what
light can take to the views. The frames, panorama and truth are the courtyard's
(its windows and open-bottomed boxes differ from these closed blocks by a few
centimetres, which only the truth comparison would see).

    python tools/block_site.py examples/courtyard /tmp/site96
    sunlit estimate /tmp/site96 --out /tmp/site96/est
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

from sunlit.io.meshes import Mesh, save_mesh

BLOCKS = (([-9, 5, 0], [-3, 11, 7]), ([4, -3, 0], [10, 4, 5]), ([-8, -6, 0], [-3, -5.6, 1.8]),
          ([0.8, 0.8, 0], [1.3, 1.3, 5]))    # house A, house B, the low wall, the pillar (fixture_scene.courtyard)
BOX_FACES = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5],
                      [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])


def block_site() -> Mesh:
    """The 200 m ground as 4 x 6 cells (48 triangles) and the four blocks (12 triangles each)."""
    xs, ys = np.linspace(-100, 100, 5), np.linspace(-100, 100, 7)
    vertices = [np.array([[x, y, 0.0] for x in xs for y in ys])]
    faces = [np.array([f for i in range(4) for j in range(6)
                       for f in ([i * 7 + j, (i + 1) * 7 + j, (i + 1) * 7 + j + 1],
                                 [i * 7 + j, (i + 1) * 7 + j + 1, i * 7 + j + 1])])]
    for lo, hi in BLOCKS:
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        corners = [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                   [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]]
        faces.append(BOX_FACES + sum(len(v) for v in vertices))
        vertices.append(np.asarray(corners, float))
    return Mesh(np.concatenate(vertices), np.concatenate(faces).astype(np.int64))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle", type=Path, help="the courtyard bundle (examples/courtyard)")
    ap.add_argument("out", type=Path, help="bundle folder to (re)create")
    args = ap.parse_args(argv)
    if args.out.exists():
        shutil.rmtree(args.out)
    shutil.copytree(args.bundle, args.out, ignore=shutil.ignore_patterns(".sunlit"))
    mesh = block_site()
    save_mesh(args.out / "geometry.ply", mesh)
    print(f"{args.out}: {len(mesh.faces)} triangles")
    return 0


if __name__ == "__main__":
    sys.exit(main())
