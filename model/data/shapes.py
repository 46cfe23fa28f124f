"""Body shapes drawn from anny: phenotypes from its WHO-calibrated distribution, ethnicity blend,
cup size, firmness and small local changes, in the rest pose, in metres."""

import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.data.io import split_indices
from model.io import atomic_directory, fingerprint, write_json
from model.measure import measurements
from model.rig import fit_joint_regressor

ADULT_AGES = (18.0, 80.0)
ALL_AGES = (2.0, 80.0)
LOCAL_CHANGE_SIGMA = 0.15


def load_anny():
    """The anny model of this project: default topology and rig, every phenotype, local changes."""
    import anny

    return anny.Anny(local_changes="default", phenotypes="all").float().eval()


def template_assets(model) -> dict[str, np.ndarray]:
    """Everything about the template that a bundle needs, as numpy arrays."""
    from anny import Anthropometry

    def numpy(tensor):
        return tensor.detach().cpu().numpy()

    return {
        "faces": numpy(model.get_triangular_faces()).astype(np.int32),
        "uvs": numpy(model.texture_coordinates).astype(np.float32),
        "face_uvs": numpy(model.face_texture_coordinate_indices).astype(np.int32),
        "template_vertices": numpy(model.template_vertices).astype(np.float32),
        "template_bone_heads": numpy(model.template_bone_heads).astype(np.float32),
        "skin_indices": numpy(model.vertex_bone_indices).astype(np.int32),
        "skin_weights": numpy(model.vertex_bone_weights).astype(np.float32),
        "bone_names": np.array(model.bone_labels),
        "bone_parents": np.array(model.bone_parents, dtype=np.int32),
        "waist_loop": np.array(Anthropometry(model).waist_vertex_indices, dtype=np.int32),
    }


class ShapeSampler:
    """Draws anny parameters and builds the rest bodies they produce, in batches."""

    def __init__(self, model, children: bool = False, symmetric: bool = True,
                 ages: tuple[float, float] | None = None):
        """Ages drawn uniformly from `ages` (years), else 2-80 with `children`, else 18-80."""
        from anny.shape_distribution import SimpleShapeDistribution

        self.model = model
        low, high = ages or (ALL_AGES if children else ADULT_AGES)
        ages = torch.distributions.Uniform(torch.tensor(low), torch.tensor(high))
        self.distribution = SimpleShapeDistribution(model, morphological_age_distribution=ages)
        self.phenotype_labels = list(model.phenotype_labels)
        self.local_change_labels = list(model.local_change_labels)
        # Right-side local changes copy their left twin unless asymmetry is asked for.
        labels = self.local_change_labels
        self.mirror_source = np.arange(len(labels))
        if symmetric:
            for i, label in enumerate(labels):
                if label.startswith("r-") and "l-" + label[2:] in labels:
                    self.mirror_source[i] = labels.index("l-" + label[2:])

    def morphological_age(self, phenotypes: torch.Tensor) -> torch.Tensor:
        """(B,) the years that anny's calibration maps each body's age parameter to."""
        age = phenotypes[:, self.phenotype_labels.index("age")]
        return self.distribution.morphological_age_mapping.anny_to_morphological_age(age).float()

    def sample_parameters(self, count: int):
        _, kwargs = self.distribution.sample(count)
        phenotypes = torch.stack([kwargs[label] for label in self.phenotype_labels], dim=1)
        local = torch.randn(count, len(self.local_change_labels)) * LOCAL_CHANGE_SIGMA
        local = local.clamp(-3 * LOCAL_CHANGE_SIGMA, 3 * LOCAL_CHANGE_SIGMA)
        local = local[:, torch.from_numpy(self.mirror_source)]
        return phenotypes.float(), local.float()

    @torch.no_grad()
    def bodies(self, phenotypes: torch.Tensor, local: torch.Tensor):
        """Rest vertices (B, V, 3) and rest bone heads (B, J, 3) of the given parameters."""
        from anny.skinning import skinning

        model = self.model
        facial = torch.zeros(len(phenotypes), 0)
        coeffs = model._get_phenotype_blendshape_coefficients(phenotypes, local, facial)
        vertices = model.get_rest_vertices(coeffs)
        heads = skinning.apply_linear_blendshape(
            model.template_bone_heads, model.bone_heads_blendshapes, coeffs)
        return vertices, heads


def build_shapes(count: int, seed: int, out: Path, children: bool = False,
                 symmetric: bool = True, batch_size: int = 256, model=None) -> dict:
    """Draw `count` bodies and write the shape data set to `out` (atomically). Returns its meta."""
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    started = time.time()
    model = model if model is not None else load_anny()
    torch.manual_seed(seed)
    sampler = ShapeSampler(model, children=children, symmetric=symmetric)
    assets = template_assets(model)
    faces = torch.from_numpy(assets["faces"]).long()
    waist = torch.from_numpy(assets["waist_loop"]).long()
    vertex_count, bone_count = assets["template_vertices"].shape[0], len(assets["bone_names"])

    with atomic_directory(out) as tmp:
        vertices_file = np.lib.format.open_memmap(
            tmp / "vertices.npy", mode="w+", dtype=np.float32, shape=(count, vertex_count, 3))
        heads_all = np.zeros((count, bone_count, 3), dtype=np.float32)
        params = {"phenotypes": [], "local_changes": [], "age_years": [], "height_m": [],
                  "waist_m": [], "mass_kg": []}
        generation_started = time.time()
        with tqdm(total=count, desc="shapes", unit="body") as bar:
            for start in range(0, count, batch_size):
                n = min(batch_size, count - start)
                phenotypes, local = sampler.sample_parameters(n)
                vertices, heads = sampler.bodies(phenotypes, local)
                vertices_file[start:start + n] = vertices.numpy()
                heads_all[start:start + n] = heads.numpy()
                params["phenotypes"].append(phenotypes.numpy())
                params["local_changes"].append(local.numpy())
                params["age_years"].append(sampler.morphological_age(phenotypes).numpy())
                for key, value in measurements(vertices, faces, waist).items():
                    params[key].append(value.numpy())
                bar.update(n)
        generation_seconds = time.time() - generation_started
        vertices_file.flush()
        params = {key: np.concatenate(value) for key, value in params.items()}
        splits = split_indices(count, seed)
        np.save(tmp / "bone_heads.npy", heads_all)
        regressor, regressor_mm = fit_regressor(vertices_file, heads_all, assets, splits)
        np.save(tmp / "regressor.npy", regressor)
        np.savez(tmp / "shapes.npz", **params, **splits,
                 phenotype_labels=np.array(sampler.phenotype_labels),
                 local_change_labels=np.array(sampler.local_change_labels))
        np.savez(tmp / "template.npz", **assets)
        meta = {
            "kind": "shapes",
            "count": count,
            "seed": seed,
            "children": children,
            "symmetric": symmetric,
            "vertex_count": vertex_count,
            "face_count": int(assets["faces"].shape[0]),
            "bone_count": bone_count,
            "splits": {name: len(index) for name, index in splits.items()},
            "fingerprint": fingerprint(vertices_file[: min(count, 64)], params["phenotypes"]),
            "anny_version": _anny_version(),
            "bodies_per_second": round(count / generation_seconds, 1),
            "regressor_error_mm": regressor_mm,
            "seconds": round(time.time() - started, 1),
        }
        del vertices_file
        write_json(tmp / "meta.json", meta)
    return meta


def fit_regressor(vertices, heads, assets, splits, max_bodies: int = 1500):
    """Fit the vertex -> bone-head regressor on training bodies; its errors on the test bodies."""
    weights = np.zeros((vertices.shape[1], heads.shape[1]), dtype=np.float32)
    np.add.at(weights, (np.arange(vertices.shape[1])[:, None], assets["skin_indices"]),
              assets["skin_weights"])
    train = splits["train"][:max_bodies] if len(splits["train"]) else np.arange(len(vertices))
    regressor = fit_joint_regressor(np.asarray(vertices[train]), heads[train], weights,
                                    assets["bone_parents"])
    test = splits["test"] if len(splits["test"]) else train
    predicted = np.einsum("jv,nvc->njc", regressor, np.asarray(vertices[test]))
    error_mm = np.linalg.norm(predicted - heads[test], axis=-1) * 1000.0
    return regressor, {"mean": round(float(error_mm.mean()), 3),
                       "max": round(float(error_mm.max()), 3)}


def _anny_version() -> str:
    import anny

    return anny.__version__


class ShapeData:
    """A built shape data set, memory-mapped."""

    def __init__(self, root: Path):
        root = Path(root)
        if not (root / "meta.json").exists():
            raise FileNotFoundError(f"{root}: not a shape data set (no meta.json); build it with "
                                    f"`python -m model.data shapes --out {root}`")
        self.root = root
        self.meta = json.loads((root / "meta.json").read_text())
        self.vertices = np.load(root / "vertices.npy", mmap_mode="r")
        self.bone_heads = np.load(root / "bone_heads.npy")
        self.params = dict(np.load(root / "shapes.npz"))
        self.template = dict(np.load(root / "template.npz"))

    def split(self, name: str) -> np.ndarray:
        return self.params[name]
