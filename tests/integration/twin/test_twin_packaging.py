"""The package build compiles the FMU library (setup.py); no binary is committed."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from services.twin.fmu_model import binary_path

REPO = Path(__file__).resolve().parents[3]


def test_no_binary_is_committed():
    tracked = subprocess.run(["git", "ls-files", "*.so", "*.fmu", "*.dll", "*.dylib"], cwd=REPO,
                             capture_output=True, text=True, check=True).stdout.split()
    assert tracked == []


def test_the_installed_package_has_the_library():
    lib = binary_path()
    assert lib.stat().st_size > 0
    symbols = subprocess.run(["nm", "-D", "--defined-only", str(lib)], capture_output=True,
                             text=True, check=True).stdout
    for fn in ("fmi2Instantiate", "fmi2DoStep", "fmi2SerializeFMUstate", "fmi2DeSerializeFMUstate"):
        assert f" T {fn}\n" in symbols


@pytest.mark.slow
def test_a_wheel_build_compiles_the_library(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-build-isolation", "--no-deps",
                    "-q", "-w", str(tmp_path), str(REPO)], check=True, timeout=300)
    wheel = next(tmp_path.glob("resems-*.whl"))
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
    assert "services/twin/fmu/resems_twin.so" in names
    assert "services/twin/fmu/resems_twin.c" in names
    assert "services/twin/fmu/twin_layout.h" in names
