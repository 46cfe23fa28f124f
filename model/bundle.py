"""The checkpoint bundle: a directory with manifest.json, weights.safetensors, assets.safetensors.

Written atomically (`model.io.atomic_directory`): into a temporary sibling, fsynced, then renamed
into place or exchanged with the old directory in one step (renameat2 RENAME_EXCHANGE), so that a
reader or a killed writer always finds one whole bundle at the path. Loading needs only torch, numpy
and safetensors. It checks every file's sha256 against the manifest (and the bundle id against the
files), every tensor's name, shape and dtype, and the assets the code indexes with (face, skin and
regressor indices in range, finite floats, bones ordered parents first); any problem is a
BundleError whose one-line message names the file and the problem.
"""

import hashlib
import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as dump_safetensors

from model.io import TEMP_MARK, atomic_directory, atomic_write
from model.networks import DSPP, ModelConfig
from model.rig import CANONICAL_JOINTS, Rig
from model.skinning import refit_influences

FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)  # format 1: no file hashes; its id is checked against the weights
MANIFEST, WEIGHTS, ASSETS = "manifest.json", "weights.safetensors", "assets.safetensors"



class BundleError(ValueError):
    """`str()` names the full path (for logs and the CLI); `public` names only the file inside
    the bundle and leaves library details out (for HTTP answers)."""

    def __init__(self, path: Path, problem: str, detail: str | None = None):
        self.path, self.problem = Path(path), problem
        self.public = f"{self.path.name}: {problem}"
        super().__init__(f"{path}: {problem}" + (f" ({detail})" if detail else ""))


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


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def bundle_id_of(files: dict[str, dict]) -> str:
    """The id of a format-2 bundle: a digest of the weights' and the assets' file hashes, so that
    two bundles with the same id serve the same bytes."""
    digest = hashlib.sha256()
    for name in (WEIGHTS, ASSETS):
        digest.update(f"{name}:{files[name]['sha256']}\n".encode())
    return f"dspp-{digest.hexdigest()[:12]}"


def legacy_bundle_id(weights: dict[str, torch.Tensor]) -> str:
    """The id of a format-1 bundle: a digest of the weight tensors' names and bytes."""
    digest = hashlib.sha256()
    for name in sorted(weights):
        digest.update(name.encode())
        digest.update(weights[name].cpu().contiguous().numpy().tobytes())
    return f"dspp-{digest.hexdigest()[:12]}"


def manifest_digest(manifest: dict) -> str:
    """sha256 of the manifest's canonical JSON without its own digest field."""
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return _sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode())


# --- writing ---------------------------------------------------------------------------------

def _write_file(path: Path, data: bytes) -> None:
    """One file of a bundle being written; `atomic_directory` fsyncs it before the swap."""
    path.write_bytes(data)


def save_bundle(out: Path, model: DSPP, assets: dict[str, torch.Tensor], bone_names: list[str],
                info: dict) -> dict:
    """Write the bundle directory atomically; `info` (training config, data fingerprints,
    metrics, ...) goes into the manifest. Returns the manifest."""
    weights = {name: t.detach().cpu().contiguous() for name, t in model.state_dict().items()}
    assets = {name: t.detach().cpu().contiguous() for name, t in assets.items()}
    blobs = {WEIGHTS: dump_safetensors(weights), ASSETS: dump_safetensors(assets)}
    for extra in info.get("attachments", []):
        blobs[Path(extra).name] = Path(extra).read_bytes()
    files = {name: {"sha256": _sha256(data), "bytes": len(data)} for name, data in blobs.items()}
    config = model.config
    manifest = {
        "format_version": FORMAT_VERSION,
        "bundle_id": bundle_id_of(files),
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
        "files": files,
        **info,
    }
    manifest["manifest_sha256"] = manifest_digest(manifest)
    with atomic_directory(out) as tmp:
        for name, data in blobs.items():
            _write_file(tmp / name, data)
        _write_file(tmp / MANIFEST, (json.dumps(manifest, indent=2, sort_keys=True) + "\n")
                    .encode())
    return manifest


# --- reading ---------------------------------------------------------------------------------

@dataclass
class Bundle:
    path: Path
    manifest: dict
    model: DSPP
    assets: dict[str, torch.Tensor]
    integrity: dict = field(default_factory=dict)  # what load_bundle verified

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


def _read_tensors(path: Path, expected: dict, sha256: str | None) -> dict[str, torch.Tensor]:
    """The file's tensors (CPU), checked against the manifest's names, shapes and dtypes, and
    its bytes against the manifest's sha256 when there is one."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise BundleError(path, "file missing") from None
    except OSError as error:
        raise BundleError(path, "cannot be read", error.strerror) from None
    try:
        tensors = load_safetensors(data)
    except (SafetensorError, ValueError, RuntimeError) as error:
        raise BundleError(path, "unreadable, truncated or corrupt",
                          str(error).splitlines()[0] if str(error) else None) from None
    missing = sorted(set(expected) - set(tensors))
    if missing:
        raise BundleError(path, f"missing tensor {missing[0]!r}"
                          + (f" and {len(missing) - 1} more" if len(missing) > 1 else ""))
    unexpected = sorted(set(tensors) - set(expected))
    if unexpected:
        raise BundleError(path, f"tensor {unexpected[0]!r} is not in the manifest")
    for name, spec in expected.items():
        tensor = tensors[name]
        if list(tensor.shape) != spec["shape"]:
            raise BundleError(path, f"tensor {name!r} has shape {list(tensor.shape)}, the "
                              f"manifest says {spec['shape']}")
        dtype = str(tensor.dtype).removeprefix("torch.")
        if dtype != spec["dtype"]:
            raise BundleError(path, f"tensor {name!r} has dtype {dtype}, the manifest says "
                              f"{spec['dtype']}")
    if sha256 is not None and _sha256(data) != sha256:
        raise BundleError(path, "sha256 differs from the manifest (the file was changed or "
                          "corrupted)")
    return tensors


def _read_manifest(path: Path) -> dict:
    manifest_path = path / MANIFEST
    try:
        manifest = json.loads(manifest_path.read_bytes())
    except FileNotFoundError:
        raise BundleError(manifest_path, "file missing (is this directory a bundle?)") from None
    except OSError as error:
        raise BundleError(manifest_path, "cannot be read", error.strerror) from None
    except ValueError as error:
        raise BundleError(manifest_path, "not valid JSON", str(error)) from None
    if not isinstance(manifest, dict):
        raise BundleError(manifest_path, "not a manifest (not a JSON object)")
    version = manifest.get("format_version")
    if version not in READABLE_VERSIONS:
        raise BundleError(manifest_path, f"format version {version!r}, this code reads "
                          f"{', '.join(map(str, READABLE_VERSIONS))}")
    if version >= 2 and manifest.get("manifest_sha256") != manifest_digest(manifest):
        raise BundleError(manifest_path, "sha256 differs from the one it records (the file was "
                          "changed or corrupted)")
    return manifest


def _field(manifest_path: Path, manifest: dict, *keys: str, kind: type = object):
    value = manifest
    for key in keys:
        if not isinstance(value, dict) or key not in value:
            raise BundleError(manifest_path, f"not a valid manifest (no {'.'.join(keys)!r})")
        value = value[key]
    if not isinstance(value, kind):
        raise BundleError(manifest_path, f"not a valid manifest ({'.'.join(keys)!r} is not a "
                          f"{kind.__name__})")
    return value


def _files(manifest_path: Path, manifest: dict) -> dict[str, dict]:
    """The manifest's {file name: {"sha256", "bytes"}}: plain names inside the bundle only."""
    files = _field(manifest_path, manifest, "files", kind=dict)
    for name, spec in files.items():
        if Path(name).name != name or name in ("", ".", "..", MANIFEST):
            raise BundleError(manifest_path, f"not a valid manifest (file name {name!r})")
        if not isinstance(spec, dict) or not isinstance(spec.get("sha256"), str):
            raise BundleError(manifest_path, f"not a valid manifest (no sha256 for {name})")
    return files


def _check_assets(path: Path, assets: dict[str, torch.Tensor], manifest: dict) -> None:
    """The assets the code indexes with: a bad index would be an IndexError (or a wrong body)
    at the first request instead of a refusal at load."""
    counts = manifest["counts"]
    vertices, faces, bones = counts["vertices"], counts["faces"], counts["bones"]

    def need(name: str, shape: tuple, dtype: torch.dtype, low=None, high=None) -> torch.Tensor:
        if name not in assets:
            raise BundleError(path, f"tensor {name!r} is missing (the service needs it)")
        tensor = assets[name]
        if tensor.dtype != dtype or tensor.dim() != len(shape) or any(
                want is not None and got != want
                for got, want in zip(tensor.shape, shape, strict=True)):
            raise BundleError(path, f"tensor {name!r} is {str(tensor.dtype)[6:]} "
                              f"{list(tensor.shape)}, the code needs {str(dtype)[6:]} "
                              f"{['*' if s is None else s for s in shape]}")
        if dtype.is_floating_point and not bool(torch.isfinite(tensor).all()):
            raise BundleError(path, f"tensor {name!r} has NaN or infinite values")
        if low is not None and tensor.numel() and not (
                int(tensor.min()) >= low and int(tensor.max()) < high):
            raise BundleError(path, f"tensor {name!r} has indices outside [{low}, {high})")
        return tensor

    need("faces", (faces, 3), torch.int32, 0, vertices)
    uvs = need("uvs", (None, 2), torch.float32)
    need("face_uvs", (faces, 3), torch.int32, 0, max(len(uvs), 1))
    need("skin_indices", (vertices, None), torch.int32, 0, bones)
    need("skin_weights", (vertices, assets["skin_indices"].shape[1]), torch.float32)
    parents = need("bone_parents", (bones,), torch.int32, -1, bones)
    if bool((parents >= torch.arange(bones, dtype=parents.dtype)).any()):
        raise BundleError(path, "tensor 'bone_parents' does not list parents before children")
    need("template_bone_heads", (bones, 3), torch.float32)
    need("waist_loop", (None,), torch.int32, 0, vertices)
    need("regressor_indices", (bones, None), torch.int32, 0, vertices)
    need("regressor_weights", tuple(assets["regressor_indices"].shape), torch.float32)
    if "pose_limits" in assets:  # optional: bundles from before the plausibility check lack it
        need("pose_limits", (2, len(manifest["joints"]), 3), torch.float32)
    if "shape_noise_scale" in assets:  # optional: older bundles sample with the raw noise
        need("shape_noise_scale", (1,), torch.float32)
        scale = float(assets["shape_noise_scale"][0])
        if not 0.5 <= scale <= 2.0:
            raise BundleError(path, f"shape_noise_scale {scale:g} is outside 0.5-2")


def _check_file(file: Path, sha256: str | None) -> None:
    try:
        digest = _sha256(file.read_bytes())
    except FileNotFoundError:
        raise BundleError(file, "file missing") from None
    except OSError as error:
        raise BundleError(file, "cannot be read", error.strerror) from None
    if digest != sha256:
        raise BundleError(file, "sha256 differs from the manifest (the file was changed or "
                          "corrupted)")


def verify_bundle(path: Path) -> dict:
    """Check the manifest and every file's sha256 without building the networks (the start-up
    check of `python -m service`); returns the manifest."""
    path = Path(path)
    manifest = _read_manifest(path)
    if manifest["format_version"] >= 2:
        for name, spec in _files(path / MANIFEST, manifest).items():
            _check_file(path / name, spec["sha256"])
    return manifest


def load_bundle(path: Path, device: str | torch.device = "cpu") -> Bundle:
    path = Path(path)
    manifest_path = path / MANIFEST
    manifest = _read_manifest(path)
    version = manifest["format_version"]
    specs = _field(manifest_path, manifest, "tensors", kind=dict)
    model_fields = _field(manifest_path, manifest, "model", kind=dict)
    counts = _field(manifest_path, manifest, "counts", kind=dict)
    bone_names = _field(manifest_path, manifest, "bone_names", kind=list)
    _field(manifest_path, manifest, "bundle_id", kind=str)
    for keys, kind in ((("counts", "vertices"), int), (("counts", "faces"), int),
                       (("counts", "bones"), int), (("latent", "shape"), int),
                       (("latent", "pose"), int), (("joints",), list)):
        _field(manifest_path, manifest, *keys, kind=kind)
    for key in ("created", "git_commit"):
        if key in manifest:
            _field(manifest_path, manifest, key, kind=str)
    for key in ("training", "data", "metrics"):
        if key in manifest:
            _field(manifest_path, manifest, key, kind=dict)
    if not all(isinstance(name, str) for name in bone_names + manifest["joints"]):
        raise BundleError(manifest_path, "not a valid manifest (bone or joint names)")
    files = _files(manifest_path, manifest) if version >= 2 else {}
    for name, tensors in ((WEIGHTS, _field(manifest_path, specs, WEIGHTS, kind=dict)),
                          (ASSETS, _field(manifest_path, specs, ASSETS, kind=dict))):
        for tensor, spec in tensors.items():
            if not (isinstance(spec, dict) and isinstance(spec.get("dtype"), str)
                    and isinstance(spec.get("shape"), list)):
                raise BundleError(manifest_path, f"not a valid manifest (the spec of {name} "
                                  f"tensor {tensor!r})")
    try:
        config = ModelConfig.from_dict(model_fields)
    except TypeError as error:
        raise BundleError(manifest_path, "not a valid manifest (unknown model settings)",
                          str(error)) from None
    if counts["bones"] != len(bone_names) or counts["vertices"] != config.vertex_count:
        raise BundleError(manifest_path, "counts disagree with the bone names or the model")
    missing_joints = [j for j in CANONICAL_JOINTS if j not in bone_names]
    if missing_joints or config.joint_count != len(CANONICAL_JOINTS):
        raise BundleError(manifest_path, "the rig lacks the canonical joints this code poses "
                          f"({', '.join(missing_joints) or 'joint count'})")

    def sha(name: str) -> str | None:
        if version < 2:
            return None
        if name not in files:
            raise BundleError(manifest_path, f"no sha256 recorded for {name}")
        return files[name]["sha256"]

    weights = _read_tensors(path / WEIGHTS, _field(manifest_path, specs, WEIGHTS, kind=dict),
                            sha(WEIGHTS))
    assets = _read_tensors(path / ASSETS, _field(manifest_path, specs, ASSETS, kind=dict),
                           sha(ASSETS))
    if version >= 2:
        for name in sorted(set(files) - {WEIGHTS, ASSETS}):  # attachments: logs and plots
            _check_file(path / name, files[name]["sha256"])
        expected_id = bundle_id_of(files)
        method = "sha256 of every file; bundle id recomputed from them"
    else:
        expected_id = legacy_bundle_id(weights)
        method = ("format 1 (no file hashes): bundle id recomputed from the weights; assets "
                  "checked for range and finiteness only")
    if manifest["bundle_id"] != expected_id:
        raise BundleError(path / WEIGHTS if version < 2 else manifest_path,
                          f"the bundle id {manifest['bundle_id']} does not match the files' "
                          f"content ({expected_id}): changed or corrupted")
    for name, tensor in weights.items():
        if tensor.dtype.is_floating_point and not bool(torch.isfinite(tensor).all()):
            raise BundleError(path / WEIGHTS, f"tensor {name!r} has NaN or infinite values")
    _check_assets(path / ASSETS, assets, manifest)
    try:
        model = DSPP(config)
    except (TypeError, ValueError, RuntimeError) as error:
        raise BundleError(manifest_path, "the model settings do not build the networks",
                          str(error).splitlines()[0] if str(error) else None) from None
    try:
        model.load_state_dict(weights, strict=True)
    except RuntimeError as error:
        raise BundleError(path / WEIGHTS, "weights do not fit the networks",
                          str(error).splitlines()[0]) from None
    if "shape_noise_scale" in assets:  # an asset, so that the bundle id covers it
        model.shape_gen.noise_scale = float(assets["shape_noise_scale"][0])
    assets = {name: t.to(device) for name, t in assets.items()}
    integrity = {"passed": True, "format_version": version, "method": method,
                 "files": {name: spec["sha256"] for name, spec in sorted(files.items())}}
    return Bundle(path, manifest, model.to(device).eval(), assets, integrity)


def upgrade_to_format_2(path: Path) -> dict:
    """Record a sha256 per file in a format-1 bundle's manifest (rewriting only the manifest,
    atomically), after checking the bundle as format 1 (its id against its weights). The id then
    follows the format-2 rule; the old one is kept as `previous_bundle_id`. Returns the manifest."""
    path = Path(path)
    bundle = load_bundle(path)
    manifest = dict(bundle.manifest)
    if manifest["format_version"] != 1:
        raise BundleError(path / MANIFEST, f"format version {manifest['format_version']}: "
                          "nothing to upgrade")
    files = {file.name: {"sha256": _sha256(data), "bytes": len(data)}
             for file in sorted(path.iterdir())
             if file.is_file() and file.name != MANIFEST and not file.name.startswith(".")
             for data in [file.read_bytes()]}
    manifest.update(format_version=FORMAT_VERSION, files=files, bundle_id=bundle_id_of(files),
                    previous_bundle_id=manifest["bundle_id"])
    manifest.pop("manifest_sha256", None)
    manifest["manifest_sha256"] = manifest_digest(manifest)
    text = (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode()
    atomic_write(path / MANIFEST, lambda handle: handle.write(text),
                 temporary=path / f".{MANIFEST}{TEMP_MARK}")
    load_bundle(path)  # and it reads back as format 2
    return manifest


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m model.bundle", description="Check a "
                                     "bundle, or upgrade a format-1 manifest to format 2.")
    parser.add_argument("command", choices=["check", "upgrade"])
    parser.add_argument("bundle", type=Path)
    args = parser.parse_args(argv)
    try:
        if args.command == "upgrade":
            manifest = upgrade_to_format_2(args.bundle)
            print(f"{args.bundle}: format 2, bundle id {manifest['bundle_id']} (was "
                  f"{manifest['previous_bundle_id']})")
        else:
            bundle = load_bundle(args.bundle)
            print(f"{args.bundle}: {bundle.bundle_id}, {bundle.integrity['method']}")
        return 0
    except BundleError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
