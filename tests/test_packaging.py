"""Packaging: the licence, the console scripts, --help on every entry point, the bundle path from
any directory, and docs/design.md as the reference that names every route, setting and metric."""

import importlib
import re
import runpy
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from service.app import create_app
from service.settings import PROJECT_ROOT, Settings

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
DESIGN = (ROOT / "docs" / "design.md").read_text()
README = (ROOT / "README.md").read_text()


def test_the_licence_is_apache_2_in_full_and_declared_as_spdx():
    text = (ROOT / "LICENSE").read_text()
    assert "Apache License\n                           Version 2.0, January 2004" in text
    assert "END OF TERMS AND CONDITIONS" in text and len(text.splitlines()) > 190
    project = PYPROJECT["project"]
    assert project["license"] == "Apache-2.0"  # a string (PEP 639), not the deprecated table
    assert project["license-files"] == ["LICENSE"]


def test_the_console_scripts_point_at_callables():
    scripts = PYPROJECT["project"]["scripts"]
    assert set(scripts) == {"dspp-serve", "dspp-train", "dspp-evaluate"}
    for target in scripts.values():
        module, function = target.split(":")
        assert callable(getattr(importlib.import_module(module), function)), target


@pytest.mark.parametrize("module", ["model.train", "model.evaluate", "model.data",
                                    "model.bundle"])
def test_every_module_entry_point_has_help(module, capsys):
    main = importlib.import_module(module if module != "model.data" else "model.data.__main__")
    with pytest.raises(SystemExit) as exit_:
        main.main(["--help"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.startswith("usage:")


@pytest.mark.parametrize("script", sorted(p.name for p in (ROOT / "bench").glob("*.py")
                                          if p.name != "static_app.py")
                         + ["../tools/glb_report.py"])
def test_every_bench_script_has_help(script, monkeypatch, capsys):
    path = ROOT / "bench" / script
    monkeypatch.setattr(sys, "argv", [str(path), "--help"])
    monkeypatch.syspath_prepend(str(path.parent))
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(str(path), run_name="__main__")
    assert exit_.value.code == 0
    assert capsys.readouterr().out.startswith("usage:")


def test_the_server_prints_help_and_exits_without_starting():
    result = subprocess.run([sys.executable, "-m", "service", "--help"], cwd=ROOT, check=False,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("usage: python -m service")
    for name in Settings.model_fields:
        assert f"DSPP_{name.upper()}" in result.stdout
    assert "Uvicorn running" not in result.stdout + result.stderr


def test_the_console_script_of_the_server_reads_the_command_line(monkeypatch, capsys):
    import service.__main__ as service_main

    monkeypatch.setattr(service_main, "serve", lambda settings: pytest.fail("server started"))
    monkeypatch.setattr(sys, "argv", ["dspp-serve", "--help"])
    with pytest.raises(SystemExit) as exit_:
        service_main.cli()
    assert exit_.value.code == 0 and "DSPP_BUNDLE" in capsys.readouterr().out


# --- the bundle path -------------------------------------------------------------------------

def test_the_default_bundle_is_found_from_another_directory(monkeypatch, tmp_path):
    monkeypatch.delenv("DSPP_BUNDLE", raising=False)
    monkeypatch.chdir(tmp_path)
    bundle = Settings().bundle
    assert bundle == PROJECT_ROOT / "checkpoints" / "default" == ROOT / "checkpoints" / "default"
    assert (bundle / "manifest.json").exists()


def test_a_relative_bundle_in_the_working_directory_comes_first(monkeypatch, tmp_path):
    (tmp_path / "checkpoints" / "default").mkdir(parents=True)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("DSPP_BUNDLE", "checkpoints/default")
    assert Settings().bundle == Path("checkpoints/default")
    monkeypatch.setenv("DSPP_BUNDLE", "nowhere/bundle")  # found nowhere: kept as given
    assert Settings().bundle == Path("nowhere/bundle")
    monkeypatch.setenv("DSPP_BUNDLE", str(tmp_path / "absolute"))
    assert Settings().bundle == tmp_path / "absolute"


# --- the design reference --------------------------------------------------------------------

def test_the_design_document_names_every_route_setting_and_metric():
    paths = set(create_app(load=False).openapi()["paths"])
    assert "/v1/sample" in paths
    for path in paths:
        assert f"`{path}`" in DESIGN or f" {path}`" in DESIGN, path
    for name in Settings.model_fields:
        assert f"`DSPP_{name.upper()}`" in DESIGN, name
    metrics = re.findall(r'(?:Histogram|Gauge|Counter)\("(dspp_\w+)"',
                         (ROOT / "service" / "metrics.py").read_text())
    assert len(metrics) >= 6
    for name in metrics:
        assert f"`{name}`" in DESIGN, name


def test_the_readme_links_resolve_and_its_commands_name_the_venv():
    assert "../shared" not in README
    for link in re.findall(r"\]\(([^)#:]+)\)", README):
        assert (ROOT / link).exists(), link
    blocks = re.findall(r"```sh\n(.*?)```", README, flags=re.DOTALL)
    assert blocks
    for line in (line for block in blocks for line in block.splitlines()):
        command = line.split("#")[0].strip()
        # torchrun, uvicorn and python are the virtual environment's, not on PATH
        assert not re.match(r"(torchrun|uvicorn|python3?|pip|pytest)\b", command), line
