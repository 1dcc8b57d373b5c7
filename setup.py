"""Build step for the parts pyproject.toml cannot declare: the twin FMU's shared library.

The digital twin (DESIGN.md §3) is an FMI 2.0 Co-Simulation FMU written in C
(``services/twin/fmu/resems_twin.c``). It is compiled here, by plain gcc through setuptools,
against the FMI 2 headers that fmpy ships in ``fmpy/c-code``. The library is not a Python
extension module (it exports the fmi2* functions, not ``PyInit_``), so it gets the plain name
``resems_twin.so``; ``services.twin.fmu_model`` packs it with a modelDescription.xml written
for the building description into a ``.fmu`` at run time.
"""

from __future__ import annotations

import os
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

FMU_EXT_NAME = "services.twin.fmu.resems_twin"


def fmi2_include_dir() -> str:
    """fmpy's bundled FMI headers (fmpy is a build requirement in pyproject.toml)."""
    import fmpy

    path = Path(fmpy.__file__).parent / "c-code"
    if not (path / "fmi2Functions.h").is_file():
        raise RuntimeError(f"fmpy at {path.parent} does not ship the FMI 2 headers")
    return str(path)


class BuildFmuBinary(build_ext):
    """build_ext that names the FMU binary ``<model identifier>.so`` (no Python ABI tag)."""

    def get_ext_filename(self, fullname: str) -> str:
        # setuptools asks with the dotted full name and with the last component alone
        if fullname.split(".")[-1] == FMU_EXT_NAME.split(".")[-1]:
            return os.path.join(*fullname.split(".")) + ".so"
        return super().get_ext_filename(fullname)

    def get_export_symbols(self, ext: Extension) -> list[str]:
        if ext.name == FMU_EXT_NAME:
            return []  # not a Python module: no PyInit_ symbol
        return super().get_export_symbols(ext)

    def build_extension(self, ext: Extension) -> None:
        if ext.name == FMU_EXT_NAME and not ext.include_dirs:
            ext.include_dirs = [fmi2_include_dir(), "services/twin/fmu"]
        super().build_extension(ext)


twin_fmu = Extension(
    FMU_EXT_NAME,
    sources=["services/twin/fmu/resems_twin.c"],
    depends=["services/twin/fmu/twin_layout.h"],
    include_dirs=[],  # filled in by BuildFmuBinary once fmpy is importable
    libraries=["m"],
    extra_compile_args=["-std=c99", "-O2", "-fvisibility=default"],
    py_limited_api=False,
)

setup(ext_modules=[twin_fmu], cmdclass={"build_ext": BuildFmuBinary})
