"""Body measurements from vertices alone, as anny's Anthropometry computes them."""

import numpy as np
import torch

from model import bulk, kernels

BODY_DENSITY_KG_M3 = 980.0


def height_m(vertices: torch.Tensor) -> torch.Tensor:
    heights = vertices[..., 2].contiguous()  # reducing the strided column took 6x longer
    return heights.amax(-1) - heights.amin(-1)


def waist_m(vertices: torch.Tensor, waist_loop: torch.Tensor) -> torch.Tensor:
    """Length of the closed waist vertex loop of the template."""
    loop = vertices[..., waist_loop, :]
    return (loop - loop.roll(1, dims=-2)).norm(dim=-1).sum(-1)


def volume_m3(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Enclosed volume of closed (..., V, 3) meshes: the signed tetrahedra (origin, face)
    summed in float64, body by body (`model.kernels.enclosed_volume`), so a body has the bits
    it has alone; a bulk batch is split over the cores (`model.bulk`)."""
    batch, count = vertices.shape[:-2], vertices.shape[-2]
    flat = vertices.detach().reshape(-1, count, 3).to("cpu", torch.float32).contiguous().numpy()
    faces = np.ascontiguousarray(faces.cpu().numpy(), dtype=np.int32)
    out = np.empty(len(flat))
    bulk.run(lambda start, stop: kernels.enclosed_volume(flat[start:stop], faces,
                                                         out[start:stop]), len(flat))
    return torch.from_numpy(out).to(vertices.device, torch.float32).view(batch)


def differentiable_measures(vertices: torch.Tensor, faces: torch.Tensor,
                            waist_loop: torch.Tensor) -> torch.Tensor:
    """(B, 3) height (m), mass (kg) and waist (m) of (B, V, 3) bodies, in torch ops that carry
    gradients (training's measured-condition loss); the same quantities as `BodyMeasure`."""
    # The signed tetrahedra (origin, face), from each coordinate's (B, V) plane: gathering
    # (B, F, 3, 3) corners and their cross products cost 3x more, forward and backward.
    x, y, z = (vertices[..., i].contiguous() for i in range(3))
    (x0, x1, x2), (y0, y1, y2), (z0, z1, z2) = (
        [plane.index_select(1, faces[:, corner]) for corner in range(3)] for plane in (x, y, z))
    signed = (x0 * (y1 * z2 - z1 * y2) + y0 * (z1 * x2 - x1 * z2)
              + z0 * (x1 * y2 - y1 * x2)).sum(1) / 6.0
    return torch.stack([height_m(vertices), signed * BODY_DENSITY_KG_M3,
                        waist_m(vertices, waist_loop)], dim=1)


class BodyMeasure:
    """Height, waist circumference (m) and mass (kg) of rest-pose (B, V, 3) bodies in metres,
    for one template: its face index is laid out once."""

    def __init__(self, faces: torch.Tensor, waist_loop: torch.Tensor):
        self.faces = faces.cpu().int()
        self.waist_loop = waist_loop.long()

    def __call__(self, vertices: torch.Tensor) -> dict:
        return {
            "height_m": height_m(vertices),
            "waist_m": waist_m(vertices, self.waist_loop),
            "mass_kg": volume_m3(vertices, self.faces) * BODY_DENSITY_KG_M3,
        }


def measurements(vertices: torch.Tensor, faces: torch.Tensor, waist_loop: torch.Tensor) -> dict:
    """Height, waist circumference (m) and mass (kg) of rest-pose (B, V, 3) bodies in metres."""
    return BodyMeasure(faces, waist_loop)(vertices)
