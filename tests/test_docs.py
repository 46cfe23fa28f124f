"""The docs say what the service does: the error object's shape, the layering and import-graph
claims of docs/design.md, and the README's compression table."""

import ast
import json
import re
from pathlib import Path

import pytest
from pydantic import ValidationError

from service.errors import error_response, validation_api_error
from service.schemas import SampleRequest

ROOT = Path(__file__).resolve().parents[1]
DESIGN = (ROOT / "docs" / "design.md").read_text()
README = (ROOT / "README.md").read_text()


def test_the_error_shape_is_the_one_the_design_states():
    with pytest.raises(ValidationError) as invalid:
        SampleRequest.model_validate({"count": 0, "truncation": 9.0})
    api = validation_api_error(invalid.value)
    body = json.loads(error_response(422, api.code, api.message, errors=api.errors).body)
    assert list(body) == ["error"]  # "errors" inside "error", not beside it
    assert list(body["error"]) == ["code", "message", "errors"]
    assert len(body["error"]["errors"]) == 2
    assert all(list(problem) == ["code", "field", "message"]
               for problem in body["error"]["errors"])
    shape = '`{"error": {"code", "message", "errors": [{"code", "field", "message"}, ...]}}`'
    assert shape in DESIGN


def project_imports() -> dict[str, set[str]]:
    """Every model/ and service/ module -> the project modules it imports (at any depth of the
    file: a function's import counts as much as the module's; `if TYPE_CHECKING:` does not)."""
    modules = {}
    for path in sorted([*ROOT.glob("model/**/*.py"), *ROOT.glob("service/**/*.py")]):
        name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        modules[name] = path
    graph = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        skipped = {id(node) for block in ast.walk(tree) if isinstance(block, ast.If)
                   and "TYPE_CHECKING" in ast.unparse(block.test) for node in ast.walk(block)}
        targets = set()
        for node in ast.walk(tree):
            if id(node) in skipped:
                continue
            if isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                # `from model import kernels` is model.kernels; `from model.rig import Rig`
                # falls back to model.rig below
                targets |= {f"{node.module}.{a.name}" for a in node.names}
        found = set()
        for target in targets:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            # a package importing its own parts is not an import back
            if target and target != name and not target.startswith(name + "."):
                found.add(target)
        graph[name] = found
    return graph


def test_the_layering_the_design_states():
    graph = project_imports()
    claim = re.search(r"Layering: (.*?) import nothing of the project,\s+`model/rotations.py` only"
                      r"\s+`model/kernels.py`", DESIGN, flags=re.DOTALL)
    assert claim, "docs/design.md's layering sentence changed: update this test"
    for path in re.findall(r"`(model/\w+)\.py`", claim.group(1)):
        assert graph[path.replace("/", ".")] == set(), path
    assert graph["model.rotations"] == {"model.kernels"}
    upward = {(a, b) for a, targets in graph.items() for b in targets
              if a.startswith("model") and b.startswith("service")}
    assert upward == set()


def test_no_module_imports_one_that_imports_it_back():
    graph = project_imports()
    state: dict[str, str] = {}

    def visit(name: str, path: list[str]) -> None:
        state[name] = "open"
        for target in sorted(graph[name]):
            assert state.get(target) != "open", " -> ".join([*path, name, target])
            if target not in state:
                visit(target, [*path, name])
        state[name] = "done"

    for name in sorted(graph):
        if name not in state:
            visit(name, [])


def test_the_readme_compression_table_is_the_services():
    """Seed 7, one human, each compression and skin, to within 1% (Draco's and meshopt's
    encoders may move a few bytes between releases; the table was once 22% off)."""
    import torch

    from model.bundle import load_bundle
    from model.humans import HumanModel
    from service.generate import SampleJob, run_sample
    from service.gltf import GlbOptions, GlbTemplate

    rows = re.findall(r"^  \| `(\w+)`[^|]*\| ([\d,]+) kB \| ([\d,]+) kB \| ([\d,]+) kB \|$",
                      README, flags=re.MULTILINE)
    assert [row[0] for row in rows] == ["none", "quantize", "meshopt", "draco"]
    torch.set_num_threads(1)
    bundle = load_bundle(ROOT / "checkpoints" / "default", "cpu")
    humans, template = HumanModel(bundle, "cpu"), GlbTemplate.from_bundle(bundle)
    for compress, *sizes in rows:
        for (influences, skeleton), stated in zip(((8, "full"), (4, "full"), (4, "humanoid")),
                                                  sizes, strict=True):
            job = SampleJob(what="human", seed=7,
                            options=GlbOptions(influences, skeleton, "row", compress))
            kilobytes = len(run_sample(humans, template, job).body) / 1000
            assert kilobytes == pytest.approx(int(stated.replace(",", "")), rel=0.01), (
                compress, influences, skeleton)
