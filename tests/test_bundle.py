"""The bundle's integrity checks, its atomic swap, and training killed at every point of a save."""

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import model.bundle as bundle_module
import model.io as io_module
from model.bundle import (
    ASSETS,
    MANIFEST,
    WEIGHTS,
    BundleError,
    load_bundle,
    save_bundle,
    verify_bundle,
)
from model.train import main as train_cli

from helpers import write_config

DEFAULT_BUNDLE = Path(__file__).parent.parent / "checkpoints" / "default"


def config_file(tmp: Path, tiny_data: Path, steps: int) -> Path:
    """Saves at every second step, so a kill lands near a save."""
    return write_config(tmp, tiny_data, steps, f"tiny-{steps}.toml", batch_size=8, save_every=2,
                        log_every=1, pca_bodies=3000, eval_shapes=4)


def train_args(config: Path, out: Path, run_dir: Path, *extra: str) -> list[str]:
    return ["--config", str(config), "--out", str(out), "--run-dir", str(run_dir),
            "--device", "cpu", *extra]


@pytest.fixture(scope="module")
def base(tiny_data, tmp_path_factory):
    """A run of 2 steps (bundle and run state at step 2) and the config that goes on to 4."""
    tmp = tmp_path_factory.mktemp("bundle-base")
    out, run_dir = tmp / "b", tmp / "run"
    assert train_cli(train_args(config_file(tmp, tiny_data, 2), out, run_dir)) == 0
    return out, run_dir, config_file(tmp, tiny_data, 4)


def copy_run(base, tmp: Path) -> tuple[Path, Path]:
    out, run_dir = tmp / "b", tmp / "run"
    shutil.copytree(base[0], out)
    shutil.copytree(base[1], run_dir)
    return out, run_dir


def leftovers(out: Path, run_dir: Path) -> list[str]:
    """Temporaries a save left behind."""
    return sorted([p.name for p in out.parent.glob(f".{out.name}.tmp-*")]
                  + [p.name for p in run_dir.glob("*.tmp")])


# --- integrity -------------------------------------------------------------------------------

def test_manifest_records_a_sha256_per_file_and_the_id_follows_from_them(base):
    manifest = json.loads((base[0] / MANIFEST).read_text())
    assert manifest["format_version"] == 2
    assert set(manifest["files"]) == {WEIGHTS, ASSETS, "train_log.csv", "loss_shape.png",
                                      "loss_pose.png"}
    assert manifest["bundle_id"] == bundle_module.bundle_id_of(manifest["files"])
    bundle = load_bundle(base[0])
    assert bundle.integrity["passed"] and bundle.integrity["files"][WEIGHTS] == \
        manifest["files"][WEIGHTS]["sha256"]
    assert verify_bundle(base[0])["bundle_id"] == bundle.bundle_id


def flip_positions(path: Path) -> list[int]:
    """Byte offsets to flip: start, quarter, middle, three quarters, end; in the manifest only
    non-whitespace bytes (whitespace flipped into other whitespace means the same JSON)."""
    data = path.read_bytes()
    positions = [0, len(data) // 4, len(data) // 2, 3 * len(data) // 4, len(data) - 2]
    if path.name == MANIFEST:
        positions = [next(i for i in range(p, len(data)) if data[i] not in b" \n\t\r")
                     for p in positions]
    return positions


def test_a_flipped_bit_in_any_file_is_refused_naming_the_file(base, tmp_path):
    checked = 0
    for file in sorted(base[0].iterdir()):
        for position in flip_positions(file):
            for bit in (0x01, 0x80):
                bundle = tmp_path / f"{file.name}-{position}-{bit}"
                shutil.copytree(base[0], bundle)
                data = bytearray((bundle / file.name).read_bytes())
                data[position] ^= bit
                (bundle / file.name).write_bytes(bytes(data))
                with pytest.raises(BundleError) as error:
                    load_bundle(bundle)
                message = str(error.value)
                assert file.name in message and "\n" not in message, message
                assert error.value.public.startswith(file.name), error.value.public
                shutil.rmtree(bundle)
                checked += 1
    assert checked >= 40


def test_the_committed_bundle_loads_and_its_weights_are_checked(tmp_path):
    """Format 1 until it is retrained: its id is recomputed from the weights."""
    bundle = load_bundle(DEFAULT_BUNDLE)
    version = bundle.integrity["format_version"]
    assert bundle.integrity["passed"]
    copy = tmp_path / "default"
    shutil.copytree(DEFAULT_BUNDLE, copy)
    data = bytearray((copy / WEIGHTS).read_bytes())
    middle = len(data) // 2
    data[middle:middle + 4096] = bytes(b ^ 0xFF for b in data[middle:middle + 4096])
    (copy / WEIGHTS).write_bytes(bytes(data))
    problem = "the bundle id .* does not match" if version == 1 else "sha256 differs"
    with pytest.raises(BundleError, match=f"weights.safetensors: {problem}"):
        load_bundle(copy)


def test_a_format_1_bundle_upgrades_to_file_hashes_rewriting_only_its_manifest(tmp_path):
    if json.loads((DEFAULT_BUNDLE / MANIFEST).read_text())["format_version"] != 1:
        pytest.skip("the committed bundle is already format 2")
    copy = tmp_path / "default"
    shutil.copytree(DEFAULT_BUNDLE, copy)
    assert bundle_module.main(["upgrade", str(copy)]) == 0
    for file in DEFAULT_BUNDLE.iterdir():
        if file.name != MANIFEST:
            assert (copy / file.name).read_bytes() == file.read_bytes(), file.name
    manifest = json.loads((copy / MANIFEST).read_text())
    assert manifest["previous_bundle_id"] == json.loads(
        (DEFAULT_BUNDLE / MANIFEST).read_text())["bundle_id"]
    assert load_bundle(copy).integrity["format_version"] == 2
    data = bytearray((copy / ASSETS).read_bytes())
    data[len(data) // 3] ^= 0x01  # a float bit that no range check would see
    (copy / ASSETS).write_bytes(bytes(data))
    with pytest.raises(BundleError, match="assets.safetensors: sha256 differs"):
        load_bundle(copy)
    assert bundle_module.main(["check", str(copy)]) == 1


def resave(src: Path, dst: Path, edit_assets=None, edit_manifest=None) -> Path:
    """A bundle written with consistent hashes (as by a buggy writer), then optionally a
    manifest edited and re-signed."""
    bundle = load_bundle(src)
    assets = dict(bundle.assets)
    if edit_assets:
        edit_assets(assets)
    info = {k: bundle.manifest[k] for k in ("training", "data", "metrics")}
    save_bundle(dst, bundle.model, assets, bundle.manifest["bone_names"], info)
    if edit_manifest:
        manifest = json.loads((dst / MANIFEST).read_text())
        edit_manifest(manifest)
        manifest["manifest_sha256"] = bundle_module.manifest_digest(manifest)
        (dst / MANIFEST).write_text(json.dumps(manifest))
    return dst


@pytest.mark.parametrize("edit_assets, edit_manifest, fragment", [
    (lambda a: a.pop("waist_loop"), None, "'waist_loop' is missing"),
    (lambda a: a["faces"].__setitem__((0, 0), 10**6), None, "'faces' has indices outside"),
    (lambda a: a["skin_indices"].__setitem__((0, 0), -1), None, "'skin_indices' has indices"),
    (lambda a: a["uvs"].__setitem__((0, 0), float("nan")), None, "'uvs' has NaN"),
    (None, lambda m: m.pop("bone_names"), "no 'bone_names'"),
    (None, lambda m: m["files"].__setitem__("../../etc/passwd", {"sha256": "0"}), "file name"),
    (None, lambda m: m.__setitem__("format_version", 7), "format version 7"),
])
def test_assets_the_code_needs_are_checked(base, tmp_path, edit_assets, edit_manifest,
                                           fragment):
    bundle = resave(base[0], tmp_path / "b", edit_assets, edit_manifest)
    with pytest.raises(BundleError, match=fragment):
        load_bundle(bundle)


# --- the swap and its temporaries -------------------------------------------------------------

def test_an_existing_bundle_is_exchanged_and_stale_temporaries_are_removed(base, tmp_path,
                                                                            monkeypatch):
    target = tmp_path / "b"
    shutil.copytree(base[0], target)
    stale = [tmp_path / ".b.tmp-killed", tmp_path / ".b.tmp-old"]
    for path in stale:
        path.mkdir()
        (path / "weights.safetensors").write_bytes(b"half")
    exchanged = []
    real_exchange = io_module.exchange
    monkeypatch.setattr(io_module, "exchange",
                        lambda a, b: exchanged.append((a, b)) or real_exchange(a, b))
    resave(base[0], target)
    assert len(exchanged) == 1 and exchanged[0][1] == target
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]
    load_bundle(target)


def test_without_an_exchange_the_swap_still_lands(base, tmp_path, monkeypatch):
    target = tmp_path / "b"
    shutil.copytree(base[0], target)
    monkeypatch.setattr(io_module, "exchange", lambda a, b: False)
    resave(base[0], target)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]
    load_bundle(target)


# --- training killed at every point of a save -------------------------------------------------

IO_CALLS = [(os, "fsync"), (os, "rename"), (os, "replace"), (shutil, "rmtree"),
            (io_module, "exchange"), (bundle_module, "_write_file"), (torch, "save")]


def install_kill_points(kill_at: int, log: Path) -> None:
    """In a child process: SIGKILL it just before its `kill_at`-th file-system step of the save
    path (1-based; 0: never), one of them halfway through writing a file's bytes; each step's
    name goes to `log`, one a line."""
    count = 0

    def step(name: str) -> None:
        nonlocal count
        count += 1
        with open(log, "a") as handle:
            handle.write(name + "\n")
        if count == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)

    def wrap(function, name):
        def wrapped(*args, **kwargs):
            step(name)
            if name == "_write_file":  # a file half written, then the kill
                path, data = args
                if count + 1 == kill_at:
                    Path(path).write_bytes(data[:len(data) // 2])
                step("_write_file:half")
            return function(*args, **kwargs)
        return wrapped

    for module, name in IO_CALLS:
        setattr(module, name, wrap(getattr(module, name), name))


def run_in_child(args: list[str], kill_at: int, log: Path) -> int:
    """train_cli(args) in a forked child killed at its `kill_at`-th step: its exit status, or
    -9 when killed."""
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code = 70
        try:
            install_kill_points(kill_at, log)
            code = train_cli(args)
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    return -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)


def kill_and_resume(base, tmp: Path, kill_at: int) -> list[str]:
    """Resume the 2-step run towards 4 steps, killed at step `kill_at` of its save; check that
    a loadable bundle is there, then that `--resume` finishes the run with the final bundle and
    no leftovers. Returns the names of the steps the child went through."""
    out, run_dir = copy_run(base, tmp)
    log = tmp / "steps.log"
    status = run_in_child(train_args(base[2], out, run_dir, "--resume"), kill_at, log)
    assert status == (-signal.SIGKILL if kill_at else 0), (kill_at, status)
    steps_done = load_bundle(out).manifest["training"]["steps"]  # loadable: old or new
    assert steps_done in (2, 4), steps_done
    assert train_cli(train_args(base[2], out, run_dir, "--resume")) == 0
    final = load_bundle(out)
    assert final.manifest["training"]["steps"] == 4
    assert final.manifest["training"]["final_losses"], "resumed at the end without its losses"
    assert leftovers(out, run_dir) == []
    return log.read_text().split()


def test_resume_writes_the_final_bundle_when_the_state_is_already_at_the_end(base, tmp_path):
    out, run_dir = copy_run(base, tmp_path)
    config = base[2]
    assert train_cli(train_args(config, out, run_dir, "--resume")) == 0
    shutil.rmtree(out)  # as if the final save had been killed before its swap
    assert train_cli(train_args(config, out, run_dir, "--resume")) == 0
    assert load_bundle(out).manifest["training"]["steps"] == 4


@pytest.mark.slow
def test_kills_inside_the_save_and_the_swap_leave_a_loadable_bundle(base, tmp_path):
    """The points that matter most: while the run state is written, halfway through the
    weights, just before the exchange, and just after it (the old bundle then sits at the
    temporary name, not yet removed)."""
    names = kill_and_resume(base, tmp_path / "count", 0)
    exchange = names.index("exchange") + 1  # 1-based step numbers
    points = {names.index("save") + 1, names.index("_write_file:half") + 1, exchange,
              exchange + 1, len(names)}
    assert names[exchange] == "rmtree"  # right after the exchange: removing the old bundle
    for kill_at in sorted(points):
        kill_and_resume(base, tmp_path / f"kill-{kill_at}", kill_at)


@pytest.mark.slow
def test_a_kill_at_every_step_of_the_save_leaves_a_loadable_bundle(base, tmp_path):
    names = kill_and_resume(base, tmp_path / "count", 0)
    assert len(names) >= 15
    print(f"{len(names)} kill points: {' '.join(names)}")
    for kill_at in range(1, len(names) + 1):
        kill_and_resume(base, tmp_path / f"kill-{kill_at}", kill_at)


@pytest.mark.slow
def test_kill_9_from_outside_at_random_times(base, tiny_data, tmp_path):
    """Real `python -m model.train` processes killed with SIGKILL after random delays; each
    time a loadable bundle is there, and `--resume` finishes with no leftovers."""
    rng = random.Random(14)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    steps = 12
    config = config_file(tmp_path, tiny_data, steps)
    for trial in range(6):
        out, run_dir = copy_run(base, tmp_path / f"trial-{trial}")
        command = [sys.executable, "-m", "model.train",
                   *train_args(config, out, run_dir, "--resume")]
        child = subprocess.Popen(command, cwd=Path(__file__).parent.parent, env=env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rng.uniform(2.0, 10.0))  # from its imports to its last saves
        child.send_signal(signal.SIGKILL)
        child.wait()
        assert load_bundle(out).manifest["training"]["steps"] % 2 == 0
        assert train_cli(train_args(config, out, run_dir, "--resume")) == 0
        assert load_bundle(out).manifest["training"]["steps"] == steps
        assert leftovers(out, run_dir) == []
