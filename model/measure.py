"""Body measurements from vertices alone, as anny's Anthropometry computes them."""

import torch

BODY_DENSITY_KG_M3 = 980.0


def height_m(vertices: torch.Tensor) -> torch.Tensor:
    return vertices[..., 2].amax(-1) - vertices[..., 2].amin(-1)


def waist_m(vertices: torch.Tensor, waist_loop: torch.Tensor) -> torch.Tensor:
    """Length of the closed waist vertex loop of the template."""
    loop = vertices[..., waist_loop, :]
    return (loop - loop.roll(1, dims=-2)).norm(dim=-1).sum(-1)


def volume_m3(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Enclosed volume: the sum of the signed tetrahedra (origin, face) of the closed mesh.

    Written per coordinate, as (B, F) planes, which is twice as fast as stacked cross products.
    """
    x, y, z = vertices.unbind(-1)
    (x0, x1, x2), (y0, y1, y2), (z0, z1, z2) = ([c[..., faces[:, i]] for i in range(3)]
                                                for c in (x, y, z))
    det = x0 * (y1 * z2 - z1 * y2) + y0 * (z1 * x2 - x1 * z2) + z0 * (x1 * y2 - y1 * x2)
    return det.sum(-1).abs() / 6.0


def measurements(vertices: torch.Tensor, faces: torch.Tensor, waist_loop: torch.Tensor) -> dict:
    """Height, waist circumference (m) and mass (kg) of rest-pose (B, V, 3) bodies in metres."""
    return {
        "height_m": height_m(vertices),
        "waist_m": waist_m(vertices, waist_loop),
        "mass_kg": volume_m3(vertices, faces) * BODY_DENSITY_KG_M3,
    }
