"""Contact sheets of training shapes and poses, rendered headless on the CPU with matplotlib.

Orthographic front view (the camera on -Y looking at the body's front), flat shading, back faces
culled and the rest drawn far to near; every panel shares one scale, with the ground at the feet.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.collections import PolyCollection

from model.data.poses import PoseData
from model.data.shapes import ShapeData
from model.rig import Rig, place_on_ground

LIGHT = np.array([0.3, -1.0, 0.6]) / np.linalg.norm([0.3, -1.0, 0.6])
SKIN = np.array([0.85, 0.68, 0.58])


def draw_body(ax, vertices: np.ndarray, faces: np.ndarray) -> None:
    triangles = vertices[faces]  # (F, 3, 3)
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
    front = normals[:, 1] < 0  # facing the camera, which looks along +Y
    triangles, normals = triangles[front], normals[front]
    order = np.argsort(-triangles[:, :, 1].mean(1))  # far (large y) first
    triangles, normals = triangles[order], normals[order]
    shade = 0.35 + 0.65 * np.clip(normals @ LIGHT, 0, 1)
    colors = np.clip(shade[:, None] * SKIN, 0, 1)
    polygons = triangles[:, :, [0, 2]]  # screen: x to the right, z up
    ax.add_collection(PolyCollection(polygons, facecolors=colors, edgecolors="none",
                                     antialiased=False))


def contact_sheet(bodies: np.ndarray, faces: np.ndarray, titles: list[str], out: Path,
                  columns: int = 8, title: str = "") -> None:
    """Render (N, V, 3) bodies standing on z = 0 side by side into one PNG."""
    rows = int(np.ceil(len(bodies) / columns))
    half_width = float(np.abs(bodies[..., 0]).max()) + 0.05
    top = float(bodies[..., 2].max()) + 0.05
    fig, axes = plt.subplots(rows, columns, figsize=(columns * 1.6, rows * 2.6), squeeze=False)
    for ax, body, label in zip(axes.flat, bodies, titles, strict=False):  # spare cells
        draw_body(ax, body, faces)
        ax.axhline(0.0, color="0.5", linewidth=0.8)
        ax.set_xlim(-half_width, half_width)
        ax.set_ylim(-0.05, top)
        ax.set_aspect("equal")
        ax.set_title(label, fontsize=7)
        ax.axis("off")
    for ax in list(axes.flat)[len(bodies):]:
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def preview(shapes_dir: Path, poses_dir: Path, out: Path, count: int = 24, seed: int = 0):
    """Write shapes.png (random training shapes) and poses.png (training poses on the mean body)."""
    shapes, poses = ShapeData(shapes_dir), PoseData(poses_dir)
    rng = np.random.default_rng(seed)
    faces = shapes.template["faces"]
    train = shapes.split("train")
    picked = np.sort(rng.choice(train, size=min(count, len(train)), replace=False))
    bodies = place_on_ground(torch.from_numpy(np.asarray(shapes.vertices[picked]))).numpy()
    params = shapes.params
    titles = [f"{params['height_m'][i]:.2f} m, {params['mass_kg'][i]:.0f} kg" for i in picked]
    contact_sheet(bodies, faces, titles, out / "shapes.png",
                  title=f"{len(picked)} random training shapes (anny, rest pose)")

    # Poses: spread over the training clips, on the mean training body.
    pose_index = _spread_over_clips(poses, poses.split("train"), count, rng)
    mean_vertices = torch.from_numpy(np.asarray(shapes.vertices[train[:512]]).mean(0))[None]
    mean_heads = torch.from_numpy(shapes.bone_heads[train[:512]].mean(0))[None]
    quats = torch.from_numpy(poses.quats[pose_index])
    n = len(quats)
    rig = Rig.from_assets(shapes.template, shapes.template["bone_names"])
    posed = rig.skin(mean_vertices.expand(n, -1, -1), mean_heads.expand(n, -1, -1), quats).numpy()
    titles = [f"{poses.clip[i]} #{poses.frame[i]}" + (" (mirror)" if poses.mirrored[i] else "")
              for i in pose_index]
    contact_sheet(posed, faces, titles, out / "poses.png",
                  title=f"{n} training poses on the mean body (retargeted mocap)")
    return [out / "shapes.png", out / "poses.png"]


def _spread_over_clips(poses: PoseData, index: np.ndarray, count: int, rng) -> np.ndarray:
    clips = sorted(set(poses.clip[index]))
    picked = []
    for k in range(count):
        clip = clips[k % len(clips)]
        candidates = index[poses.clip[index] == clip]
        picked.append(rng.choice(candidates))
    return np.array(picked)


def preview_bundle(bundle_dir: Path, out: Path, count: int = 24, seed: int = 0) -> list[Path]:
    """Contact sheets of a bundle's samples: rest shapes, and humans (shape + pose)."""
    from model.bundle import load_bundle
    from model.humans import HumanModel

    humans = HumanModel(load_bundle(bundle_dir))
    seeds = list(range(seed, seed + count))
    shapes = humans.decode_shapes(humans.shape_codes_from_seeds(seeds))
    poses = humans.sample_poses(seeds)
    faces = humans.faces.numpy()
    m = shapes.measurements
    titles = [f"seed {s}: {h:.2f} m, {w:.0f} kg" for s, h, w in
              zip(seeds, m["height_m"].tolist(), m["mass_kg"].tolist(), strict=True)]
    rest = place_on_ground(shapes.rest_vertices).numpy()
    contact_sheet(rest, faces, titles, out / "samples_shapes.png",
                  title=f"{count} sampled shapes (z -> generator -> decoder), bundle "
                        f"{humans.bundle.bundle_id}")
    posed = humans.pose_vertices(shapes, poses).numpy()
    contact_sheet(posed, faces, [f"seed {s}" for s in seeds], out / "samples_humans.png",
                  title=f"{count} sampled humans (sampled shape skinned with a sampled pose)")
    return [out / "samples_shapes.png", out / "samples_humans.png"]
