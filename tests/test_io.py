"""model.io: directories written atomically, and the names that must not move back."""

import ast
import os
from pathlib import Path

import pytest

import model.io as io_module
from model.io import atomic_directory

ROOT = Path(__file__).resolve().parents[1]


def write(out: Path, text: str) -> None:
    with atomic_directory(out) as tmp:
        (tmp / "a.txt").write_text(text)
        (tmp / "sub").mkdir()
        (tmp / "sub" / "b.txt").write_text(text)


def test_a_new_directory_lands_whole_and_readable(tmp_path):
    out = tmp_path / "deep" / "set"
    write(out, "one")
    assert (out / "sub" / "b.txt").read_text() == "one"
    assert oct(out.stat().st_mode & 0o777) == "0o755"
    assert oct((out / "a.txt").stat().st_mode & 0o777) == "0o644"
    assert sorted(p.name for p in out.parent.iterdir()) == ["set"]


def test_replacing_is_one_exchange_and_leaves_no_temporaries(tmp_path, monkeypatch):
    out = tmp_path / "set"
    write(out, "one")
    renames, exchanges = [], []
    real_rename, real_exchange = os.rename, io_module.exchange
    monkeypatch.setattr(os, "rename", lambda a, b: renames.append((a, b)) or real_rename(a, b))
    monkeypatch.setattr(io_module, "exchange",
                        lambda a, b: exchanges.append((a, b)) or real_exchange(a, b))
    write(out, "two")
    assert (out / "a.txt").read_text() == "two"
    assert renames == [] and len(exchanges) == 1  # never a moment without a directory at `out`
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]


def test_without_an_exchange_two_renames_still_replace_it(tmp_path, monkeypatch):
    out = tmp_path / "set"
    write(out, "one")
    monkeypatch.setattr(io_module, "exchange", lambda a, b: False)
    write(out, "two")
    assert (out / "sub" / "b.txt").read_text() == "two"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]


def test_a_failure_inside_the_block_keeps_the_old_directory(tmp_path):
    out = tmp_path / "set"
    write(out, "one")
    with pytest.raises(RuntimeError), atomic_directory(out) as tmp:
        (tmp / "a.txt").write_text("half")
        raise RuntimeError("killed")
    assert (out / "a.txt").read_text() == "one"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]


def test_the_temporaries_of_a_killed_write_are_removed_by_the_next(tmp_path):
    out = tmp_path / "set"
    for name in (".set.tmp-killed", ".set.tmp-killed-old"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "a.txt").write_text("stale")
    (tmp_path / ".settings.tmp-x").mkdir()  # another directory's temporary stays
    write(out, "one")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".settings.tmp-x", "set"]


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
    return names


def test_the_bundle_and_the_io_helpers_import_nothing_from_the_data_package():
    for path in (ROOT / "model" / "bundle.py", ROOT / "model" / "io.py"):
        assert not any(name.startswith("model.data") for name in imported_modules(path)), path
