"""The Khronos glTF validator (npm package `gltf-validator`) for tests.

It is installed once into `.cache/gltf-validator` of the repository root (gitignored) with npm,
by `./dev.sh test-tools` (or here, on first use);
`validate_glb(data)` runs it with node on GLB bytes and returns its JSON report. When node, npm or
the npm registry is unavailable, tests are skipped, or fail when the `CI` environment variable is
set, so that a CI run never passes without validating.
"""

import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / ".cache" / "gltf-validator"
PACKAGE = "gltf-validator@2.0.0-dev.3.10"  # the latest release is a dev pre-release
SCRIPT = """
const fs = require("fs");
const validator = require(process.argv[2]);
const data = new Uint8Array(fs.readFileSync(process.argv[3]));
validator.validateBytes(data, {maxIssues: 1000, format: "glb"})
    .then((report) => process.stdout.write(JSON.stringify(report)))
    .catch((error) => { console.error(String(error)); process.exit(1); });
"""


def _unavailable(reason: str):
    if os.environ.get("CI"):
        pytest.fail(f"glTF validator unavailable: {reason}")
    pytest.skip(f"glTF validator unavailable: {reason}")


def validator_module() -> Path:
    """The installed package directory, installing it first if needed."""
    module = CACHE / "node_modules" / "gltf-validator"
    if (module / "package.json").exists():
        return module
    if shutil.which("node") is None or shutil.which("npm") is None:
        _unavailable("node or npm is not installed")
    CACHE.mkdir(parents=True, exist_ok=True)
    try:
        result = subprocess.run(["npm", "install", "--prefix", str(CACHE), "--no-audit",
                                 "--no-fund", PACKAGE], check=False, capture_output=True, text=True,
                                timeout=300)
    except subprocess.TimeoutExpired:
        _unavailable("npm install timed out")
    if result.returncode != 0 or not (module / "package.json").exists():
        _unavailable(f"npm install failed: {result.stderr.strip()[-500:]}")
    return module


def validate_glb(data: bytes) -> dict:
    """The validator's report on GLB bytes (`report["issues"]["numErrors"]` etc.)."""
    module = validator_module()
    with tempfile.TemporaryDirectory() as tmp:
        script, asset = Path(tmp) / "validate.js", Path(tmp) / "asset.glb"
        script.write_text(SCRIPT)
        asset.write_bytes(data)
        result = subprocess.run(["node", str(script), str(module), str(asset)],
                                check=False, capture_output=True, text=True, timeout=120)
    if result.returncode != 0:
        raise RuntimeError(f"the glTF validator failed: {result.stderr.strip()}")
    return json.loads(result.stdout)


def summary(report: dict) -> str:
    """One line per issue: severity, code, pointer, message."""
    names = {0: "error", 1: "warning", 2: "info", 3: "hint"}
    return "\n".join(f"{names.get(m['severity'], m['severity'])} {m['code']} {m.get('pointer', '')}"
                     f" {m['message']}" for m in report["issues"]["messages"])
