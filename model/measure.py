"""Body measurements from vertices alone, as anny's Anthropometry computes them."""

import torch

BODY_DENSITY_KG_M3 = 980.0


def height_m(vertices: torch.Tensor) -> torch.Tensor:
    return vertices[..., 2].amax(-1) - vertices[..., 2].amin(-1)


def waist_m(vertices: torch.Tensor, waist_loop: torch.Tensor) -> torch.Tensor:
    """Length of the closed waist vertex loop of the template."""
    loop = vertices[..., waist_loop, :]
    return (loop - loop.roll(1, dims=-2)).norm(dim=-1).sum(-1)


def corner_planes(faces: torch.Tensor, vertex_count: int) -> torch.Tensor:
    """(9F,) indices into a body's flattened coordinate planes (all x, then all y, then all z)
    of each face's corners, ordered (coordinate, corner, face): what `volume_m3` gathers."""
    corners = faces.T.reshape(-1)
    offsets = torch.arange(3, device=faces.device)[:, None] * vertex_count
    return (offsets + corners).reshape(-1)


def volume_m3(vertices: torch.Tensor, planes: torch.Tensor) -> torch.Tensor:
    """Enclosed volume: the sum of the signed tetrahedra (origin, face) of the closed mesh.

    `planes` comes from `corner_planes`. One gather along a flat axis (torch's gathers along
    any other axis are many times slower), then the triple products over (B, F) planes.
    """
    batch, count = vertices.shape[:-2], vertices.shape[-2]
    flat = vertices.transpose(-1, -2).reshape(-1, 3 * count)
    if len(flat) > 1:  # body by body: a (B, 9F) int64 index made a batch of 64 cost 3.0 ms a
        # body, a gather of (3V, B) rows 1.4 ms, one body at a time 0.8 ms (and every body
        # has the bits it has alone)
        return torch.stack([volume_m3(body, planes) for body in
                            vertices.reshape(-1, count, 3)]).view(batch)
    p = flat.reshape(-1).index_select(0, planes.reshape(-1)).view(*batch, 3, 3, -1)
    (x0, x1, x2), (y0, y1, y2), (z0, z1, z2) = (c.unbind(-2) for c in p.unbind(-3))
    det = x0 * (y1 * z2 - z1 * y2) + y0 * (z1 * x2 - x1 * z2) + z0 * (x1 * y2 - y1 * x2)
    return det.sum(-1).abs() / 6.0


class BodyMeasure:
    """Height, waist circumference (m) and mass (kg) of rest-pose (B, V, 3) bodies in metres,
    for one template: its face index is laid out once."""

    def __init__(self, faces: torch.Tensor, waist_loop: torch.Tensor, vertex_count: int):
        self.planes = corner_planes(faces.long(), vertex_count)
        self.waist_loop = waist_loop.long()

    def __call__(self, vertices: torch.Tensor) -> dict:
        return {
            "height_m": height_m(vertices),
            "waist_m": waist_m(vertices, self.waist_loop),
            "mass_kg": volume_m3(vertices, self.planes) * BODY_DENSITY_KG_M3,
        }


def measurements(vertices: torch.Tensor, faces: torch.Tensor, waist_loop: torch.Tensor) -> dict:
    """Height, waist circumference (m) and mass (kg) of rest-pose (B, V, 3) bodies in metres."""
    return BodyMeasure(faces, waist_loop, vertices.shape[-2])(vertices)
