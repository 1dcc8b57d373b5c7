"""Twin service settings (``EMS_`` prefix, DESIGN §8)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from shared.settings import ServiceSettings


class TwinSettings(ServiceSettings):
    twin_engine: Literal["fmu", "fake"] = Field(
        default="fmu", description="fmu: the C twin FMU (or a user FMU, see twin_fmu_path); "
                                   "fake: the pure-Python fake twin")
    twin_fmu_path: Path | None = Field(
        default=None, description="a user-supplied FMU to run instead of the built-in twin")
    twin_fmu_mapping_file: Path | None = Field(
        default=None, description="YAML mapping of the user FMU's variables to gateway points")
    twin_max_simulations: int = Field(default=64, gt=0, le=1024)
    twin_max_horizon_steps: int = Field(default=336, gt=0, le=17520)
    twin_boundary_chunk_steps: int = Field(default=14 * 48, gt=0, le=17520,
                                           description="boundary rows loaded at a time")

    @property
    def fmu_cache_dir(self) -> Path:
        return Path(self.data_dir) / "twin" / "fmu"
