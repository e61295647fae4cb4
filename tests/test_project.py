"""Project settings that guards depend on: one version, and doctests of every package in ``make test``."""

from __future__ import annotations

import configparser
import re
from pathlib import Path

import lunar_satnerf

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cameras", "dem", "lunar_satnerf", "cli")


def _setup_cfg():
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    return cfg


def test_the_version_is_written_once():
    from setuptools.config.setupcfg import read_configuration

    assert _setup_cfg()["metadata"]["version"] == "attr: lunar_satnerf.__version__"
    assert read_configuration(str(ROOT / "setup.cfg"))["metadata"]["version"] == lunar_satnerf.__version__


def test_make_test_runs_every_package_s_doctests():
    opts = _setup_cfg()["tool:pytest"]
    assert "--doctest-modules" in opts["addopts"].split()
    assert set(PACKAGES) <= set(opts["testpaths"].split())
    make = (ROOT / "Makefile").read_text()
    paths = re.search(r"^TEST_PATHS\s*=\s*(.+)$", make, re.M).group(1).split()
    assert set(PACKAGES) | {"tests"} <= set(paths)
    assert re.search(r"^test:.*\n(\t.*\n)*\t.*pytest.*\$\(TEST_PATHS\)", make, re.M), "make test must use TEST_PATHS"


def test_mitsuba_is_an_extra_that_make_installs_and_nothing_imports_eagerly():
    """Mitsuba renders the foreign test scenes only: not a runtime dependency, an extra the
    Makefile's install step installs (so `make test` runs its tests), imported on first use."""
    import subprocess
    import sys

    cfg = _setup_cfg()
    assert "mitsuba" not in cfg["options"]["install_requires"]
    assert "mitsuba" in cfg["options.extras_require"]["foreign"]
    install = re.search(r"pip install[^\n]*-e '\.\[([a-z,]+)\]'", (ROOT / "Makefile").read_text()).group(1)
    assert "foreign" in install.split(",")
    code = ("import sys, lunar_satnerf.scene.foreign, lunar_satnerf.scene.mitsuba_scene; "
            "sys.exit('mitsuba' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT, env={"PYTHONPATH": str(ROOT)}).returncode == 0
