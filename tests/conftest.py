"""Shared fixtures: small data sets and bundles made once per session."""

import hashlib

import numpy as np
import pytest

from helpers import ready_client

A_POSE = np.array([1.0, 0.0, -1.0]) / np.sqrt(2.0)  # left arm direction, 45 degrees down


def _fake_template() -> dict[str, np.ndarray]:
    """An Anny-like rest skeleton without anny: Z-up, facing -Y, left at +X, arms 45 degrees down,
    legs slightly apart at the feet; every canonical joint plus the bones giving their rest
    directions (finger3-1, toe3-1) and two in-between spine bones, as in the Anny rig."""
    heads = {
        "root": (0, 0, 1.0), "spine05": (0, 0, 1.0), "spine04": (0, 0, 1.1),
        "spine03": (0, 0, 1.2), "spine02": (0, 0, 1.3), "spine01": (0, 0, 1.4),
        "neck01": (0, 0, 1.55), "head": (0, 0, 1.65),
    }
    parents = {"root": None, "spine05": "root", "spine04": "spine05", "spine03": "spine04",
               "spine02": "spine03", "spine01": "spine02", "neck01": "spine01", "head": "neck01"}
    for side, sign in (("L", 1.0), ("R", -1.0)):
        mirror = np.array([sign, 1.0, 1.0])
        shoulder = np.array([0.18, 0.0, 1.5])
        arm = {"clavicle": np.array([0.02, 0.0, 1.5]), "upperarm01": shoulder,
               "lowerarm01": shoulder + 0.28 * A_POSE,
               "wrist": shoulder + 0.53 * A_POSE, "finger3-1": shoulder + 0.63 * A_POSE}
        leg = {"upperleg01": (0.10, 0, 0.95), "lowerleg01": (0.14, 0, 0.52),
               "foot": (0.17, 0, 0.08), "toe3-1": (0.18, -0.14, 0.02)}
        for chain, first_parent in ((arm, "spine01"), (leg, "root")):
            parent = first_parent
            for bone, head in chain.items():
                name = f"{bone}.{side}"
                heads[name] = tuple(np.asarray(head, dtype=float) * mirror)
                parents[name] = parent
                parent = name
    names = list(heads)
    return {
        "bone_names": np.array(names),
        "bone_parents": np.array([names.index(parents[n]) if parents[n] else -1 for n in names],
                                 dtype=np.int32),
        "template_bone_heads": np.array([heads[n] for n in names], dtype=np.float32),
    }


ANNY_FIXTURES = {"anny_model"}  # every fixture built from anny's model asks for this one


def pytest_collection_modifyitems(items):
    """The `anny` marker on every test that needs anny's model cache (through any fixture):
    `-m "not slow and not anny"` runs the default tier without it."""
    for item in items:
        if ANNY_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.anny)


@pytest.fixture(scope="module")
def client():
    """A TestClient of the service on the committed bundle, once ready; a module that needs
    other settings has its own `client`, from `helpers.ready_client` too."""
    with ready_client() as client:
        yield client


@pytest.fixture
def fake_template() -> dict[str, np.ndarray]:
    return _fake_template()


@pytest.fixture(scope="session")
def anny_model():
    from model.data.shapes import load_anny

    return load_anny()


@pytest.fixture(scope="session")
def tiny_data(anny_model, tmp_path_factory):
    """Tiny shape (48 bodies) and pose (the DeepMimic clips) data sets, built once."""
    from model.data.poses import build_poses
    from model.data.shapes import ShapeData, build_shapes

    root = tmp_path_factory.mktemp("tiny-data")
    build_shapes(48, seed=3, out=root / "shapes", model=anny_model)
    build_poses(root / "poses", ShapeData(root / "shapes").template, seed=0)
    return root


@pytest.fixture(scope="session")
def tiny_shapes(tiny_data):
    from model.data.shapes import ShapeData

    return ShapeData(tiny_data / "shapes")


@pytest.fixture(scope="session")
def tiny_poses(tiny_data):
    from model.data.poses import PoseData

    return PoseData(tiny_data / "poses")


@pytest.fixture(scope="session")
def tiny_bundle(tiny_data, tmp_path_factory):
    """A bundle of 20 steps on the tiny data sets (its pose GAN conditioned on the DeepMimic
    categories), shared by every test that only reads one. Copy it before changing it."""
    from helpers import run, write_config

    tmp = tmp_path_factory.mktemp("tiny-bundle")
    return run(tmp, write_config(tmp, tiny_data, steps=20), "dspp")[0]


@pytest.fixture(scope="session", autouse=True)
def refit_once_per_input():
    """Every bundle save re-fits the 4-influence skin over the training poses (7.6 s of a 16 s
    tiny training run of 20 steps, cProfile), and the tiny runs all save the same template and
    poses: in-process, each distinct input is fitted once and the result reused (copies of the
    same arrays). The function itself is tested as it is (tests/test_gltf.py)."""
    import model.bundle
    from model.skinning import refit_influences

    results: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def key(args, kwargs) -> str:
        digest = hashlib.sha256()
        for name, value in [*enumerate(args), *sorted(kwargs.items())]:
            array = np.asarray(value)
            digest.update(repr((name, array.dtype, array.shape)).encode())
            digest.update(np.ascontiguousarray(array).tobytes() if array.dtype != object
                          else repr(value).encode())
        return digest.hexdigest()

    def refit(*args, **kwargs):
        found = key(args, kwargs)
        if found not in results:
            results[found] = refit_influences(*args, **kwargs)
        return tuple(np.copy(a) for a in results[found])

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(model.bundle, "refit_influences", refit)
        yield
