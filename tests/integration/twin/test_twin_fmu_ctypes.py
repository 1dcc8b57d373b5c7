"""A second FMU importer: the .fmu driven through ctypes by a minimal FMI 2 caller (item 2b).

OMSimulator (PyPI) could not be installed here: 3.x and 2.1.3 download their binaries from
build.openmodelica.org at build time (no network), and no older version ships a wheel. This
test is a weaker substitute: an importer we wrote ourselves, but independent of fmpy and of
services.twin — it reads the zipped modelDescription.xml with ElementTree, applies only its
start values (the building description's values) and calls the fmi2* functions directly.
"""

from __future__ import annotations

import ctypes
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np

from services.twin.engine import BoundaryRow, Command, EngineOptions
from services.twin.fmu_model import FmuTwinEngine

LOGGER = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                          ctypes.c_char_p)
ALLOC = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_size_t, ctypes.c_size_t)
FREE = ctypes.CFUNCTYPE(None, ctypes.c_void_p)
STEP_FINISHED = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_int)


class Callbacks(ctypes.Structure):
    _fields_ = [("logger", LOGGER), ("allocateMemory", ALLOC), ("freeMemory", FREE),
                ("stepFinished", STEP_FINISHED), ("componentEnvironment", ctypes.c_void_p)]


class MiniFmi2:
    """Just enough of an FMI 2 co-simulation master for one FMU."""

    def __init__(self, fmu_path: Path) -> None:
        self.dir = Path(tempfile.mkdtemp())
        with zipfile.ZipFile(fmu_path) as zf:
            zf.extractall(self.dir)
        root = ET.parse(self.dir / "modelDescription.xml").getroot()
        ident = root.find("CoSimulation").get("modelIdentifier")
        self.vars = {}
        for sv in root.find("ModelVariables"):
            typ = next(iter(sv))
            self.vars[sv.get("name")] = (int(sv.get("valueReference")), typ.tag, sv.get("causality"),
                                         typ.get("start"))
        self.lib = ctypes.CDLL(str(self.dir / "binaries" / "linux64" / f"{ident}.so"))
        libc = ctypes.CDLL(None)
        libc.calloc.restype = ctypes.c_void_p
        libc.calloc.argtypes = [ctypes.c_size_t, ctypes.c_size_t]
        libc.free.argtypes = [ctypes.c_void_p]
        self._cb = Callbacks(LOGGER(lambda *a: None), ALLOC(libc.calloc), FREE(libc.free),
                             STEP_FINISHED(0), None)
        self.lib.fmi2Instantiate.restype = ctypes.c_void_p
        self.c = ctypes.c_void_p(self.lib.fmi2Instantiate(
            b"mini", 1, root.get("guid").encode(), b"", ctypes.byref(self._cb), 0, 0))
        assert self.c.value is not None
        self._ok(self.lib.fmi2SetupExperiment(self.c, 0, ctypes.c_double(0), ctypes.c_double(0), 0,
                                              ctypes.c_double(0)))
        for name, (_vr, _typ, causality, start) in self.vars.items():
            if causality == "parameter":
                self._set(name, start)
        self._ok(self.lib.fmi2EnterInitializationMode(self.c))
        self._ok(self.lib.fmi2ExitInitializationMode(self.c))
        self.time = 0.0

    @staticmethod
    def _ok(status: int) -> None:
        assert status == 0, f"fmi2 status {status}"

    def _set(self, name: str, value: str | float) -> None:
        vr, typ, _, _ = self.vars[name]
        vrs = (ctypes.c_uint * 1)(vr)
        if typ == "Real":
            self._ok(self.lib.fmi2SetReal(self.c, vrs, 1, (ctypes.c_double * 1)(float(value))))
        elif typ == "Integer":
            self._ok(self.lib.fmi2SetInteger(self.c, vrs, 1, (ctypes.c_int * 1)(int(value))))
        else:
            self._ok(self.lib.fmi2SetBoolean(self.c, vrs, 1, (ctypes.c_int * 1)(value == "true")))

    def set_real(self, name: str, value: float) -> None:
        self._set(name, value)

    def get_real(self, name: str) -> float:
        out = (ctypes.c_double * 1)()
        self._ok(self.lib.fmi2GetReal(self.c, (ctypes.c_uint * 1)(self.vars[name][0]), 1, out))
        return out[0]

    def do_step(self, h: float) -> None:
        self._ok(self.lib.fmi2DoStep(self.c, ctypes.c_double(self.time), ctypes.c_double(h), 1))
        self.time += h

    def close(self) -> None:
        self.lib.fmi2FreeInstance(self.c)


def test_ctypes_importer_gives_the_same_outputs_as_fmpy(building, twin_fmu):
    names = building.zone_names
    servers = [names[i] for i in building.server_idx]
    row = BoundaryRow(theta_air_degc=-3.0, theta_ground_degc=7.5, p_dem_kw=-240.0, p_pv_kw=30.0,
                      occupancy=0.8, p_server_kw=np.array([-31.0, -20.0]),
                      irr_facade_w_m2=np.linspace(50, 250, building.n_zones))
    nb = len(building.building_idx)
    cmd = Command(q_heat_kw=np.linspace(20, 140, nb), q_cool_kw=np.r_[np.zeros(nb), -30.0, -25.0],
                  p_bat_kw=25.0, p_chp_kw=150.0)
    # the XML's start values are the description's values; sensor noise from the description
    sigma = building.twin.sensor_noise_sigma_k
    ref = FmuTwinEngine(twin_fmu, building, EngineOptions(seed=0, sensor_noise_sigma_k=sigma))
    mini = MiniFmi2(twin_fmu.fmu_path)
    worst = 0.0
    try:
        for _ in range(48):
            for name, v in [("theta_air_degc", row.theta_air_degc), ("theta_ground_degc", row.theta_ground_degc),
                            ("p_dem_kw", row.p_dem_kw), ("p_pv_kw", row.p_pv_kw),
                            ("occupancy", row.occupancy), ("p_bat_kw", cmd.p_bat_kw),
                            ("p_chp_kw", cmd.p_chp_kw)]:
                mini.set_real(name, v)
            for z, q in zip([names[i] for i in building.building_idx], cmd.q_heat_kw, strict=True):
                mini.set_real(f"q_heat_kw[{z}]", q)
            for z, q, irr in zip(names, cmd.q_cool_kw, row.irr_facade_w_m2, strict=True):
                mini.set_real(f"q_cool_kw[{z}]", q)
                mini.set_real(f"irr_facade_w_m2[{z}]", irr)
            for z, p in zip(servers, row.p_server_kw, strict=True):
                mini.set_real(f"p_server_kw[{z}]", p)
            mini.do_step(1800.0)
            ref.step(row, cmd, 1800.0)
            out = ref.outputs()
            theta = np.array([mini.get_real(f"theta_degc[{z}]") for z in names])
            worst = max(worst, float(np.max(np.abs(theta - out.theta_degc))),
                        abs(mini.get_real("e_bat_kwh") - out.e_bat_kwh),
                        abs(mini.get_real("p_grid_kw") - out.delivered.p_grid_kw))
    finally:
        mini.close()
        ref.close()
    print(f"ctypes importer vs fmpy: max deviation {worst:.3e}")
    assert worst == 0.0
