"""GLB variants of a bundle: sizes, skinning errors, crowd distances, three.js screenshots.

    python tools/glb_report.py [--bundle checkpoints/default] [--data data] [--images docs/images]

Prints the size of one human (seed 7) in every variant, the largest distance of the 4- and
8-influence skins to anny's full weights over the training poses (`--data`: the shape and pose
data sets; a bundle without re-fitted 4-influence weights gets them fitted here), the closest
vertices of two bodies of a 64-body crowd in each layout (and in the old 0.8 m row), and, with
`--images`, writes a checker-textured body, a crowd and three bodies bound in a T-pose
(`bind=t`, `bone_axes=limb`, posed) as three.js renders them, and a VRM as @pixiv/three-vrm loads
it, in headless Chromium (tests/browser.py: needs `chromium` and npm).
"""

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from model.bundle import load_bundle
from model.humans import HumanModel
from model.rig import Rig
from model.skinning import dense_weights, refit_influences, skinning_error_mm, truncate
from service.formats import human_geometries
from service.gltf import COMPRESSIONS, GlbOptions, GlbTemplate, encode_humans, layout_offsets
from service.gltf.encoders import _poses
from service.gltf.lod import levels
from service.gltf.posing import _footprints, quat_matrices
from service.gltf.vrm import encode_vrm

from helpers import posed_vertices  # from tests/, on sys.path above


def bodies(humans: HumanModel, seed: int, count: int):
    seeds = list(range(seed, seed + count))
    shapes = humans.decode_shapes(humans.shape_codes_from_seeds(seeds))
    poses = humans.sample_poses(seeds)
    return human_geometries(shapes, poses, seeds)


def crowd_distance(template: GlbTemplate, crowd, layout: str | None) -> tuple[float, int]:
    """The closest vertices (m) of two different bodies, and how many pairs are under 5 cm;
    layout None is the old placement, 0.8 m apart along X whatever the poses."""
    skin = template.skin(8, "full")
    rest, heads, quats, _, _ = _poses(template, skin, crowd, levels(template, 0)[0])
    rotations = quat_matrices(quats[:, skin.canonical].reshape(-1, 4)).reshape(
        len(crowd), -1, 3, 3)
    posed = [posed_vertices(template, rest[i], heads[i], rotations[i], skin.skin_matrix)
             for i in range(len(crowd))]
    posed = [p - [0.0, p[:, 1].min(), 0.0] for p in posed]  # each standing on y = 0

    def footprint(points: np.ndarray) -> np.ndarray:
        return _footprints(points[None])[0]

    if layout is None:
        offsets = np.stack([(np.arange(len(crowd)) - (len(crowd) - 1) / 2) * 0.8,
                            np.zeros(len(crowd))], 1)
    else:
        offsets = layout_offsets(np.array([footprint(p) for p in posed]), layout)
    placed = [p + [dx, 0.0, dz] for p, (dx, dz) in zip(posed, offsets, strict=True)]
    trees = [cKDTree(p) for p in placed]
    boxes = np.array([footprint(p) for p in placed])
    closest, close_pairs = np.inf, 0
    for i in range(len(placed)):
        for j in range(i):
            gap = max(boxes[i, 0] - boxes[j, 1], boxes[j, 0] - boxes[i, 1],
                      boxes[i, 2] - boxes[j, 3], boxes[j, 2] - boxes[i, 3])
            if gap < 0.3:
                distance = float(trees[i].query(placed[j], distance_upper_bound=0.3)[0].min())
                closest = min(closest, distance)
                close_pairs += distance < 0.05
    return closest, close_pairs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", type=Path, default=ROOT / "checkpoints" / "default")
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--images", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    bundle = load_bundle(args.bundle)
    humans = HumanModel(bundle)
    assets = dict(bundle.assets)
    names = bundle.manifest["bone_names"]
    if args.data:
        from model.data.poses import PoseData
        from model.data.shapes import ShapeData

        shapes, poses = ShapeData(args.data / "shapes"), PoseData(args.data / "poses")
        t = shapes.template
        train = poses.quats[poses.split("train")]
        if "skin4_indices" not in assets:
            bones, weights = refit_influences(t["template_vertices"], t["template_bone_heads"],
                                              names, t["bone_parents"], t["skin_indices"],
                                              t["skin_weights"], train)
            assets["skin4_indices"], assets["skin4_weights"] = bones, weights
            print("4-influence weights fitted here (the bundle has none)")
        full = Rig.from_sparse_weights(names, t["bone_parents"], t["skin_indices"],
                                       t["skin_weights"])
        dense = dense_weights(t["skin_indices"], t["skin_weights"], len(names))
        rigs = {"4 largest": Rig.from_sparse_weights(names, t["bone_parents"], *truncate(dense, 4)),
                "4 re-fitted": Rig.from_sparse_weights(names, t["bone_parents"],
                                                       np.asarray(assets["skin4_indices"]),
                                                       np.asarray(assets["skin4_weights"])),
                "8 largest": Rig.from_sparse_weights(names, t["bone_parents"], *truncate(dense, 8))}
        body, heads = np.array(shapes.vertices[:4]), np.array(shapes.bone_heads[:4])
        print("\nskin vs anny's full weights, 4 training bodies x training (validation) poses")
        for name, rig in rigs.items():
            errors = [skinning_error_mm(full, rig, body, heads, poses.quats[poses.split(split)])
                      for split in ("train", "val")]
            print(f"  {name:12s} max {errors[0]['max_mm']:6.2f} mm ({errors[1]['max_mm']:.2f})")
    template = GlbTemplate.from_assets(assets, names)

    one = bodies(humans, 7, 1)
    print(f"\none human (seed 7), {template.glb_vertex_count} vertices:")
    print("  compress   influences=8  influences=4  humanoid,4")
    for compress in COMPRESSIONS:
        sizes = [len(encode_humans(template, one, GlbOptions(influences, skeleton,
                                                            compress=compress)))
                 for influences, skeleton in ((8, "full"), (4, "full"), (4, "humanoid"))]
        print(f"  {compress:9s}" + "".join(f"{s / 1000:11.0f} kB" for s in sizes))

    crowd = bodies(humans, 0, 64)
    print("\ncount=64 (seeds 0-63): closest vertices of two bodies, pairs under 5 cm")
    for layout in ("row", "grid", None):
        closest, pairs = crowd_distance(template, crowd, layout)
        print(f"  {layout or 'old 0.8 m row':14s} {closest * 100:6.1f} cm  {pairs} pairs")

    if args.images:
        from browser import viewer

        args.images.mkdir(parents=True, exist_ok=True)
        with viewer() as page:
            page.load(encode_humans(template, one), "human.glb", checker=True)
            page.screenshot(args.images / "glb_checker.png")
            page.load(encode_humans(template, bodies(humans, 0, 16), GlbOptions(
                layout="grid", compress="meshopt")), "crowd.glb")
            page.screenshot(args.images / "glb_crowd.png")
            page.load(encode_humans(template, bodies(humans, 7, 3), GlbOptions(
                bind="t", bone_axes="limb")), "bind_t.glb")
            page.screenshot(args.images / "glb_bind_t.png")
            (avatar,) = bodies(humans, 7, 1)
            page.load_vrm(encode_vrm(template, avatar, "DSPP human 7"))
            page.screenshot(args.images / "vrm_three_vrm.png")
        print(f"\nwrote glb_checker.png, glb_crowd.png, glb_bind_t.png and vrm_three_vrm.png "
              f"in {args.images}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
