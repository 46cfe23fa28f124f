"""JSON encoding of samples (orjson, numpy arrays serialised natively), and the media types
(the formats themselves: service/formats.py)."""

import numpy as np
import orjson
import torch

from model.rotations import quat_to_euler_xyz_deg

JSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


def pose_dicts(quats: torch.Tensor, joints: list[str]) -> list[dict]:
    """(B, C, 4) quaternions -> per sample {joint: {"quat", "euler_xyz_deg"}}."""
    euler = quat_to_euler_xyz_deg(quats).cpu().numpy().round(4)
    quats = quats.cpu().numpy().round(6)
    return [{joint: {"quat": q[j], "euler_xyz_deg": e[j]} for j, joint in enumerate(joints)}
            for q, e in zip(quats, euler, strict=True)]


def measurement_dicts(measurements: dict[str, torch.Tensor]) -> list[dict]:
    columns = {k: v.cpu().numpy().round(4).tolist() for k, v in measurements.items()}
    count = len(next(iter(columns.values())))
    return [{k: values[i] for k, values in columns.items()} for i in range(count)]


def samples_document(model_id: str, seeds: list[int | None], latents: dict[str, torch.Tensor],
                     vertices: torch.Tensor | None = None, poses: list[dict] | None = None,
                     measurements: list[dict] | None = None, extra: dict | None = None) -> bytes:
    latent_arrays = {k: v.cpu().numpy().astype(np.float32) for k, v in latents.items()}
    vertex_arrays = None if vertices is None else vertices.cpu().numpy().astype(np.float32)
    samples = []
    for i, seed in enumerate(seeds):
        sample = {"seed": seed, "latent": {k: v[i] for k, v in latent_arrays.items()}}
        if vertex_arrays is not None:
            sample["vertices"] = vertex_arrays[i]
        if poses is not None:
            sample["pose"] = poses[i]
        if measurements is not None:
            sample["measurements"] = measurements[i]
        samples.append(sample)
    return orjson.dumps({"model": model_id, "samples": samples, **(extra or {})},
                        option=JSON_OPTIONS)


GLB_TYPE, JSON_TYPE = "model/gltf-binary", "application/json"
VRM_TYPE = "model/vrm"  # not registered; what VRM tools send (a VRM is a GLB)

