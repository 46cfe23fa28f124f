"""The checkpoint bundle: a directory with manifest.json, weights.safetensors, assets.safetensors.

Written atomically (a temporary sibling, fsync, rename). Loading needs only torch, numpy and
safetensors, and checks every tensor's name, shape and dtype against the manifest; any problem is
a BundleError whose one-line message names the file and the problem.
"""

import hashlib
import json
import subprocess
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from model.data.io import atomic_directory, write_json
from model.networks import DSPP, ModelConfig
from model.rig import CANONICAL_JOINTS, Rig
from model.skinning import refit_influences

FORMAT_VERSION = 1
MANIFEST, WEIGHTS, ASSETS = "manifest.json", "weights.safetensors", "assets.safetensors"


class BundleError(ValueError):
    pass


def make_assets(template: dict, regressor: np.ndarray,
                train_poses: np.ndarray | None = None) -> dict[str, torch.Tensor]:
    """The template data a bundle carries; the (J, V) regressor is stored sparse, per bone.

    With `train_poses` (P, C, 4), also the 4-influence skin re-fitted over them
    (`model.skinning.refit_influences`: about 7 s for 2,398 poses, too slow for load time).
    """
    support = max(int((row != 0).sum()) for row in regressor)
    indices = np.zeros((len(regressor), support), dtype=np.int32)
    weights = np.zeros((len(regressor), support), dtype=np.float32)
    for j, row in enumerate(regressor):
        nonzero = np.flatnonzero(row)
        indices[j, :len(nonzero)] = nonzero
        weights[j, :len(nonzero)] = row[nonzero]
    arrays = {
        "faces": template["faces"].astype(np.int32),
        "uvs": template["uvs"].astype(np.float32),
        "face_uvs": template["face_uvs"].astype(np.int32),
        "skin_indices": template["skin_indices"].astype(np.int32),
        "skin_weights": template["skin_weights"].astype(np.float32),
        "bone_parents": template["bone_parents"].astype(np.int32),
        "template_bone_heads": template["template_bone_heads"].astype(np.float32),
        "waist_loop": template["waist_loop"].astype(np.int32),
        "regressor_indices": indices,
        "regressor_weights": weights,
    }
    if train_poses is not None:
        bones, fitted = refit_influences(
            template["template_vertices"], template["template_bone_heads"],
            [str(n) for n in template["bone_names"]], template["bone_parents"],
            template["skin_indices"], template["skin_weights"], np.asarray(train_poses))
        arrays["skin4_indices"] = bones.astype(np.int32)
        arrays["skin4_weights"] = fitted.astype(np.float32)
    return {name: torch.from_numpy(np.ascontiguousarray(a)) for name, a in arrays.items()}


def _tensor_specs(tensors: dict[str, torch.Tensor]) -> dict:
    return {name: {"shape": list(t.shape), "dtype": str(t.dtype).removeprefix("torch.")}
            for name, t in sorted(tensors.items())}


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def save_bundle(out: Path, model: DSPP, assets: dict[str, torch.Tensor], bone_names: list[str],
                info: dict) -> dict:
    """Write the bundle directory atomically; `info` (training config, data fingerprints,
    metrics, ...) goes into the manifest. Returns the manifest."""
    weights = {name: t.detach().cpu().contiguous() for name, t in model.state_dict().items()}
    digest = hashlib.sha256()
    for name in sorted(weights):
        digest.update(name.encode())
        digest.update(weights[name].numpy().tobytes())
    config = model.config
    manifest = {
        "format_version": FORMAT_VERSION,
        "bundle_id": f"dspp-{digest.hexdigest()[:12]}",
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "git_commit": _git_commit(),
        "model": config.to_dict(),
        "latent": {"shape": config.shape_latent, "pose": config.pose_latent,
                   "shape_noise": config.shape_noise, "pose_noise": config.pose_noise},
        "counts": {"vertices": config.vertex_count, "faces": int(assets["faces"].shape[0]),
                   "bones": len(bone_names)},
        "joints": CANONICAL_JOINTS,
        "bone_names": list(bone_names),
        "tensors": {WEIGHTS: _tensor_specs(weights), ASSETS: _tensor_specs(assets)},
        **info,
    }
    with atomic_directory(out) as tmp:
        save_file(weights, str(tmp / WEIGHTS))
        save_file({k: v.contiguous() for k, v in assets.items()}, str(tmp / ASSETS))
        write_json(tmp / MANIFEST, manifest)
        for extra in info.get("attachments", []):
            (tmp / Path(extra).name).write_bytes(Path(extra).read_bytes())
    return manifest


@dataclass
class Bundle:
    path: Path
    manifest: dict
    model: DSPP
    assets: dict[str, torch.Tensor]

    @property
    def bundle_id(self) -> str:
        return self.manifest["bundle_id"]

    def rig(self) -> Rig:
        return Rig.from_assets(self.assets, self.manifest["bone_names"])

    @cached_property
    def regressor(self) -> torch.Tensor:
        """The (J, V) vertex -> bone-head regressor, dense: stored sparse, but one matrix
        product is twice as fast as gathering its (J, 512) support per body."""
        index = self.assets["regressor_indices"].long()
        weights = self.assets["regressor_weights"]
        dense = torch.zeros(index.shape[0], self.manifest["counts"]["vertices"],
                            dtype=weights.dtype, device=weights.device)
        return dense.scatter_add_(1, index, weights)

    def regress_bone_heads(self, vertices: torch.Tensor) -> torch.Tensor:
        """(B, V, 3) rest vertices -> (B, J, 3) rest bone heads."""
        return self.regressor.to(vertices) @ vertices


def _read_tensors(path: Path, expected: dict, device) -> dict[str, torch.Tensor]:
    if not path.exists():
        raise BundleError(f"{path}: file missing")
    try:
        with safe_open(str(path), framework="pt", device=str(device)) as handle:
            names = set(handle.keys())
            missing = sorted(set(expected) - names)
            if missing:
                raise BundleError(f"{path}: missing tensor {missing[0]!r}"
                                  + (f" and {len(missing) - 1} more" if len(missing) > 1 else ""))
            unexpected = sorted(names - set(expected))
            if unexpected:
                raise BundleError(f"{path}: tensor {unexpected[0]!r} is not in the manifest")
            tensors = {name: handle.get_tensor(name) for name in expected}
    except (SafetensorError, OSError, RuntimeError) as error:
        raise BundleError(f"{path}: unreadable, truncated or corrupt ({error})") from None
    for name, spec in expected.items():
        tensor = tensors[name]
        if list(tensor.shape) != spec["shape"]:
            raise BundleError(f"{path}: tensor {name!r} has shape {list(tensor.shape)}, "
                              f"the manifest says {spec['shape']}")
        dtype = str(tensor.dtype).removeprefix("torch.")
        if dtype != spec["dtype"]:
            raise BundleError(f"{path}: tensor {name!r} has dtype {dtype}, the manifest says "
                              f"{spec['dtype']}")
    return tensors


def load_bundle(path: Path, device: str | torch.device = "cpu") -> Bundle:
    path = Path(path)
    manifest_path = path / MANIFEST
    if not manifest_path.exists():
        raise BundleError(f"{manifest_path}: file missing (is {path} a bundle?)")
    try:
        manifest = json.loads(manifest_path.read_text())
        specs = manifest["tensors"]
        config = ModelConfig.from_dict(manifest["model"])
    except (ValueError, KeyError, TypeError) as error:
        raise BundleError(f"{manifest_path}: not a valid manifest ({error})") from None
    if manifest.get("format_version") != FORMAT_VERSION:
        raise BundleError(f"{manifest_path}: format version {manifest.get('format_version')}, "
                          f"this code reads {FORMAT_VERSION}")
    weights = _read_tensors(path / WEIGHTS, specs[WEIGHTS], device)
    assets = _read_tensors(path / ASSETS, specs[ASSETS], device)
    model = DSPP(config)
    try:
        model.load_state_dict(weights, strict=True)
    except RuntimeError as error:
        first = str(error).splitlines()[0]
        raise BundleError(f"{path / WEIGHTS}: weights do not fit the networks ({first})") from None
    return Bundle(path, manifest, model.to(device).eval(), assets)
